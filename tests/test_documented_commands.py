"""Every command line the documentation shows parses with the current flags.

The commands are the `python meirl_mujoco.py ...`, `python meirl_atari.py ...`,
`python variants/mujoco_variants.py ...`, `python variants/atari_variants.py ...`,
`python sac_expert.py ...` and `python learned_reward.py ...` lines inside code spans or code
blocks (fenced or indented) of README.md, docs/*.md and results/**/README.md. Each one's
arguments go through its script's Args with runfiles.parse_cli, as its __main__ would parse them;
nothing runs. A reader copies these lines, so a flag that a script does not have (say one that
only the engine in variants/ holds) fails here. A run's recorded command (run_info.json) is a
record, not an instruction, and is not read.

What the parser cannot judge is left out: a placeholder value (`<name>`, `$seed`, `S`, `ENV`,
`...`) drops out with its flag, and the flag itself must still be one of the script's fields;
a line that ends in a shell continuation with no next line is skipped; `--help` is skipped
(test_help.py runs it).
"""

from __future__ import annotations

import dataclasses
import importlib
import re
import shlex
from pathlib import Path

import pytest

from runfiles import UsageError, parse_cli

ROOT = Path(__file__).resolve().parents[1]
# the script as a command names it -> its module
SCRIPTS = {
    "meirl_mujoco.py": "meirl_mujoco",
    "meirl_atari.py": "meirl_atari",
    "variants/mujoco_variants.py": "variants.mujoco_variants",
    "variants/atari_variants.py": "variants.atari_variants",
    "sac_expert.py": "sac_expert",
    "learned_reward.py": "learned_reward",
}
_NAMES = "|".join(re.escape(s) for s in sorted(SCRIPTS, key=len, reverse=True))
COMMAND = re.compile(rf"(?:^|[\s/;&|(])python[0-9.]*\s+(?:\./)?({_NAMES})(?=\s|$)(.*)")
# where a shell command ends: a separator, a pipe, a redirection
SHELL_END = re.compile(r"\s(?:;|&&|\|\|?|\d*>>?|&(?=\s|$)|<(?=\s))")
# a `<...>` placeholder may hold spaces, so it becomes one token before the line is split
ANGLED = re.compile(r"<[^<>]*>")
PLACEHOLDER = re.compile(r"@placeholder@|\$|\.\.\.|…|^[A-Z][A-Z0-9_]*$")
FENCE = re.compile(r"^\s*(```|~~~)")
INDENTED = re.compile(r"^(?: {4}|\t)")
SPAN = re.compile(r"(`+)(.+?)\1", re.S)


def documents() -> list[Path]:
    docs = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    return docs + sorted((ROOT / "results").rglob("README.md")) + sorted(
        (ROOT / "studies").rglob("README.md"))


def code_texts(text: str) -> list[tuple[int, str]]:
    """(line number, code) for each line of a fenced or indented code block (shell continuations
    joined) and each code span; an indented line with a backtick is prose (a list's paragraph)."""
    out: list[tuple[int, str]] = []
    lines = text.splitlines()
    fenced, indented, para, para_start = False, False, [], 0

    def flush():
        for m in SPAN.finditer(" ".join(para)):
            out.append((para_start, " ".join(m.group(2).split())))
        para.clear()

    def is_code(k: int) -> bool:
        return fenced if not INDENTED.match(lines[k]) else fenced or "`" not in lines[k]

    i = 0
    while i < len(lines):
        line = lines[i]
        if FENCE.match(line):
            flush()
            fenced, indented = not fenced, False
        elif fenced or (INDENTED.match(line) and "`" not in line and (indented or not para)):
            flush()
            indented = not fenced
            start, code = i + 1, line
            while code.rstrip().endswith("\\"):
                if i + 1 >= len(lines) or FENCE.match(lines[i + 1]) or not is_code(i + 1):
                    code = ""  # a continuation with nothing to join
                    break
                i += 1
                code = code.rstrip()[:-1] + " " + lines[i].strip()
            if code.strip():
                out.append((start, code))
        elif line.strip():
            indented = False
            if not para:
                para_start = i + 1
            para.append(line.strip())
        else:
            flush()
        i += 1
    flush()
    return out


def commands_in(text: str) -> list[tuple[int, str, str]]:
    """(line number, script, its argument string) for each command in a markdown text."""
    found = []
    for lineno, code in code_texts(text):
        for m in COMMAND.finditer(code):
            rest = SHELL_END.split(" " + m.group(2), maxsplit=1)[0]
            if rest.rstrip().endswith("\\"):
                continue
            found.append((lineno, m.group(1), rest.strip()))
    return found


