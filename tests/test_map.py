"""docs/map.md names only code that exists: every `file.py`: `name` it cites is a definition of
that file (a function, class, method as Class.method, or module-level name)."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAP = ROOT / "docs" / "map.md"
CODE = re.compile(r"`([^`]+)`")


def definitions(path: Path) -> set[str]:
    """Top-level names of a Python file, with Class.method for methods."""
    names = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef)):
            names.add(node.name)
            if isinstance(node, ast.ClassDef):
                names |= {f"{node.name}.{n.name}" for n in node.body
                          if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for t in targets:
                for n in ast.walk(t):
                    if isinstance(n, ast.Name):
                        names.add(n.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


def cited(text: str) -> list[tuple[str, str]]:
    """(file, name) for every backticked identifier that follows a backticked `file.py` (or
    `file.py: name`) in the same table cell, until the next file; text in parentheses is left
    out."""
    out = []
    for line in text.splitlines():
        for cell in line.split("|"):
            while re.search(r"\([^()]*\)", cell):  # parentheses hold flags, values, methods
                cell = re.sub(r"\([^()]*\)", "", cell)
            current = None
            for token in CODE.findall(cell):
                head, _, rest = token.partition(":")
                if head.endswith(".py") and (ROOT / head).exists():
                    current = head
                    token = rest.strip()
                    if not token:
                        continue
                if current and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_]\w*)?", token):
                    out.append((current, token))
    return out


def missing(text: str) -> list[str]:
    defs, bad = {}, []
    for file, name in cited(text):
        if file not in defs:
            defs[file] = definitions(ROOT / file)
        if name not in defs[file] and name.split(".")[0] not in defs[file] - {name}:
            bad.append(f"{file}: {name}")
        elif "." in name and name.split(".")[0] in defs[file] and name not in defs[file]:
            cls = name.split(".")[0]
            if any(d.startswith(cls + ".") for d in defs[file]):
                bad.append(f"{file}: {name}")
    return bad


def test_every_name_in_the_map_exists():
    assert missing(MAP.read_text()) == []


def test_a_planted_missing_name_is_caught():
    """Planted failure: a function that no file defines."""
    line = "| x | `meirl_mujoco.py`: `update_sac`, `no_such_function` | y |"
    assert missing(line) == ["meirl_mujoco.py: no_such_function"]
