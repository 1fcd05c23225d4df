"""No line of tracked Python is over 100 characters and no function is over 80 lines, the
project's style rules.

The files are `git ls-files '*.py'`; each long line is named as file:line, each long function as
file:function:length.
"""

from __future__ import annotations

import ast
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 100
FUNCTION_LIMIT = 80


def long_lines(path: Path, limit: int = LIMIT) -> list[int]:
    """The numbers of the lines of path longer than limit characters (line ending not counted)."""
    with open(path, encoding="utf-8", newline="") as f:
        return [n for n, line in enumerate(f, 1) if len(line.rstrip("\r\n")) > limit]


def long_functions(path: Path, limit: int = FUNCTION_LIMIT) -> list[tuple[str, int]]:
    """(name, length in lines) of each function or method of path longer than limit lines,
    decorators not counted."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    lengths = [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(tree)
               if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
    return [(name, n) for name, n in lengths if n > limit]


def tracked_python() -> list[str]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs git and the repository's .git")
    out = subprocess.run(["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout
    return [p for p in out.splitlines() if (ROOT / p).is_file()]


def test_no_tracked_python_line_over_100_characters():
    offenders = [f"{p}:{n}" for p in tracked_python() for n in long_lines(ROOT / p)]
    assert not offenders, f"lines over {LIMIT} characters:\n" + "\n".join(offenders)


def test_no_tracked_python_function_over_80_lines():
    offenders = [f"{p}:{name}:{n}" for p in tracked_python()
                 for name, n in long_functions(ROOT / p)]
    assert not offenders, (f"functions over {FUNCTION_LIMIT} lines:\n"
                           + "\n".join(offenders))


def test_checker_finds_a_101_character_line_and_accepts_100(tmp_path):
    f = tmp_path / "planted.py"
    f.write_text("x = 1\n" + "#" * 100 + "\n" + "#" * 101 + "\n")
    assert long_lines(f) == [3]
    f.write_text("#" * 100 + "\n")
    assert long_lines(f) == []


def test_checker_finds_an_81_line_function_and_accepts_80(tmp_path):
    def function(name: str, lines: int, indent: str = "") -> str:
        body = "".join(f"{indent}    x = {i}\n" for i in range(lines - 1))
        return f"{indent}def {name}():\n{body}"

    f = tmp_path / "planted.py"
    f.write_text(function("short", 80) + "\n\n" + function("long", 81)
                 + "\n\nclass C:\n" + function("method", 81, "    "))
    assert long_functions(f) == [("long", 81), ("method", 81)]
    # a decorator's line is not the function's
    f.write_text("@staticmethod\n" + function("short", 80) + "\n\nasync "
                 + function("coroutine", 80))
    assert long_functions(f) == []
