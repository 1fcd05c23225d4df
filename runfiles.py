"""Run files shared by every command line: checkpoints with digests, resumable logs, output checks.

- `UsageError`: a user's mistake; each script's __main__ prints `error: <message>` and exits 2.
- `atomic_save` / `load_checkpoint`: a checkpoint is written to a temporary file, synced, and
  renamed into place beside a sha256 digest; the previous checkpoint is kept as `<name>.prev.pt`.
  Loading verifies the digest and falls back to the previous checkpoint with one warning line.
- `truncate_csv`: on resume, log rows written after the checkpoint's step are cut away.
- `check_writable_dir`, `check_resume_args`: refuse bad output dirs and run-altering resume changes
  before any long computation starts.
- `EvalLog` and `tb_*`: eval.csv and TensorBoard under CleanRL's tags (docs/logging.md), the
  same functions for every learner.
- `run_info`: what made a run (command, git commit, CPU, the demonstrations' mean return), the
  run_info.json that the reproduction report reads.
"""

from __future__ import annotations

import csv
import dataclasses
import errno
import hashlib
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path


class UsageError(ValueError):
    """A user's mistake; its message is one line naming the problem and the fix."""


# ----------------------------------------------------------------------------------------------
# Digests and checkpoints
# ----------------------------------------------------------------------------------------------
def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def digest_path(path) -> Path:
    return Path(str(path) + ".sha256")


def previous_path(path) -> Path:
    return Path(path).with_suffix(".prev.pt")


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_text_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_digest(path: Path) -> str | None:
    try:
        return path.read_text().split()[0]
    except (OSError, IndexError):
        return None


