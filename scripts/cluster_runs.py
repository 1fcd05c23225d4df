"""A run's files between the Ray node that trains it and the driver of scripts/reproduce.py.

A node keeps its runs (checkpoints included) under its node root: $REPRODUCE_NODE_ROOT where the
node's Ray was started with it, else the driver's --out-root at the same path. A task returns the
run's small files (eval.csv, final.json, args.json, run_info.json, TensorBoard events, its log),
never its checkpoints, and the driver writes them under its own --out-root; so a cluster without a
shared file system gives the driver the same files as one machine does. The driver also records
on which node each run lives (placement.json), so that the next sweep sends the run back there,
to its checkpoint or its finished files.
"""

from __future__ import annotations

import fnmatch
import json
import os
from pathlib import Path

NODE_ROOT_ENV = "REPRODUCE_NODE_ROOT"
# what stays on the node: the checkpoints and their digests, the run lock, half-written files
KEPT_ON_NODE = ("checkpoint*", "run.lock", "*.tmp")
MAX_FILE_BYTES = 16 * 2**20  # a file above this stays on the node too
PLACEMENT = "placement.json"


def node_root(driver_root: str) -> Path:
    """Where this node keeps its runs: $REPRODUCE_NODE_ROOT (~ expanded; a relative path counts from
    the home folder, since a Ray task's working folder is a temporary copy of the code), else the
    driver's out-root."""
    value = os.environ.get(NODE_ROOT_ENV)
    if not value:
        return Path(driver_root)
    path = Path(value).expanduser()
    return path if path.is_absolute() else Path.home() / path


def path_arg(path: Path, cwd: Path) -> str:
    """A path as a trainer started in cwd is given it: relative when inside cwd, so that the files
    a run records hold no machine path."""
    path, cwd = Path(os.path.abspath(path)), Path(os.path.abspath(cwd))
    return str(path.relative_to(cwd)) if path.is_relative_to(cwd) else str(path)


def localize(args, prefixes, dest: str) -> list[str]:
    """args with each path under one of the prefixes (the driver's out-root, as the commands name
    it) moved under dest (the node's)."""
    out = []
    for a in args:
        for p in prefixes:
            if a == p or a.startswith(p.rstrip("/") + "/"):
                a = dest + a[len(p.rstrip("/")):]
                break
        out.append(a)
    return out


def kept_on_node(rel: str, size: int) -> bool:
    return size > MAX_FILE_BYTES or any(fnmatch.fnmatch(Path(rel).name, k) for k in KEPT_ON_NODE)


def small_files(run_dir: Path) -> tuple[dict[str, bytes], list[str]]:
    """The files of run_dir a task returns (path relative to run_dir -> bytes), and the ones it
    leaves on the node."""
    files, kept = {}, []
    if not run_dir.is_dir():
        return files, kept
    for p in sorted(run_dir.rglob("*")):
        if not p.is_file() or p.is_symlink():
            continue
        rel = p.relative_to(run_dir).as_posix()
        if kept_on_node(rel, p.stat().st_size):
            kept.append(rel)
        else:
            files[rel] = p.read_bytes()
    return files, kept


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def store_files(run_dir: Path, files: dict[str, bytes]) -> int:
    """Write the returned files under run_dir, each atomically; a file that already holds the same
    bytes (the driver on the node itself) is left untouched. Returns how many were written."""
    written = 0
    for rel, data in files.items():
        path = run_dir / rel
        if not Path(os.path.abspath(path)).is_relative_to(os.path.abspath(run_dir)):
            raise ValueError(f"a returned file lies outside its run folder: {rel}")
        try:
            if path.read_bytes() == data:
                continue
        except OSError:
            pass
        write_atomic(path, data)
        written += 1
    return written


def merge_log(path: Path, text: str) -> None:
    """The driver's copy of a run's log: the node's log, after the driver's own copy where that one
    is not the node's beginning (the run trained on another node before)."""
    try:
        mine = path.read_text(errors="replace")
    except OSError:
        mine = ""
    # where the node's log begins in the driver's copy (its first line, the first command): from
    # there on, the node's is the newer
    key = text.split("\n", 1)[0]
    i = mine.find(key) if key else -1
    while i >= 0 and not text.startswith(mine[i:]):
        i = mine.find(key, i + 1)
    merged = (mine[:i] if i >= 0 else mine) + text
    if merged != mine:
        write_atomic(path, merged.encode())


def read_placement(out_root: Path) -> dict:
    """run name -> {"node_id", "host", "node_root"} of the node that last trained it."""
    try:
        data = json.loads((out_root / PLACEMENT).read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def record_placement(out_root: Path, name: str, where: dict) -> None:
    data = read_placement(out_root)
    data[name] = where
    write_atomic(out_root / PLACEMENT, (json.dumps(data, indent=1, sort_keys=True) + "\n").encode())
