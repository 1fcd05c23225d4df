"""Every command's --help works: exit status 0 and a usage line naming the command.

The commands are the files that run as a program: each *.py at the top level, in scripts/,
variants/, tabular/ and a study's folder under studies/ with a `__main__` block (a library such
as scripts/plot_style.py has none), and each *.sh of scripts/ and studies/. The Python ones run
in this process, as `python FILE --help` or `python -m tabular.X --help` would
run them (one import of torch for all); a shell script runs in bash.

Also here: the last line meirl_atari.py prints, with and without timed learning steps.
"""

import re
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

import meirl_atari

ROOT = Path(__file__).resolve().parents[1]
MAIN_BLOCK = re.compile(r"""^if __name__ == ["']__main__["']:""", re.M)


def commands() -> list[Path]:
    folders = [ROOT, ROOT / "scripts", ROOT / "variants", ROOT / "tabular",
               *sorted(p.parent for p in (ROOT / "studies").rglob("README.md"))]
    py = [p for d in folders for p in sorted(d.glob("*.py")) if MAIN_BLOCK.search(p.read_text())]
    shell = [*sorted((ROOT / "scripts").glob("*.sh")), *sorted((ROOT / "studies").rglob("*.sh"))]
    return py + shell


def usage_line(out: str) -> str:
    """The first line of out that starts with 'usage:', or ''."""
    lines = (ln.strip() for ln in out.splitlines())
    return next((ln for ln in lines if ln.lower().startswith("usage:")), "")


def run_help(path: Path, monkeypatch, capsys) -> tuple[int, str]:
    """(exit status, stdout + stderr) of the command at path given --help."""
    if path.suffix == ".sh":
        r = subprocess.run(["bash", str(path), "--help"], capture_output=True, text=True,
                           timeout=60)
        return r.returncode, r.stdout + r.stderr
    monkeypatch.setattr(sys, "argv", [str(path), "--help"])
    # the script's folder first on the path, as `python FILE` puts it
    monkeypatch.setattr(sys, "path", [str(path.parent), *sys.path])
    monkeypatch.setenv("COLUMNS", "100")
    try:
        if path.parent.name == "tabular":
            runpy.run_module(f"tabular.{path.stem}", run_name="__main__", alter_sys=True)
        else:
            runpy.run_path(str(path), run_name="__main__")
        code = 0  # a command that returns without exiting
    except SystemExit as e:
        code = 0 if e.code is None else e.code if isinstance(e.code, int) else 1
    out = capsys.readouterr()
    return code, out.out + out.err


def test_the_commands_are_found():
    names = {p.relative_to(ROOT).as_posix() for p in commands()}
    assert {"meirl_mujoco.py", "meirl_atari.py", "sac_expert.py", "atari_expert.py",
            "mujoco_demos.py", "tabular/verify.py", "tabular/experiments.py",
            "scripts/reproduce.py", "scripts/execute_notebooks.py", "variants/atari_variants.py",
            "variants/mujoco_variants.py", "scripts/train_experts.sh"} <= names
    assert "scripts/plot_style.py" not in names and "runfiles.py" not in names


@pytest.mark.parametrize("path", commands(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_help_exits_0_with_a_usage_line(path, monkeypatch, capsys):
    code, out = run_help(path, monkeypatch, capsys)
    assert code == 0, out[-2000:]
    line = usage_line(out)
    assert line and path.name in line, out[:2000]


def test_usage_line_is_found_only_where_there_is_one():
    assert usage_line("\nusage: x.py [-h]\n\nmore") == "usage: x.py [-h]"
    assert usage_line("error: notebooks/--help does not exist") == ""


def test_a_shell_script_refuses_an_unknown_argument():
    for script, arg in (("train_experts.sh", "C"), ("rebuild_estimator_study.sh", "x")):
        r = subprocess.run(["bash", str(ROOT / "scripts" / script), arg], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 2 and r.stderr.startswith("error: ") and r.stdout == "", (script, r)


def test_done_line_gives_the_learning_speed_or_says_none_was_timed():
    timed = dict(global_step=300, learning_steps=200, learning_sps_wall=12.3456,
                 learning_sps_cpu=10.0)
    assert meirl_atari.done_line(timed) == ("done: 300 steps, learning-phase SPS 12.3 (wall), "
                                            "10 (per CPU second)")
    untimed = dict(global_step=50, learning_steps=0, learning_sps_wall=None, learning_sps_cpu=None)
    assert meirl_atari.done_line(untimed) == "done: 50 steps, no learning steps timed"
    assert "None" not in meirl_atari.done_line(untimed)