def atomic_save(obj, path, checkpoint: bool = True) -> None:
    """torch.save `obj` so that a kill at any instant leaves a checkpoint that loads.

    Order: the new file and its digest are written as temporaries; the current checkpoint moves to
    `.prev.pt`, then its digest; then the new digest and file move into place. A file verifies
    against either digest on disk, so every intermediate state holds at least one good checkpoint.
    checkpoint=False writes the file alone (no digest, no previous copy kept): shipped weights.
    """
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        if not checkpoint:
            os.replace(tmp, path)
            _fsync_dir(path.parent)
            return
        digest = sha256_file(tmp)
        prev = previous_path(path)
        if path.exists():
            os.replace(path, prev)
            if digest_path(path).exists():
                os.replace(digest_path(path), digest_path(prev))
        _write_text_atomic(digest_path(path), f"{digest}  {path.name}\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def load_checkpoint(path, **torch_load_kwargs):
    """Load a checkpoint written by atomic_save, verified by its digest.

    A missing, unverifiable or unreadable checkpoint falls back to `.prev.pt` with one warning line
    on stderr; UsageError if neither loads (a checkpoint without a digest beside it never does).
    """
    import torch

    path = Path(path)
    prev = previous_path(path)
    torch_load_kwargs.setdefault("map_location", "cpu")
    torch_load_kwargs.setdefault("weights_only", False)
    digests = {d for d in (_read_digest(digest_path(path)), _read_digest(digest_path(prev))) if d}
    problems = []
    for candidate in (path, prev):
        if not candidate.is_file():
            problems.append(f"{candidate.name} is missing")
            continue
        if sha256_file(candidate) not in digests:
            problems.append(f"{candidate.name} " + ("does not match its sha256 digest" if digests
                                                    else "has no sha256 digest beside it"))
            continue
        try:
            obj = torch.load(candidate, **torch_load_kwargs)
        except Exception as e:  # a truncated or garbled file: pickle, zip and torch errors alike
            problems.append(f"{candidate.name} is unreadable ({type(e).__name__})")
            continue
        if candidate == prev:
            print(f"warning: {problems[0]}; resuming from the previous checkpoint {prev}",
                  file=sys.stderr)
        return obj
    raise UsageError(f"no usable checkpoint in {path.parent}: {'; '.join(problems)}; start a new "
                     "--run-dir")


def remove_stale_tmp(folder) -> list[Path]:
    """Delete the *.tmp files a kill left behind in `folder`; returns what was removed."""
    folder = Path(folder)
    stale = sorted(folder.glob("*.tmp")) if folder.is_dir() else []
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


# ----------------------------------------------------------------------------------------------
# Random-number states, saved so that a resumed run draws what it would have drawn
# ----------------------------------------------------------------------------------------------
def rng_states(rng) -> dict:
    """The run's numpy Generator and the global torch, numpy and Python states."""
    import random

    import numpy as np
    import torch

    return {"np_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
            "numpy_global": np.random.get_state(), "python": random.getstate()}


def set_rng_states(rng, ck: dict) -> None:
    """Restore what rng_states saved (a checkpoint without the global states restores the other
    two)."""
    import random

    import numpy as np
    import torch

    rng.bit_generator.state = ck["np_rng"]
    torch.set_rng_state(ck["torch_rng"])
    if "numpy_global" in ck:
        np.random.set_state(ck["numpy_global"])
        random.setstate(ck["python"])


_LOCKS: dict = {}


def lock_run_dir(run_dir: Path) -> None:
    """Hold an exclusive lock on run_dir/run.lock for the life of this process, so a second run
    into the same folder stops with one line instead of interleaving its rows with this one's."""
    import fcntl

    key = str(Path(run_dir).resolve())
    if key in _LOCKS:  # this process holds it already (a run resumed in the same process)
        return
    f = open(Path(run_dir) / "run.lock", "a")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise UsageError(f"another process is writing {run_dir}; wait for it or choose another "
                         f"--run-dir") from None
    _LOCKS[key] = f


def hours_minutes(seconds: float) -> str:
    """A duration as h:mm (rounded to the minute)."""
    minutes = int(round(max(seconds, 0.0) / 60))
    return f"{minutes // 60}:{minutes % 60:02d}"


def done_line(result: dict, n_evals: int, final_episodes: int, wall_s: float) -> str:
    """The last line of a training run: best (with its N), final, wall-clock and where it is."""
    final = (f"final {result['final_return']:.1f} on {final_episodes} fresh episodes"
             if final_episodes else "no final evaluation")
    return (f"done: best {result['best_return']:.1f} (max over {n_evals} evaluations), {final}, "
            f"{hours_minutes(wall_s)} of wall-clock; results in {result['run_dir']}")


def save_state(modules: dict, buffers: dict, rng, args, **extra) -> dict:
    """A checkpoint's contents: each module's state_dict and each buffer's state under its name,
    the `extra` entries, every RNG and the run's arguments."""
    return {**{k: m.state_dict() for k, m in modules.items()},
            **{k: b.state() for k, b in buffers.items()}, **extra, **rng_states(rng),
            "args": dataclasses.asdict(args)}


def check_same_data(ck: dict, key: str, digest: str | None, what: str) -> None:
    """Refuse to resume on data whose sha256 differs from the one the checkpoint holds at key."""
    if ck.get(key) != digest:
        raise UsageError(f"--resume with {what} other than those the checkpoint was written with "
                         f"(sha256 {str(ck.get(key))[:12]}, now {str(digest)[:12]}); resume with "
                         f"the same {what} or start a new --run-dir")


def restore_state(ck: dict, modules: dict, buffers: dict, rng) -> None:
    """Load what save_state stored into the same modules, buffers and RNGs."""
    for k, m in modules.items():
        m.load_state_dict(ck[k])
    for k, b in buffers.items():
        b.load(ck[k])
    set_rng_states(rng, ck)


# ----------------------------------------------------------------------------------------------
# Logs
# ----------------------------------------------------------------------------------------------
def _step_of(row: list[str]) -> float:
    try:
        return float(row[0])
    except (IndexError, ValueError):
        return math.nan


def truncate_csv(path, max_step: int) -> None:
    """On resume, keep the header and the rows with step <= max_step, each once.

    A row cut short by a kill (fewer fields than the header) is dropped as well.
    """
    path = Path(path)
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    width = len(rows[0])
    keep = rows[:1] + [r for r in rows[1:] if len(r) == width and _step_of(r) <= max_step]
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    with os.fdopen(fd, "w", newline="") as f:
        csv.writer(f).writerows(keep)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------------
# Checks made before a run starts
# ----------------------------------------------------------------------------------------------
def check_seed(seed: int, flag: str = "--seed") -> None:
    """Seeds every generator here accepts (numpy's legacy seeding stops at 2^32 - 1; episode offsets
    are added)."""
    if not 0 <= seed < 2**31:
        raise UsageError(f"{flag} must be in [0, 2^31), got {seed}")


def check_positive(args, names) -> None:
    """Each named field of args must be a finite number > 0."""
    for name in names:
        value = getattr(args, name)
        if not (value > 0 and math.isfinite(value)):
            raise UsageError(f"--{name.replace('_', '-')} must be a finite number > 0, got {value}")


def check_range(args, name: str, low, high) -> None:
    """The named field of args must be a finite number in [low, high]."""
    value = getattr(args, name)
    if not (low <= value <= high and math.isfinite(value)):
        raise UsageError(f"--{name.replace('_', '-')} must be a finite number in [{low}, {high}], "
                         f"got {value}")


def check_writable_dir(path, flag: str = "--run-dir") -> Path:
    """Refuse an output dir that is a file, lies under a file, or cannot be written; creates
    nothing."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag} {path} is a file, not a directory; choose another {flag}")
    existing = path
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        raise UsageError(f"{flag} {path} lies under {existing}, which is a file; choose another "
                         f"{flag}")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {path}: {existing} is not writable; choose another {flag}")
    return path


def _normalise(value):
    return list(value) if isinstance(value, tuple) else value


def check_resume_args(stored: dict, new: dict, may_grow=("total_timesteps",), ignore=(),
                      defaults: dict | None = None) -> tuple[list[str], str | None]:
    """Compare a resumed run's arguments with the ones its checkpoint was written with.

    Returns (changed, note): `changed` lists the fields whose new value alters the run (a field in
    `may_grow` alters it only when it shrinks); `note` says which fields grew, or is None. Fields in
    `ignore` never alter the run; a field the stored record lacks is compared with `defaults`.
    """
    changed, grown = [], []
    for key in sorted(new):
        if key in ignore:
            continue
        if key in stored:
            old = stored[key]
        elif defaults is not None and key in defaults:
            old = defaults[key]
        else:
            changed.append(key)
            continue
        old, value = _normalise(old), _normalise(new[key])
        if old == value:
            continue
        if (key in may_grow and isinstance(old, (int, float))
                and isinstance(value, (int, float)) and value > old):
            grown.append(f"--{key.replace('_', '-')} {old} -> {value}")
        else:
            changed.append(key)
    note = f"extending the run: {', '.join(grown)}" if grown else None
    return changed, note


def flag_names(fields) -> str:
    return ", ".join(f"--{f.replace('_', '-')}" for f in fields)


def start_run(run_dir: Path, args, demo_return: float | None) -> None:
    """A fresh run's folder: created and locked, with its args.json and run_info.json."""
    run_dir.mkdir(parents=True, exist_ok=True)
    lock_run_dir(run_dir)
    (run_dir / "args.json").write_text(json.dumps(dataclasses.asdict(args), indent=2) + "\n")
    (run_dir / "run_info.json").write_text(json.dumps(run_info(demo_return), indent=2) + "\n")


def open_run(args, ignore=(), grow_note: str = "") -> tuple[Path, Path, dict | None]:
    """The run folder of a dataclass `args` (run_dir, resume): refuse to overwrite a run, or load
    its checkpoint for --resume with the arguments checked against the stored ones (fields in
    `ignore` and TRACKING_FIELDS may differ); --track without wandb is refused. Returns (run_dir,
    checkpoint path, the checkpoint or None)."""
    check_tracking(args)
    ignore = (*ignore, *TRACKING_FIELDS)
    run_dir = check_writable_dir(args.run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    if not args.resume:
        if run_dir.exists() and any(run_dir.iterdir()):
            raise UsageError(f"{run_dir} already holds a run: pass --resume to continue it or "
                             f"choose another --run-dir")
        return run_dir, ckpt_path, None
    if not run_dir.is_dir() or not any(run_dir.glob("checkpoint*.pt")):
        raise UsageError(f"--resume given but {ckpt_path} does not exist")
    lock_run_dir(run_dir)
    remove_stale_tmp(run_dir)
    ck = load_checkpoint(ckpt_path)
    defaults = {f.name: f.default for f in dataclasses.fields(args)}
    changed, note = check_resume_args(ck["args"], dataclasses.asdict(args), ignore=ignore,
                                      defaults=defaults)
    if changed:
        raise UsageError(f"--resume with different {flag_names(changed)} than {ckpt_path} was "
                         f"written with; resume with the stored values or start a new --run-dir")
    if note:
        print(note + grow_note, file=sys.stderr)
    return run_dir, ckpt_path, ck


class EvalLog:
    """A run's eval.csv (on resume, cut back to the checkpoint's step first) and its TensorBoard
    events under run_dir/tb, in CleanRL's tags: evaluations, training episodes, losses, SPS."""

    def __init__(self, run_dir: Path, fields: list[str], start_step: int, resumed: bool, args):
        self.fields, self.log = fields, CsvLog(run_dir / "eval.csv", fields, start_step, resumed)
        self.writer = tb_writer(run_dir, start_step, resumed, args)

    def write(self, row: dict) -> None:
        """One evaluation row (floats to 6 significant digits); in TensorBoard, every entry."""
        self.log.write({k: f"{row[k]:.6g}" if isinstance(row[k], float) else row[k]
                        for k in self.fields})
        tb_eval(self.writer, row)
        self.writer.flush()  # a kill loses no event from before the next checkpoint

    def train(self, step: int, losses: dict, sps: float, episodes=()) -> None:
        """After an env step: the training episodes (return, length) that ended at it; every
        SCALARS_EVERY steps, the latest losses and SPS (a 'return' entry, the latest evaluation's,
        is eval/return)."""
        for ret, length in episodes:
            tb_episode(self.writer, step, ret, length)
        if step % SCALARS_EVERY == 0:
            tb_losses(self.writer, step, {k: v for k, v in losses.items() if k != "return"}, sps)
        if episodes or step % SCALARS_EVERY == 0:
            self.writer.flush()

    def close(self) -> None:
        self.log.close()
        self.writer.close()
        finish_tracking()


class CsvLog:
    """An append-mode CSV log with a header row: on resume cut back to the checkpoint's step first;
    each row a dict, written as given (a field it lacks left empty) and flushed."""

    def __init__(self, path: Path, fields: list[str], start_step: int, resumed: bool):
        if resumed:
            truncate_csv(path, start_step)
        self.fields, self.file = fields, open(path, "a", newline="")
        self.csv = csv.writer(self.file)
        if self.file.tell() == 0:
            self.csv.writerow(fields)

    def write(self, row: dict) -> None:
        self.csv.writerow([row.get(k, "") for k in self.fields])
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class Timer:
    """Seconds spent in the loop's steps, and in the learning phase alone (the ETA's rate)."""

    def __init__(self, start_step: int):
        self.start_step, self.total, self.train, self.train_steps = start_step, 0.0, 0.0, 0
        self.wall0, self.t = time.time(), 0.0

    def start(self):
        self.t = time.perf_counter()

    def stop(self, training: bool):
        dt = time.perf_counter() - self.t
        self.total += dt
        if training:
            self.train, self.train_steps = self.train + dt, self.train_steps + 1

    def sps(self, step):
        return (step - self.start_step) / max(self.total, 1e-9)

    def train_sps(self):
        return self.train_steps / self.train if self.train_steps else math.nan

    def summary(self, step) -> dict:
        return {"steps": step - self.start_step, "sps": self.sps(step),
                "train_steps": self.train_steps,
                "train_sps": self.train_steps / max(self.train, 1e-9)}


# ----------------------------------------------------------------------------------------------
# TensorBoard under CleanRL's tags (docs/logging.md), and Weights & Biases with --track
# ----------------------------------------------------------------------------------------------
SCALARS_EVERY = 200  # env steps between the points of losses/* and charts/SPS
# fields that change what is logged, never what a run computes: a resume may change them
TRACKING_FIELDS = ("track", "capture_video", "wandb_project_name", "wandb_entity")
WANDB_PROJECT = "meirl"  # the project without --wandb-project-name or WANDB_PROJECT


def check_tracking(args) -> None:
    """--track needs wandb, an optional dependency: refused where it is not installed."""
    if not getattr(args, "track", False):
        return
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise UsageError("--track needs wandb, which is not installed: pip install wandb, or drop "
                         "--track") from None


def start_tracking(args, run_dir: Path) -> None:
    """wandb.init as CleanRL calls it: the run's TensorBoard events synced, its arguments as the
    config, named after its folder, wandb's files under run_dir/wandb."""
    import wandb

    project = getattr(args, "wandb_project_name", None) or os.environ.get("WANDB_PROJECT")
    entity = getattr(args, "wandb_entity", None) or os.environ.get("WANDB_ENTITY")
    wandb.init(project=project or WANDB_PROJECT, entity=entity, sync_tensorboard=True,
               config=dataclasses.asdict(args), name=Path(run_dir).name, dir=str(run_dir))


def hyperparameters(args) -> str:
    """CleanRL's hyper-parameter table, a Markdown table of every argument (a dataclass's fields
    or an argparse.Namespace's)."""
    fields = dataclasses.asdict(args) if dataclasses.is_dataclass(args) else vars(args)
    rows = "\n".join(f"|{k}|{v}|" for k, v in fields.items())
    return "|param|value|\n|-|-|\n" + rows


def tb_writer(run_dir: Path, start_step: int, resumed: bool, args):
    """The run's SummaryWriter on run_dir/tb (synced to wandb with --track). A fresh run starts
    with the hyper-parameter table; a resumed one purges the events past the checkpoint's step,
    which it writes again (the checkpoint's own step was logged before it was saved)."""
    from torch.utils.tensorboard import SummaryWriter

    if getattr(args, "track", False):
        start_tracking(args, run_dir)  # before the writer: wandb patches TensorBoard's
    writer = SummaryWriter(str(run_dir / "tb"), purge_step=start_step + 1 if resumed else None)
    if not resumed:
        writer.add_text("hyperparameters", hyperparameters(args))
    writer.flush()  # the purge is on disk before the run goes on
    return writer


def tb_episode(writer, step: int, ret: float, length: int) -> None:
    """A finished training episode: its return (the env's reward) and length."""
    writer.add_scalar("charts/episodic_return", ret, step)
    writer.add_scalar("charts/episodic_length", length, step)


def tb_losses(writer, step: int, losses: dict, sps: float) -> None:
    """The latest value of every loss (and statistic) the learner's steps computed, and SPS."""
    for name, value in losses.items():
        writer.add_scalar(f"losses/{name}", float(value), step)
    writer.add_scalar("charts/SPS", sps, step)


EVAL_TAGS = {"return_mean": "eval/return", "length": "eval/length"}


def tb_eval(writer, row: dict) -> None:
    """An evaluation row: eval/return and eval/length (the episodes' means), eval/<name> else."""
    for k, v in row.items():
        if k != "step":
            writer.add_scalar(EVAL_TAGS.get(k, f"eval/{k}"), v, row["step"])


def finish_tracking() -> None:
    """Close the wandb run that start_tracking opened, if any."""
    wandb = sys.modules.get("wandb")
    if wandb is not None and wandb.run is not None:
        wandb.finish()


# ----------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------
def parse_cli(cls, argv: list[str] | None, subcommands: dict | None = None):
    """tyro.cli (or tyro's subcommand CLI over `subcommands`), with its boxed parse error turned
    into one UsageError line."""
    import contextlib
    import io

    import tyro

    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            if subcommands is not None:
                return tyro.extras.subcommand_cli_from_dict(subcommands, args=argv)
            return tyro.cli(cls, args=argv)
    except SystemExit as e:
        if e.code == 0:
            sys.stderr.write(captured.getvalue())
            raise
        raise UsageError(parse_error_line(captured.getvalue())) from None


def parse_error_line(text: str) -> str:
    """The first section of tyro's boxed error message, on one line."""
    lines = [ln.strip().strip("│╭╮╰╯").strip() for ln in text.splitlines()[1:]]
    first = []
    for ln in lines:
        if not ln.strip("─ ") or ln.startswith("──"):
            break
        first.append(ln)
    return " ".join(" ".join(first or lines).split()) or "cannot parse the command line; see --help"


def run_cli(main, cls, argv: list[str] | None = None) -> int:
    """A command line's entry point: parse argv into `cls`, run `main` on it and return its exit
    status (0 unless main returns an int); a user's mistake prints one `error: ...` line and returns
    2."""
    try:
        result = main(parse_cli(cls, argv))
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the run continues from its last checkpoint with the same command and "
              "--resume", file=sys.stderr)
        return 130
    except OSError as e:
        if e.errno != errno.ENOSPC:
            raise
        print(f"error: the disk is full ({e.filename or 'writing the run'}); free space, then the "
              f"same command with --resume continues from the last checkpoint", file=sys.stderr)
        return 1
    return result if isinstance(result, int) else 0


def run_info(demo_return: float | None) -> dict:
    """What made this run: the command line, the code's git commit and the tracked files that
    differed from it (if in a git checkout), the start time, the CPU's vector unit and the mean
    return of the demonstrations it imitates (both differ between machines:
    docs/mujoco_experts.md)."""
    import subprocess

    import torch

    def git(*cmd):
        try:
            return subprocess.run(["git", "-C", str(Path(__file__).parent), *cmd],
                                  capture_output=True, text=True, timeout=10).stdout
        except (OSError, subprocess.SubprocessError):
            return ""

    commit = git("rev-parse", "HEAD").strip() or None
    changed = [line[3:] for line in git("status", "--porcelain",
                                        "--untracked-files=no").splitlines() if line.strip()]
    return {"command": [Path(sys.argv[0]).name, *sys.argv[1:]], "git_commit": commit,
            "uncommitted_changes": changed if commit else None,
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "host": __import__("socket").gethostname(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "demo_return_mean": None if demo_return is None else float(demo_return)}