def field_name(flag: str) -> str:
    return flag.lstrip("-").split("=", 1)[0].replace("-", "_")


def split_args(rest: str) -> tuple[list[str], list[str]] | None:
    """(argv to parse, flags whose placeholder value was dropped); None to skip the command."""
    try:
        tokens = shlex.split(ANGLED.sub("@placeholder@", rest), comments=True)
    except ValueError:
        return None
    argv, dropped = [], []
    for tok in tokens:
        if tok in ("-h", "--help"):
            return None
        flag, eq, value = tok.partition("=") if tok.startswith("--") else ("", "", "")
        if eq and PLACEHOLDER.search(value):
            if PLACEHOLDER.search(flag):
                return None
            dropped.append(flag)
        elif PLACEHOLDER.search(tok):
            if tok.startswith("-"):
                return None  # the flag itself is a placeholder
            if argv and argv[-1].startswith("--") and "=" not in argv[-1]:
                dropped.append(argv.pop())
        else:
            argv.append(tok)
    return argv, dropped


def check(script: str, rest: str) -> str | None:
    """None when the command parses; else why not."""
    split = split_args(rest)
    if split is None:
        return None
    argv, dropped = split
    args_cls = importlib.import_module(SCRIPTS[script]).Args
    fields = {f.name for f in dataclasses.fields(args_cls)}
    for flag in dropped:
        name = field_name(flag)
        if name not in fields and not (name.startswith("no_") and name[3:] in fields):
            return f"unknown flag {flag}"
    try:
        parse_cli(args_cls, argv)
    except UsageError as e:
        return str(e)
    except SystemExit as e:  # --help-like exits that slipped through
        return None if e.code == 0 else f"exit {e.code}"
    return None


def all_commands() -> list[tuple[str, int, str, str]]:
    return [(str(p.relative_to(ROOT)), n, script, rest)
            for p in documents() for n, script, rest in commands_in(p.read_text())]


def test_the_extractor_finds_the_documented_commands():
    found = all_commands()
    scripts = {script for _, _, script, _ in found}
    assert scripts == set(SCRIPTS), f"no documented command of {set(SCRIPTS) - scripts}"
    assert len(found) > 50


def test_every_documented_command_parses():
    bad = [f"{path}:{n}: python {script} {rest}\n    -> {why}"
           for path, n, script, rest in all_commands()
           if (why := check(script, rest)) is not None]
    assert not bad, "documented commands that do not parse:\n" + "\n".join(bad)


PLANTED = """\
Run it:

```bash
python meirl_mujoco.py --env-id Hopper-v4 --seed 0 \\
    --no-such-flag 3 > log.txt
OMP_NUM_THREADS=1 python variants/mujoco_variants.py --env-id Hopper-v4 --method dac
python meirl_mujoco.py --env-id Hopper-v4 --seed $s --made-up-seed $s
```

and `python meirl_mujoco.py --env-id Hopper-v4
--method dac` across a line, `python meirl_atari.py --game SpaceInvaders --run-dir runs/<name>`.

    python meirl_atari.py --game SpaceInvaders \\
        --burn-in 8
"""


def test_a_planted_unknown_flag_is_caught():
    found = commands_in(PLANTED)
    assert [(n, s) for n, s, _ in found] == [
        (4, "meirl_mujoco.py"), (6, "variants/mujoco_variants.py"), (7, "meirl_mujoco.py"),
        (10, "meirl_mujoco.py"), (10, "meirl_atari.py"), (13, "meirl_atari.py")]
    verdicts = [check(s, rest) for _, s, rest in found]
    assert "no-such-flag" in verdicts[0].replace("_", "-")
    assert verdicts[1] is None  # the engine has --method
    assert verdicts[2] == "unknown flag --made-up-seed"  # a placeholder drops its value only
    assert verdicts[3] is not None and "method" in verdicts[3]  # the teaching file has no --method
    assert verdicts[4] is None
    assert verdicts[5] is not None and "burn-in" in verdicts[5]  # an indented block, joined
    assert check("variants/atari_variants.py", "--game SpaceInvaders --burn-in 8") is None
    assert check("meirl_mujoco.py", "--env-id Hopper-v4 --seed S") is None
    assert check("meirl_mujoco.py", "--seed not-a-number") is not None
