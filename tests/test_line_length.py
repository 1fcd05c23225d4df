"""No line of tracked Python is over 100 characters, the project's style rule.

The files are `git ls-files '*.py'`; each offender is named as file:line.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 100


def long_lines(path: Path, limit: int = LIMIT) -> list[int]:
    """The numbers of the lines of path longer than limit characters (line ending not counted)."""
    with open(path, encoding="utf-8", newline="") as f:
        return [n for n, line in enumerate(f, 1) if len(line.rstrip("\r\n")) > limit]


def tracked_python() -> list[str]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs git and the repository's .git")
    out = subprocess.run(["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout
    return [p for p in out.splitlines() if (ROOT / p).is_file()]


def test_no_tracked_python_line_over_100_characters():
    offenders = [f"{p}:{n}" for p in tracked_python() for n in long_lines(ROOT / p)]
    assert not offenders, f"lines over {LIMIT} characters:\n" + "\n".join(offenders)


def test_checker_finds_a_101_character_line_and_accepts_100(tmp_path):
    f = tmp_path / "planted.py"
    f.write_text("x = 1\n" + "#" * 100 + "\n" + "#" * 101 + "\n")
    assert long_lines(f) == [3]
    f.write_text("#" * 100 + "\n")
    assert long_lines(f) == []
