"""The committed results hold no machine paths: a run records its folder and inputs relative to the
repository root (the trainers' working directory), so a clone's logs read the same on every machine.

The scanner reads every tracked .json, .csv and .md file under results/ and studies/ (a link to a
folder is skipped; a link to a file is read through).
"""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SUFFIXES = (".json", ".csv", ".md")
# an absolute path on a POSIX machine's usual top-level folders, or a folder on a Windows drive
MACHINE_PATH = re.compile(
    r"(?<![\w.~/-])/(?:work|home|root|tmp|Users|mnt|media|opt|srv|scratch|private|var|data|nfs)/"
    r"|(?<![\w])[A-Za-z]:\\{1,2}[\w .-]+\\")


def machine_paths(text: str) -> list[str]:
    """'line N: text' for each line of text that holds an absolute machine path."""
    return [f"line {n}: {line.strip()[:120]}" for n, line in enumerate(text.splitlines(), 1)
            if MACHINE_PATH.search(line)]


def result_files() -> list[Path]:
    """The tracked files under results/ and studies/ with a scanned suffix (without git: every
    such file)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "results", "studies"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout
        paths = [ROOT / p for p in out.split("\0") if p]
    except (OSError, subprocess.CalledProcessError):
        paths = [*(ROOT / "results").rglob("*"), *(ROOT / "studies").rglob("*")]
    return [p for p in paths if p.suffix in SUFFIXES and p.is_file()]


def absolute(*parts: str) -> str:
    """An absolute POSIX path built from its parts: the planted cases below are data, so the scan of
    tracked code for paths outside the repository (test_self_contained.py) does not see them."""
    return "/".join(("", *parts))


def test_the_scanner_finds_machine_paths():
    run, out = absolute("work", "main", "runs", "x"), absolute("tmp", "bz")
    planted = f'{{"run_dir": "{run}", "demo_path": "demos/a.npz"}}\n"--out", "{out}"'
    assert machine_paths(planted) == [f'line 1: {{"run_dir": "{run}", "demo_path": "demos/a.npz"}}',
                                      f'line 2: "--out", "{out}"']
    for text in (f'"{absolute("root", "meirl", "results")}"',
                 f"cwd {absolute('home', 'me', 'meirl')}", f"`--out-dir {out}`",
                 absolute("Users", "me", "runs", "eval.csv"),
                 '"C:\\\\Users\\\\me\\\\runs"', "D:\\runs\\eval.csv"):
        assert machine_paths(text), text


def test_the_scanner_passes_relative_paths_and_numbers():
    for text in ('"run_dir": "results/mujoco/runs/hopper_seed0"', "runs/bz/tmp/x", "1/2/3,0.5/tmp",
                 "see https://example.org/home/page", "ratio a/b", "results/tmp/x.csv", "~/tmp/x",
                 "error: x:\\n"):
        assert machine_paths(text) == [], text


def test_committed_results_hold_no_machine_paths():
    files = result_files()
    assert len(files) > 100, "the results folder is found"
    found = {}
    for path in files:
        hits = machine_paths(path.read_text(errors="replace"))
        if hits:
            found[path.relative_to(ROOT).as_posix()] = hits[:3]
    first = dict(list(found.items())[:10])
    assert not found, f"{len(found)} files under results/ hold machine paths: {first}"


def broken_links(paths: list[Path]) -> list[str]:
    """The repository-relative names of the symbolic links in paths whose target does not exist."""
    return [p.relative_to(ROOT).as_posix() for p in paths if p.is_symlink() and not p.exists()]


def tracked(*folders: str) -> list[Path]:
    """The tracked files under folders (without git: every file under them)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", *folders], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout
        return [ROOT / p for p in out.split("\0") if p]
    except (OSError, subprocess.CalledProcessError):
        return [p for f in folders for p in (ROOT / f).rglob("*")]


def test_every_committed_link_under_results_and_studies_resolves(tmp_path):
    planted = ROOT / "results" / "test_results_paths_planted_link.csv"
    planted.symlink_to("no_such_file.csv")
    try:
        assert broken_links([planted, ROOT / "README.md"]) == [
            "results/test_results_paths_planted_link.csv"]
    finally:
        planted.unlink()
    links = [p for p in tracked("results", "studies") if p.is_symlink()]
    assert links, "the report folders link to the study logs"
    assert broken_links(links) == []


def test_bench_learning_gives_a_run_folder_inside_the_repository_relative(monkeypatch, tmp_path):
    sys.path.insert(0, str(ROOT / "scripts"))
    import bench_learning

    calls = []

    def run(cmd, cwd):
        calls.append((cmd, cwd))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(bench_learning.subprocess, "run", run)
    for root in ("runs/test_results_paths_never_written", str(tmp_path / "runs")):
        bench_learning.train(bench_learning.Bench(envs=("InvertedPendulum-v4",), methods=("DAC",),
                                                  seeds=(0,), runs_root=root))
    (inside, cwd), (outside, _) = calls
    assert cwd == ROOT and inside[inside.index("--run-dir") + 1] == (
        "runs/test_results_paths_never_written/InvertedPendulum-v4/DAC/seed0")
    expected = str(tmp_path / "runs/InvertedPendulum-v4/DAC/seed0")
    assert outside[outside.index("--run-dir") + 1] == expected
    assert not (ROOT / "runs" / "test_results_paths_never_written").exists()
