"""The repository stands on its own: no tracked code, script or notebook reads a path outside it.

A user's clone holds only the tracked files, so a path that leaves the repository (a parent folder,
an absolute path of the machine the project was developed on) or a citation of a file the clone
does not have works only here. The scanner looks at the tracked *.py, *.sh, *.ipynb files and
.ci/run; for a notebook, at its cells' sources (not its saved outputs). Data files (a run's
args.json records where it ran) are records, not reads, and are not scanned.
"""

import json
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CODE_SUFFIXES = (".py", ".sh", ".ipynb")
# (name, pattern): each one a way of reaching outside the repository
OUTSIDE = [
    ("parent of the repository root", re.compile(r"\bROOT\s*\.\s*parents?\b")),
    ("relative path out of the repository", re.compile(r"""["'`(\s]\.\./""")),
    ("os.pardir", re.compile(r"\bos\.pardir\b")),
    ("absolute path of a developer machine",
     re.compile(r"""(?<![\w.])/(?:work|home|root|Users|mnt)/""")),
    ("the project's shared folder", re.compile(r"""["'/]shared["']\s*/|\bshared/paper\b""")),
    ("a notes file that is not in the repository", re.compile(r"\bNOTES\.md\b")),
]
DOC_LINK = re.compile(r"\bdocs/[\w./-]+?\.md\b")


def tracked_files() -> list[Path]:
    """The tracked files (what a clone has); a copy without git falls back to every file but the
    venv and runs."""
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout
        return [ROOT / p for p in out.splitlines()]
    except (OSError, subprocess.CalledProcessError):
        skip = {".venv", "runs", "demos", ".git"}
        return [p for p in ROOT.rglob("*") if p.is_file()
                and not skip & set(p.relative_to(ROOT).parts)]


def code_files() -> list[Path]:
    here = Path(__file__).resolve()
    return [p for p in tracked_files() if p.is_file() and p.resolve() != here
            and (p.suffix in CODE_SUFFIXES or p.relative_to(ROOT).as_posix() == ".ci/run")]


def source_text(path: Path) -> str:
    """A file's code; a notebook's cell sources joined (its outputs are results, not code)."""
    if path.suffix == ".ipynb":
        cells = json.loads(path.read_text())["cells"]
        return "\n".join("".join(c["source"]) if isinstance(c["source"], list) else c["source"]
                         for c in cells)
    return path.read_text()


def outside_reads(text: str) -> list[str]:
    """'line N: what' for each line of text that reaches outside the repository or cites a missing
    doc."""
    found = []
    for n, line in enumerate(text.splitlines(), 1):
        found += [f"line {n}: {name}: {line.strip()[:100]}" for name, pat in OUTSIDE
                  if pat.search(line)]
        found += [f"line {n}: cites {m} that is not in the repository"
                  for m in DOC_LINK.findall(line)
                  if not (ROOT / m).is_file()]
    return found


def test_the_scan_covers_the_code_scripts_and_notebooks():
    names = {p.relative_to(ROOT).as_posix() for p in code_files()}
    assert {"meirl_mujoco.py", "meirl_atari.py", "scripts/bench_learning.py",
            "notebooks/walkthrough.ipynb", "scripts/train_experts.sh", ".ci/run",
            "variants/mujoco_variants.py", "mujoco_nets.py"} <= names


@pytest.mark.parametrize("path", code_files(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_tracked_file_reads_outside_the_repository(path):
    assert outside_reads(source_text(path)) == []


# ----------------------------------------------------------------------------- planted cases


@pytest.mark.parametrize("line", [
    'PAPER = ROOT.parent / "shared" / "paper" / "results.csv"',
    'paper_csv: str = "/work/shared/paper/results.csv"',
    'open("../shared/paper/results.csv")',
    'json.load(open("/home/alice/runs/x.json"))',
    'p = os.path.join(here, os.pardir, "data")',
    '"""mask = no bootstrap (survival bias, NOTES.md)"""',
    '"""see docs/no_such_document.md"""',
])
def test_planted_outside_reads_are_flagged(line):
    assert outside_reads(line) != []


@pytest.mark.parametrize("line", [
    'ROOT = Path(__file__).resolve().parents[1]',
    'PAPER_CSV = ROOT / "results" / "paper" / "results.csv"',
    'out: str = "results/atari/random_play/random_baseline.csv"',
    'x = a / b / c  # shared weights',
    'subprocess.run(["python", "-m", "pytest"], stdout=open("/dev/null", "w"))',
    '"""the derivation is in docs/meirl_mujoco.md"""',
    'url = "https://github.com/vwxyzjn/cleanrl/blob/master/cleanrl/sac_continuous_action.py"',
])
def test_legitimate_lines_are_not_flagged(line):
    assert outside_reads(line) == []


LINK = re.compile(r"\]\(([^)\s]+)\)")


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def broken_links(md: Path) -> list[str]:
    """Relative links of a markdown file whose target file (or heading anchor) does not exist."""
    bad = []
    for target in LINK.findall(md.read_text()):
        if re.match(r"[a-z]+:", target):
            continue  # a URL
        path, _, anchor = target.partition("#")
        dest = (md.parent / path).resolve() if path else md
        if not dest.exists():
            bad.append(target)
        elif anchor and dest.suffix == ".md":
            headings = re.findall(r"^#+ (.+)$", dest.read_text(), flags=re.M)
            if anchor not in {github_anchor(h) for h in headings}:
                bad.append(target)
    return bad


def markdown_files() -> list[Path]:
    return [p for p in tracked_files() if p.suffix == ".md" and p.is_file()]


@pytest.mark.parametrize("md", markdown_files(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_markdown_links_resolve_inside_the_repository(md):
    assert broken_links(md) == []


def test_planted_broken_links_are_flagged(tmp_path):
    (tmp_path / "a.md").write_text("# Design choices, where the paper is silent\n")
    md = tmp_path / "b.md"
    md.write_text("[ok](a.md#design-choices-where-the-paper-is-silent) [url](https://x.org/y) "
                  "[gone](missing.md) [bad anchor](a.md#nowhere)\n")
    assert broken_links(md) == ["missing.md", "a.md#nowhere"]
