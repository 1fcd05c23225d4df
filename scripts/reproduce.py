"""Reproduce one of the paper's result tables: expand its rows into runs, run them on Ray, report.

    python scripts/reproduce.py --table stochastic_main --envs Hopper-v4 --seeds 0 5 10 \
        --budget-scale 0.3 --dry-run
    python scripts/reproduce.py --table stochastic_main --envs Hopper-v4 --seeds 0 5 10 \
        --budget-scale 0.3 --yes  # above 4 estimated CPU-hours: --yes
    python scripts/reproduce.py --table stochastic_main --envs Hopper-v4 --report
    python scripts/reproduce.py --table ablation_policy --budget-scale 0.1 --address auto --yes

The rows come from results/paper/results.csv (the model-capacity ablation, which the paper gives as
a figure only, from CAPACITY below). Every (row, seed) is one run of variants/mujoco_variants.py
(the engine with meirl_mujoco.py's ME-IRL and its baselines and ablations as flags),
variants/atari_variants.py or scripts/imitation_baselines.py (GAIL, AIRL) in its own process,
launched by a Ray task holding one CPU and the run's memory. Rerunning the same command skips
finished runs, resumes unfinished ones from their checkpoints, and reports failed ones with the last
line of their log; the sweep goes on past a failure. On a cluster (--address) the code reaches the
nodes as Ray's working_dir, each run stays on its node with its checkpoints, and the task returns
the run's small files, which the driver writes under its --out-root (scripts/cluster_runs.py).
--report rebuilds the statistics (interquartile mean and 95% stratified bootstrap confidence
intervals), learning curves and a markdown table next to the paper's numbers from the eval.csv logs
alone. docs/reproduce.md explains the statistics and the layout of --out-root.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import json
import math
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import cluster_runs as cr  # noqa: E402
from runfiles import UsageError, check_seed, hours_minutes  # noqa: E402

PAPER_CSV = ROOT / "results" / "paper" / "results.csv"
EXPERT_DIR = ROOT / "experts"
TABLES = ("stochastic_main", "deterministic_main", "atari", "ablation_noise_std", "ablation_policy",
          "ablation_capacity")
# The paper's model-capacity ablation (Supplementary, "Model estimation error and reward learning"):
# HalfCheetah-v4, noise std 0.5, 10 expert trajectories, three seeds, SAC on real trajectories only
# (no synthetic rollouts), ensemble members 2-layer MLPs of width 8 to 256. Its results are a
# figure, so there are no paper numbers; the widths are the powers of two in that range.
CAPACITY = dict(env_id="HalfCheetah-v4", num_expert_trajs=10, widths=(8, 16, 32, 64, 128, 256),
                env_steps=1_000_000)

# ---- how each of the paper's methods is run ----
DAC_AS_FLAGS = ("--reward-shaping", "none", "--no-model-rollouts", "--model-action-ratio", "0")
MUJOCO_TRAINER = "variants/mujoco_variants.py"  # every MuJoCo learner run; relative to ROOT
MUJOCO_FLAGS = {"Ours": (), "mbirl_sac": ("--no-model-rollouts",)}  # DAC: dac_flags()
IMITATION_ALGOS = {"GAIL": "gail", "AIRL": "airl"}
ATARI_METHODS = {"Ours": "meirl", "CNN-AIRL": "cnn-airl"}
# Environment steps per CPU-second of one run on one core, for --dry-run's estimate. Sources (all in
# the repository): MuJoCo ME-IRL and DAC, step / wall_s at 100k steps of
# results/mujoco/paper_budget/runs (ME-IRL 43-46 on both pendulums, DAC 120-160) and
# results/mujoco/reduced_budget/runs/Hopper-v4 (44 and 127); mbirl_sac,
# studies/mujoco/components/*no-rollouts.csv vs *ME-IRL.csv at 20k (6% faster than ME-IRL); GAIL and
# AIRL, docs/reproduce.md ("Cost"); Atari (agent steps),
# studies/atari/first_experts_20k/throughput.csv, small preset, 18k steps.
STEPS_PER_CPU_S = {("mujoco", "Ours"): 44.0, ("mujoco", "mbirl_sac"): 47.0,
                   ("mujoco", "DAC"): 130.0, ("imitation", "GAIL"): 1250.0,
                   ("imitation", "AIRL"): 1100.0, ("atari", "Ours"): 28.6,
                   ("atari", "CNN-AIRL"): 31.2}
# Memory a run holds, for Ray's scheduling (bytes). MuJoCo learners: the engine's own estimate
# (variants/mujoco_variants.check_memory: float32 s, a, s', r and a bool per row of D_env and of
# D_gen, each at most 1M rows), doubled for the copy a checkpoint write makes. Atari: a 64x64 uint8
# frame, an int64 action and two bools per step of atari_nets.SequenceBuffer, doubled alike. Plus
# the process itself: 0.36 GiB peak RSS of a 300-step variants/mujoco_variants.py run here, rounded
# up; the Atari and GAIL/AIRL processes (torch with gymnasium's ALE or stable-baselines3) are not
# measured here, 1 GiB is a round guess above the MuJoCo one.
OBS_ACT = {"InvertedPendulum-v4": (4, 1), "InvertedDoublePendulum-v4": (11, 1),
           "Hopper-v4": (11, 3), "Walker2d-v4": (17, 6), "HalfCheetah-v4": (17, 6)}
PROCESS_BYTES = {"mujoco": 2**29, "imitation": 2**30, "atari": 2**30}
MUJOCO_BUFFER_ROWS, MUJOCO_SYNTHETIC_PER_STEP = 1_000_000, 4 * 32  # horizon x rollout batch
ATARI_BUFFER = {"paper": 100_000, "small": 100_000, "tiny": 64}  # meirl_atari.PRESETS
MAX_RETRIES = 2  # Ray retries a task whose worker or node was lost; on the same node it resumes
# scripts/bench_learning.py layout
BENCH_NAMES = {"Ours": "ME-IRL", "DAC": "DAC", "mbirl_sac": "no-rollouts"}
LABELS = {"Ours": "ME-IRL (Ours)"}
COLOURS = {"Ours": "tab:red", "DAC": "tab:green", "mbirl_sac": "tab:blue", "GAIL": "tab:purple",
           "AIRL": "tab:orange", "CNN-AIRL": "tab:brown"}
# An ordering verdict needs the paper's budget (its numbers are best returns over that budget; a
# shorter run asks which method learns faster) and five seeds (with three the IQM trims nothing and
# its bootstrap interval is about the seeds' range)
MIN_BUDGET, MIN_SEEDS = 1.0, 5
# A sweep estimated above this many CPU-hours (left to run) starts only with --yes
ASK_ABOVE_CPU_HOURS = 4.0


# ----------------------------------------------------------------------------------------------
# Rows and runs
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Row:
    """One cell of a paper table."""
    table: str
    setting: str  # stochastic | deterministic | stochastic:<std> | atari
    env_id: str
    num_expert_trajs: int
    method: str
    mean: float
    std: float
    env_steps: int
    model_hidden: int | None = None  # capacity ablation only

    @property
    def noise_std(self) -> float:
        if self.setting == "deterministic":
            return 0.0
        return float(self.setting.split(":")[1]) if ":" in self.setting else 0.5

    @property
    def kind(self) -> str:
        if self.env_id.startswith("ALE/"):
            return "atari"
        return "imitation" if self.method in IMITATION_ALGOS else "mujoco"

    @property
    def label(self) -> str:
        """The method as this sweep names it: capacity rows are mbirl_sac with a model width."""
        if self.model_hidden is not None and self.model_hidden != 256:
            return f"mbirl_sac__h{self.model_hidden}"
        return "mbirl_sac" if self.model_hidden is not None else self.method

    @property
    def group(self) -> str:
        """Folder of the runs: one per setting, task and demo count, shared between tables."""
        setting = "atari" if self.kind == "atari" else f"std{self.noise_std:g}"
        return f"{setting}/{short_env(self.env_id)}/n{self.num_expert_trajs}"


@dataclasses.dataclass(frozen=True)
class Run:
    row: Row
    seed: int
    steps: int
    run_dir: str
    argv: tuple[str, ...]  # without --resume
    # (command that writes the demonstrations, its output)
    demo: tuple[tuple[str, ...], str] | None = None

    @property
    def name(self) -> str:
        return f"{self.row.group}/{self.row.label}/seed{self.seed}"

    @property
    def cpu_hours(self) -> float:
        return self.steps / STEPS_PER_CPU_S[(
            self.row.kind,
            self.row.method if self.row.model_hidden is None else "mbirl_sac")] / 3600

    @property
    def gpus(self) -> int:
        """1 for a run on a CUDA device (the Atari paper preset), else 0."""
        a = self.argv
        return int(any(x.startswith("--device=cuda") or (x == "--device" and i + 1 < len(a)
                                                          and a[i + 1].startswith("cuda"))
                       for i, x in enumerate(a)))

    @property
    def memory_bytes(self) -> int:
        """The memory the run holds at most, by the estimate in the comment above OBS_ACT."""
        kind = self.row.kind
        if kind == "atari":
            preset = self.argv[self.argv.index("--preset") + 1]
            buffers = (64 * 64 + 8 + 2) * min(ATARI_BUFFER[preset], self.steps)
        elif kind == "mujoco":
            obs, act = OBS_ACT[self.row.env_id]
            rows = (min(MUJOCO_BUFFER_ROWS, self.steps)
                    + min(MUJOCO_BUFFER_ROWS, MUJOCO_SYNTHETIC_PER_STEP * self.steps))
            buffers = (4 * (2 * obs + act + 1) + 1) * rows
        else:
            buffers = 0
        return PROCESS_BYTES[kind] + 2 * buffers


def shown(path: Path) -> str:
    """A path as the docs name it: relative to the repository when inside it."""
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def short_env(env_id: str) -> str:
    return env_id.removeprefix("ALE/")


def env_names(env_id: str) -> set[str]:
    """What --envs accepts for a task: its id, without ALE/, and an Atari game's bare name."""
    return {env_id, short_env(env_id), short_env(env_id).removesuffix("-v5")}


def read_paper_rows(table: str, path: Path = PAPER_CSV) -> list[Row]:
    """The table's rows without the expert's (which are references, not runs)."""
    if table == "ablation_capacity":
        c = CAPACITY
        return [
            Row(table, "stochastic", c["env_id"], c["num_expert_trajs"], "Ours", math.nan, math.nan,
                    c["env_steps"], w) for w in c["widths"]]
    with open(path, newline="") as f:
        return [Row(r["table"], r["setting"], r["env_id"], int(r["num_expert_trajs"]), r["method"],
                    float(r["mean"]), float(r["std"]), int(r["env_steps"]))
                for r in csv.DictReader(f)
                if r["table"] == table and r["method"] != "Expert"]


def read_paper_experts(path: Path = PAPER_CSV) -> dict:
    """(table, setting, env_id, num_expert_trajs) -> (mean, std) of the paper's expert."""
    with open(path, newline="") as f:
        return {(r["table"], r["setting"], r["env_id"],
                 int(r["num_expert_trajs"])): (float(r["mean"]), float(r["std"]))
                for r in csv.DictReader(f) if r["method"] == "Expert"}


def select_rows(rows: list[Row], envs, methods, num_trajs) -> list[Row]:
    """Keep the rows asked for; a name that the table lacks is a usage error."""
    ids = {r.env_id for r in rows}
    for what, asked, have, accepted in (("env", envs, ids, set().union(*map(env_names, ids))),
                              ("method", methods, {r.method for r in rows},
                               {r.method for r in rows}),
                              ("demo count", num_trajs, {r.num_expert_trajs for r in rows},
                               {r.num_expert_trajs for r in rows})):
        bad = [a for a in asked or () if a not in accepted]
        if bad:
            table = rows[0].table if rows else "?"
            raise UsageError(f"{what} {', '.join(map(str, bad))} not in table {table} "
                             f"(it has: {', '.join(sorted(map(str, have)))})")
    return [r for r in rows if (not envs or env_names(r.env_id) & set(envs))
            and (not methods or r.method in methods)
            and (not num_trajs or r.num_expert_trajs in num_trajs)]


def scaled_steps(row: Row, budget_scale: float) -> int:
    """The run's budget: the paper's for that method times the scale (Atari: agent steps = frames /
    4)."""
    steps = row.env_steps / 4 if row.kind == "atari" else row.env_steps
    return max(1, int(round(steps * budget_scale)))


def shipped_expert(env_id: str, noise_std: float) -> Path:
    return EXPERT_DIR / f"{env_id}__std{noise_std:g}.pt"  # mujoco_demos.expert_filename


def in_repo(path: Path) -> str:
    """A path as a trainer is given it: relative to the repository, the trainers' working directory,
    when inside it, so that the args.json and run_info.json a run records do not hold this machine's
    paths."""
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def expand(rows: list[Row], seeds, budget_scale: float, out_root: Path, python: str,
           imitation_python: str, dac_flags: tuple[str, ...], run_args: tuple[str, ...] = (),
           atari_preset: str = "small", atari_args: tuple[str, ...] = ()) -> list[Run]:
    """Every (row, seed) as the command that trains it; runs shared by two rows appear once."""
    runs, seen = [], set()
    for row in rows:
        for seed in seeds:
            steps = scaled_steps(row, budget_scale)
            run_dir = out_root / row.group / row.label / f"seed{seed}"
            if str(run_dir) in seen:
                continue
            seen.add(str(run_dir))
            demo = None
            if row.kind == "atari":
                argv = (python, "variants/atari_variants.py", "--game",
                        short_env(row.env_id).removesuffix("-v5"),
                        "--method", ATARI_METHODS[row.method], "--preset", atari_preset, "--seed",
                        str(seed), "--num-expert-trajs", str(row.num_expert_trajs),
                        "--total-timesteps", str(steps), "--run-dir", in_repo(run_dir), *atari_args)
                if atari_preset == "paper" and not any(a.split("=")[0] == "--device"
                                                       for a in atari_args):
                    argv += ("--device", "cuda")  # the paper's networks are for a GPU
            else:
                common = ("--env-id", row.env_id, "--noise-std", f"{row.noise_std:g}", "--seed",
                          str(seed), "--num-expert-trajs", str(row.num_expert_trajs),
                          "--total-timesteps", str(steps))
                if not shipped_expert(row.env_id, row.noise_std).is_file():
                    # the noise ablation: the std-0.5 expert's demonstrations recorded under the
                    # stronger noise
                    demo_file = out_root / "demos" / (f"{row.env_id}__std{row.noise_std:g}"
                                                      f"__n{row.num_expert_trajs}.npz")
                    demo = ((python, "mujoco_demos.py", "collect", "--env-id", row.env_id,
                             "--noise-std", f"{row.noise_std:g}", "--num-trajs",
                             str(row.num_expert_trajs), "--seed", "0", "--expert",
                             in_repo(shipped_expert(row.env_id, 0.5)), "--out", in_repo(demo_file)),
                            str(demo_file))
                    common += ("--demo-path", in_repo(demo_file))
                if row.kind == "imitation":
                    argv = (imitation_python, "scripts/imitation_baselines.py",
                            "--algo", IMITATION_ALGOS[row.method], *common, "--run-dir",
                            in_repo(run_dir))
                else:
                    flags = (dac_flags if row.method == "DAC"
                             else MUJOCO_FLAGS[row.label.split("__")[0]])
                    if row.model_hidden is not None:
                        flags = (*flags, "--model-hidden", str(row.model_hidden))
                    argv = (python, MUJOCO_TRAINER, *common, *flags, "--run-dir", in_repo(run_dir),
                            *run_args)
            runs.append(Run(row, seed, steps, str(run_dir), argv, demo))
    return runs


def dac_flags(python: str) -> tuple[str, ...]:
    """The engine's own DAC (--method dac) where it has one, else the DAC reading of its flags."""
    try:
        out = subprocess.run([python, str(ROOT / MUJOCO_TRAINER), "--help"], capture_output=True,
                             text=True, timeout=120, env={**os.environ, "COLUMNS": "200"}).stdout
    except (OSError, subprocess.TimeoutExpired):
        out = ""
    return ("--method", "dac") if "--method " in out or "--method {" in out else DAC_AS_FLAGS


# ----------------------------------------------------------------------------------------------
# Logs: state of a run, its curve
# ----------------------------------------------------------------------------------------------
def read_eval(path: Path, column: str = "return_mean") -> list[tuple[int, float]]:
    """(step, column) rows of an eval.csv of any of the three trainers; [] if absent or
    unreadable."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        key = "step" if rows and "step" in rows[0] else "global_step"
        return [(int(float(r[key])), float(r[column])) for r in rows]
    except (OSError, KeyError, ValueError):
        return []


def last_step(run_dir: Path) -> int:
    rows = read_eval(run_dir / "eval.csv")
    return rows[-1][0] if rows else 0


def plan(d: Path, steps: int) -> str:
    """done | resume | fresh | restart (a folder with logs but no checkpoint: nothing to resume
    from)."""
    if last_step(d) >= steps:
        return "done"
    if (d / "checkpoint.pt").is_file():
        return "resume"
    return "restart" if d.exists() and any(d.iterdir()) else "fresh"


def last_line(path: Path) -> str:
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "(no log)"
    return lines[-1][-300:] if lines else "(empty log)"


def log_name(name: str) -> str:
    return name.replace("/", "__") + ".log"


def log_path(run: Run, out_root: Path) -> Path:
    return out_root / "logs" / log_name(run.name)


def task_spec(run: Run, out_root: Path, code_root: Path | None, poll_s: float = 10.0) -> dict:
    """What a task needs to train a run on any node. code_root: the folder the trainers start in
    (None: the task's own working folder, Ray's copy of the code)."""
    return {"name": run.name, "steps": run.steps, "argv": list(run.argv),
            "demo": [list(run.demo[0]), run.demo[1]] if run.demo else None,
            "out_root": str(out_root), "out_args": [in_repo(out_root), str(out_root)],
            "python": sys.executable, "code_root": None if code_root is None else str(code_root),
            "poll_s": poll_s, "steps_to": None}


def node_commands(spec: dict, root: Path, cwd: Path, state: str) -> list[list[str]]:
    """The run's commands with this node's paths: its node root for the driver's out-root, its
    python for the driver's."""
    def here(cmd):
        cmd = cr.localize(cmd, spec["out_args"], cr.path_arg(root, cwd))
        return [sys.executable if c == spec["python"] else c for c in cmd[:1]] + cmd[1:]

    commands = []
    if spec["demo"]:
        demo_file = Path(cr.localize([spec["demo"][1]], spec["out_args"], str(root))[0])
        if not demo_file.is_file():
            commands.append(here(spec["demo"][0]))
    commands.append(here([*spec["argv"], *(["--resume"] if state == "resume" else [])]))
    return commands


def run_logged(commands: list[list[str]], cwd: Path, log: Path, poll_s: float, on_poll) -> int:
    """Run the commands one after another into the log until one fails; on_poll() every poll_s
    seconds while they run. Returns the last exit status."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    rc = 0
    with open(log, "a") as f:
        for cmd in commands:
            f.write(f"$ {shlex.join(cmd)}\n")
            f.flush()
            proc = subprocess.Popen(with_parent_death_signal(cmd), cwd=cwd, stdout=f,
                                    stderr=subprocess.STDOUT, env=env)
            try:
                while True:
                    try:
                        rc = proc.wait(timeout=poll_s)
                        break
                    except subprocess.TimeoutExpired:
                        on_poll()
            finally:
                if proc.poll() is None:  # the task itself was stopped
                    proc.terminate()
            if rc != 0:
                break
    return rc


def train_here(spec: dict, root: Path, run_dir: Path, log: Path, where: dict) -> tuple[str, int]:
    """Train the run on this node to its budget: (done | finished | failed, exit status). Tells
    the driver's Steps actor, where there is one, where it trains and how far it got."""
    log.parent.mkdir(parents=True, exist_ok=True)
    state = plan(run_dir, spec["steps"])
    if state == "done":
        return "done", 0
    # killed before its first checkpoint: keep the old files beside, start again
    if state == "restart":
        aside = run_dir.with_name(run_dir.name + ".restarted")
        shutil.rmtree(aside, ignore_errors=True)
        run_dir.rename(aside)
    cwd = Path(spec["code_root"] or os.getcwd())
    actor = spec.get("steps_to")

    def report_steps():
        if actor is not None:
            actor.report.remote(spec["name"], last_step(run_dir), where)

    report_steps()
    rc = run_logged(node_commands(spec, root, cwd, state), cwd, log, spec["poll_s"], report_steps)
    return ("finished" if rc == 0 and last_step(run_dir) >= spec["steps"] else "failed"), rc


def execute(spec: dict) -> dict:
    """Train one run to its budget on this node in a child process (the body of a Ray task) and
    return its small files (cluster_runs.small_files) and log; never raises."""
    t0 = time.time()
    root = cr.node_root(spec["out_root"])
    run_dir, log = root / spec["name"], root / "logs" / log_name(spec["name"])
    ray = sys.modules.get("ray")
    where = {"host": socket.gethostname(), "node_root": str(root),
             "node_id": ray.get_runtime_context().get_node_id()
             if ray is not None and ray.is_initialized() else None}
    try:
        status, rc = train_here(spec, root, run_dir, log, where)
        last = "" if status != "failed" else last_line(log)
    except OSError as e:
        status, rc = "failed", None
        last = (f"on {where['host']}: {e} (start this node's Ray with {cr.NODE_ROOT_ENV} set to a "
                "writable folder)")
    files, kept = cr.small_files(run_dir)
    try:
        text = log.read_bytes()[-cr.MAX_FILE_BYTES:].decode(errors="replace")
    except OSError:
        text = ""
    return {"name": spec["name"], "status": status, "rc": rc, "last_line": last,
            "wall_s": time.time() - t0, "files": files, "kept": kept, "log": text, **where}


def with_parent_death_signal(cmd: list[str]) -> list[str]:
    """The trainer gets SIGTERM when its Ray worker dies, so a stopped sweep leaves no orphans
    (Linux util-linux setpriv; elsewhere the command unchanged). A preexec_fn would do it too, but
    is unsafe in a threaded parent such as a Ray worker."""
    setpriv = shutil.which("setpriv")
    return [setpriv, "--pdeathsig", "TERM", "--",
            *cmd] if setpriv and sys.platform == "linux" else cmd


# ----------------------------------------------------------------------------------------------
# Sweep
# ----------------------------------------------------------------------------------------------
def fmt_duration(s: float) -> str:
    s = int(max(0, s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def progress(runs: list[Run], seen: dict | None = None) -> float:
    """Share of the estimated CPU time of these runs done: the steps of the driver's eval.csv or,
    larger, the last steps the nodes reported (seen: run name -> step)."""
    seen = seen or {}
    total = sum(r.cpu_hours for r in runs)
    done = sum(r.cpu_hours * min(1.0, max(last_step(Path(r.run_dir)), seen.get(r.name, 0))
                                 / r.steps) for r in runs)
    return done / total if total else 1.0


def progress_line(frac: float, ended: int, runs: int, failed: int, elapsed: float,
                  rate: float) -> str:
    """[#####---------------]  25% of the estimated work, ..., ETA h:mm (rate: work per second)."""
    bar = "#" * int(20 * frac) + "-" * (20 - int(20 * frac))
    eta = hours_minutes((1 - frac) / rate) if rate > 0 else "?"
    return (f"[{bar}] {100 * frac:3.0f}% of the estimated work, {ended}/{runs} runs ended, "
            f"{failed} failed, elapsed {hours_minutes(elapsed)}, ETA {eta}")


def take_result(res: dict, run: Run, out_root: Path) -> str:
    """Write what a task returned under the driver's out-root, note where the run lives, and say
    it in one line."""
    back = cr.store_files(Path(run.run_dir), res.get("files", {}))
    if res.get("log"):
        cr.merge_log(log_path(run, out_root), res["log"])
    if res.get("node_id"):
        cr.record_placement(out_root, run.name, {k: res[k] for k in ("node_id", "host",
                                                                     "node_root")})
    host = f" on {res['host']}" if res.get("host") else ""
    if res["status"] == "done":
        return (f"returned: {run.name}, finished earlier{host}: {len(res.get('files', {}))} files "
                f"({back} written here), no training")
    extra = f" (exit {res['rc']}): {res['last_line']}" if res["status"] == "failed" else ""
    return f"{res['status']}: {run.name} in {fmt_duration(res['wall_s'])}{host}{extra}"


def task_options(run: Run, resources: dict | None, node_id: str | None) -> dict:
    """Ray's options for a run's task: a CPU, the run's memory estimate, a GPU for GPU runs, the
    custom resources asked for, retries on a lost worker or node, and the node that holds the
    run's files where one is known (soft: any node when that one is gone)."""
    opts = {"num_cpus": 1, "num_gpus": run.gpus, "memory": run.memory_bytes,
            "max_retries": MAX_RETRIES}
    if resources:
        opts["resources"] = dict(resources)
    if node_id:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        opts["scheduling_strategy"] = NodeAffinitySchedulingStrategy(node_id, soft=True)
    return opts


def runtime_env(runs: list[Run], out_root: Path) -> dict:
    """The code every node runs: the repository without what .gitignore leaves out (virtual
    environments, runs, demonstration caches) or the trainers do not read."""
    # gitignore patterns, anchored at the repository by the leading /
    excludes = ["/.git", "/results", "/studies", "/notebooks", "/docs", "/tests"]
    if not any(r.row.kind == "atari" for r in runs):
        excludes.append("/experts/atari")
    if out_root.is_relative_to(ROOT):
        excludes.append("/" + in_repo(out_root))
    return {"working_dir": str(ROOT), "excludes": excludes}


def check_cluster(ray, runs: list[Run], resources: dict | None) -> None:
    """Tasks that no node can hold would wait for ever: say so before submitting any."""
    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    need = {"GPU": max(r.gpus for r in runs), "memory": max(r.memory_bytes for r in runs),
            **(resources or {})}
    for key, amount in need.items():
        have = max((n.get(key, 0) for n in nodes), default=0)
        if amount and have < amount:
            what = {"GPU": "a GPU (--atari-preset paper runs with --device cuda)",
                    "memory": f"{amount / 2**30:.1f} GiB of memory"}.get(key,
                                                                      f"{amount:g} of {key}")
            raise UsageError(f"each run asks for {what} and no node of this Ray cluster has it "
                             f"(the most a node has: {have:g})")


@contextlib.contextmanager
def ray_cluster(runs: list[Run], out_root: Path, address: str | None, num_cpus: int | None,
                resources: dict | None):
    """Ray, joined (--address, the code shipped as a working_dir) or started on this machine."""
    import ray

    # imported (tests) or not: ship the task's code by value to the workers
    for module in (sys.modules[execute.__module__], cr):
        if module.__name__ != "__main__":
            ray.cloudpickle.register_pickle_by_value(module)
    if address:
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 runtime_env=runtime_env(runs, out_root))
    else:
        # "local": a fresh instance, even where a `ray start` of this machine left its address
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    try:
        check_cluster(ray, runs, resources)
        yield ray
    finally:
        ray.shutdown()


def note_steps(got: dict, seen: dict, placed: dict, out_root: Path) -> None:
    """What the Steps actor holds (run name -> (step, where it trains)): the steps into seen, and
    each run's node into placement.json as soon as it starts there."""
    for name, (step, where) in got.items():
        seen[name] = step
        if where.get("node_id") and placed.get(name, {}).get("node_id") != where["node_id"]:
            placed[name] = where
            cr.record_placement(out_root, name, where)


def ray_results(specs: dict, runs: dict, out_root: Path, ray, resources: dict | None,
                progress_every: float, seen: dict):
    """Each task's result as it ends, and None every progress_every seconds without one (seen then
    holds the steps the nodes reported)."""
    @ray.remote(num_cpus=0)
    class Steps:
        def __init__(self):
            self.steps = {}

        def report(self, name, step, where):
            self.steps[name] = (step, where)

        def get(self):
            return self.steps

    steps = Steps.remote()
    task = ray.remote(execute)
    placed = cr.read_placement(out_root)
    names = {task.options(**task_options(runs[n], resources,
                                         placed.get(n, {}).get("node_id"))).remote(
        {**s, "steps_to": steps}): n for n, s in specs.items()}
    pending = list(names)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1, timeout=progress_every)
        if not ready:
            with contextlib.suppress(ray.exceptions.RayError):
                note_steps(ray.get(steps.get.remote(), timeout=60), seen, placed, out_root)
            yield None
        for ref in ready:
            try:
                yield ray.get(ref)
            except ray.exceptions.RayError as e:  # lost past its retries, or killed for memory
                yield {"name": names[ref], "status": "failed", "rc": None, "wall_s": 0.0,
                       "last_line": f"Ray: {type(e).__name__}: {str(e).strip().splitlines()[0]}"}


def pool_results(specs: dict, num_cpus: int | None, progress_every: float):
    """ray_results for a local process pool."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    with ProcessPoolExecutor(max_workers=num_cpus or os.cpu_count()) as pool:
        pending = {pool.submit(execute, s) for s in specs.values()}
        while pending:
            ready, pending = wait(pending, timeout=progress_every, return_when=FIRST_COMPLETED)
            if not ready:
                yield None
            for fut in ready:
                yield fut.result()


def sweep(runs: list[Run], out_root: Path, engine: str, address: str | None, num_cpus: int | None,
          progress_every: float = 60.0, resources: dict | None = None) -> int:
    """Run what the driver's copy does not show finished; 0 if every run finished, 1 if any
    failed."""
    todo = [r for r in runs if plan(Path(r.run_dir), r.steps) != "done"]
    print(f"{len(runs)} runs: {len(runs) - len(todo)} finished already (skipped), {len(todo)} to "
          f"run ({sum(r.cpu_hours for r in todo):.2f} estimated CPU-hours)", flush=True)
    if not todo:
        return 0
    by_name = {r.name: r for r in todo}
    code_root = None if engine == "ray" and address else ROOT
    specs = {r.name: task_spec(r, out_root, code_root, min(10.0, progress_every)) for r in todo}
    for r in todo:
        print(f"  {plan(Path(r.run_dir), r.steps):7s} {r.name}", flush=True)
    t0, f0, seen, results = time.time(), progress(todo), {}, []
    with (ray_cluster(todo, out_root, address, num_cpus, resources) if engine == "ray"
          else contextlib.nullcontext()) as ray:
        stream = (ray_results(specs, by_name, out_root, ray, resources, progress_every, seen)
                  if engine == "ray" else pool_results(specs, num_cpus, progress_every))
        for res in stream:
            if res is not None:
                results.append(res)
                print(take_result(res, by_name[res["name"]], out_root), flush=True)
            f = progress(todo, seen)
            print(progress_line(f, len(results), len(todo),
                                sum(x["status"] == "failed" for x in results), time.time() - t0,
                                (f - f0) / max(1e-9, time.time() - t0)), flush=True)
    failed = [x for x in results if x["status"] == "failed"]
    for x in failed:
        log = log_path(by_name[x["name"]], out_root)
        print(f"FAILED {x['name']}: {x['last_line']} (log: {log})", flush=True)
    return 1 if failed else 0


def hours_left(run: Run) -> float:
    """Estimated CPU-hours the run still needs, from the steps its eval.csv shows done."""
    if plan(Path(run.run_dir), run.steps) == "done":
        return 0.0
    return run.cpu_hours * (1 - min(1.0, last_step(Path(run.run_dir)) / run.steps))


def check_cost(runs: list[Run], num_cpus: int | None, yes: bool) -> None:
    """A sweep above ASK_ABOVE_CPU_HOURS starts only when asked with --yes."""
    total = sum(map(hours_left, runs))
    if total > ASK_ABOVE_CPU_HOURS and not yes:
        cpus = num_cpus or os.cpu_count() or 1
        raise UsageError(f"this sweep is estimated at {total:.1f} CPU-hours (about "
                         f"{hours_minutes(3600 * total / cpus)} h:mm on {cpus} CPUs), more than "
                         f"the {ASK_ABOVE_CPU_HOURS:g} that start without asking: add --yes to "
                         "start it, --dry-run to list its runs, or lower --budget-scale")


def dry_run(runs: list[Run], num_cpus: int | None) -> None:
    total = 0.0
    print(f"{'state':8s} {'CPU-h':>6s} {'steps':>9s}  run  |  command")
    for r in runs:
        state = plan(Path(r.run_dir), r.steps)
        left = hours_left(r)
        total += left
        cmd = shlex.join(r.argv + (("--resume",) if state == "resume" else ()))
        print(f"{state:8s} {left:6.2f} {r.steps:9d}  {r.name}  |  {cmd}")
        if r.demo and not Path(r.demo[1]).is_file():
            print(f"{'':8s} {'':6s} {'':9s}  (first) {shlex.join(r.demo[0])}")
    cpus = num_cpus or os.cpu_count() or 1
    print(f"{len(runs)} runs, {total:.1f} CPU-hours left (estimate: docs/reproduce.md, 'Cost'); "
          f"about {fmt_duration(3600 * total / cpus)} on {cpus} CPUs if the runs fill them")


# ----------------------------------------------------------------------------------------------
# Statistics (Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice")
# ----------------------------------------------------------------------------------------------
def iqm(x, axis=-1):
    """Interquartile mean: the mean of the middle 50% (scipy.stats.trim_mean 0.25, as rliable)."""
    from scipy.stats import trim_mean

    return trim_mean(np.asarray(x, dtype=float), 0.25, axis=axis)


def stratified_ci(strata: list, confidence: float = 0.95, n_resamples: int = 2000, seed: int = 0):
    """Percentile CI of the IQM of all scores, resampling runs with replacement within each stratum
    (task).

    One stratum is the plain bootstrap over seeds. (nan, nan) when a stratum has fewer than two
    runs.
    """
    from scipy.stats import bootstrap

    strata = [np.asarray(s, dtype=float) for s in strata]
    if not strata or any(len(s) < 2 for s in strata):
        return math.nan, math.nan
    values = np.concatenate(strata)
    if np.all(values == values[0]):
        return float(values[0]), float(values[0])

    def stat(*xs, axis=-1):
        return iqm(np.concatenate(xs, axis=axis), axis=axis)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = bootstrap(tuple(strata), stat, n_resamples=n_resamples, confidence_level=confidence,
                        method="percentile", vectorized=True, paired=False,
                        rng=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def ordering(paper_ours: float, paper_x: float, ours: tuple, x: tuple) -> str:
    """Is the paper's ordering of ME-IRL vs a baseline reproduced? ours, x: (iqm, lo, hi) of best
    returns."""
    if any(map(math.isnan, (paper_ours, paper_x, ours[0], x[0]))):
        return "n/a"
    one_seed = math.isnan(ours[1]) or math.isnan(x[1])  # a single seed has no interval to compare
    separated = not one_seed and (ours[1] > x[2] or x[1] > ours[2])
    our_sign = np.sign(ours[0] - x[0])
    if paper_ours == paper_x:
        if one_seed and our_sign != 0:
            return ("undecided, one seed (paper: tie; ME-IRL "
                    f"{'higher' if our_sign > 0 else 'lower'} here)")
        return "no (paper: tie; CIs apart)" if separated else "yes (tie)"
    paper_sign = np.sign(paper_ours - paper_x)
    word = "ME-IRL higher" if paper_sign > 0 else "ME-IRL lower"
    if our_sign == paper_sign:
        if one_seed:
            return f"same direction, one seed ({word} in the paper)"
        return f"yes ({word}, CIs apart)" if separated else (f"same direction, CIs overlap ({word} "
                                                             "in the paper)")
    if one_seed:
        return f"reversed, one seed (paper: {word})"
    return f"no (paper: {word}; CIs apart)" if separated else ("reversed, CIs overlap (paper: "
                                                               f"{word})")


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------
def find_run(root: Path, row: Row, seed: int) -> Path | None:
    """A run's folder under root, if it has evaluations: this script's layout, else
    scripts/bench_learning.py's (<env>/<method>/seed<k>, accepted when its args.json has the row's
    demo count and noise)."""
    d = root / row.group / row.label / f"seed{seed}"
    if read_eval(d / "eval.csv"):
        return d
    if row.kind != "mujoco" or row.model_hidden is not None or row.method not in BENCH_NAMES:
        return None
    d = root / row.env_id / BENCH_NAMES[row.method] / f"seed{seed}"
    try:
        a = json.loads((d / "args.json").read_text())
    except (OSError, ValueError):
        return None
    ok = a.get("num_expert_trajs") == row.num_expert_trajs and math.isclose(a.get("noise_std", -1),
                                                                            row.noise_std)
    return d if ok and read_eval(d / "eval.csv") else None


def find_log(root: Path, row: Row, seed: int) -> list[tuple[int, float]]:
    """A run's eval rows under root (find_run's folder), or none."""
    d = find_run(root, row, seed)
    return read_eval(d / "eval.csv") if d is not None else []


def demo_returns(dirs: list[Path]) -> str:
    """The mean return of the demonstrations the runs imitated, as each recorded it in
    run_info.json: one value, several joined by ' / ' where the runs imitated different files
    (collected on different CPUs), with '(k of n runs)' where only some recorded it, '-' where none
    did."""
    seen, recorded = [], 0
    for d in dirs:
        try:
            v = json.loads((d / "run_info.json").read_text()).get("demo_return_mean")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(v, (int, float)):
            recorded += 1
            if f"{v:.1f}" not in seen:
                seen.append(f"{v:.1f}")
    if not seen:
        return "-"
    return " / ".join(seen) + (f" ({recorded} of {len(dirs)} runs)" if recorded < len(dirs) else "")


def cell_stats(logs: dict[int, list]) -> dict:
    """Best and final return per seed at the budget every seed reached, their IQMs and 95% CIs."""
    budget = min(r[-1][0] for r in logs.values())
    best = [max(v for s, v in r if s <= budget) for r in logs.values()]
    final = [[v for s, v in r if s <= budget][-1] for r in logs.values()]
    return {"seeds": sorted(logs), "budget": budget, "best": best, "final": final,
            "best_iqm": float(iqm(best)), "best_ci": stratified_ci([best]),
            "final_iqm": float(iqm(final)), "final_ci": stratified_ci([final])}


def fmt_num(v: float) -> str:
    return "-" if math.isnan(v) else f"{v:.1f}"


def fmt_ci(m: float, ci: tuple, digits: int = 1) -> str:
    if math.isnan(m):
        return "-"
    if math.isnan(ci[0]):
        return f"{m:.{digits}f} [n=1]"
    return f"{m:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def paper_steps(row: Row) -> int:
    """The paper's budget of a row in the steps its runs count (Atari: agent steps)."""
    return row.env_steps // 4 if row.kind == "atari" else row.env_steps


def verdict_gate(cells: list[tuple[Row, dict]]) -> str | None:
    """Why the ordering of these cells (ME-IRL's and a baseline's) gets no verdict: a budget below
    MIN_BUDGET of the paper's or fewer than MIN_SEEDS seeds in either; None when both suffice."""
    frac = min(st["budget"] / paper_steps(row) for row, st in cells)
    seeds = min(len(st["seeds"]) for _, st in cells)
    why = []
    if frac < MIN_BUDGET:
        why.append(f"{frac:.2g}x of the paper's budget, {MIN_BUDGET:g}x needed")
    if seeds < MIN_SEEDS:
        why.append(f"{seeds} seed{'s' if seeds > 1 else ''}, {MIN_SEEDS} needed")
    return "no verdict: " + "; ".join(why) if why else None


def cell_order(row: Row, st: dict | None, ours: tuple | None) -> str:
    """The ordering column of a baseline's cell against ME-IRL's cell of the same task."""
    if row.method == "Ours" or ours is None:
        return "n/a"
    if st is None or ours[1] is None:
        return "missing"
    if math.isnan(ours[0].mean) or math.isnan(row.mean):
        return "n/a"
    return verdict_gate([ours, (row, st)]) or ordering(
        ours[0].mean, row.mean, (ours[1]["best_iqm"], *ours[1]["best_ci"]),
        (st["best_iqm"], *st["best_ci"]))


def collect_cells(rows: list[Row], seeds, out_root: Path):
    """Per row: its statistics (None without runs), its runs' folders by seed, and the curves
    grouped by (setting, task, demo count)."""
    cells, curves, run_dirs = [], {}, {}
    for row in rows:
        dirs = {s: d for s in seeds if (d := find_run(out_root, row, s)) is not None}
        logs = {s: read_eval(d / "eval.csv") for s, d in dirs.items()}
        st = cell_stats(logs) if logs else None
        if st is not None:
            st["demos"] = demo_returns(list(dirs.values()))
        cells.append((row, st))
        run_dirs[row] = dirs
        if logs:
            curves.setdefault((row.setting, row.env_id, row.num_expert_trajs),
                              []).append((row, logs, st["budget"]))
    return cells, curves, run_dirs


def report_header(table: str, out_root: Path) -> list[str]:
    return [f"# {table}: this repository's runs next to the paper's numbers", "",
            "Budget: column 'steps' = the env steps every seed of the cell reached, then the "
            "paper's budget for that method and the fraction of it (Atari: agent steps, 4 frames "
            "each). Best = the best evaluation return during training (the paper's 'best "
            "performance'), final = the last evaluation. IQM = interquartile mean over seeds with "
            "its 95% percentile bootstrap CI (2000 resamples); with three seeds the IQM is the "
            "mean. Paper: mean +- std over its seeds. Demos here: the mean return of the "
            "demonstrations this cell's runs imitated, as each run recorded it ('-': none "
            "recorded it; '(k of n runs)': k of its n runs did; two values: files collected on "
            "different CPUs, docs/mujoco_experts.md). Ordering: is the paper's "
            "ME-IRL-vs-baseline order of best returns reproduced? Judged only where both cells "
            f"have at least {MIN_SEEDS} seeds at {MIN_BUDGET:g}x the paper's budget or more "
            f"('no verdict: ...' says which is short). Logs: {shown(out_root)}.", "",
            "| setting | env | demos | method | seeds | steps (paper) | best IQM [95% CI] | final "
            "IQM [95% CI] | paper best | paper expert | demos here | ordering vs ME-IRL |",
            "|---|---|---:|---|---|---:|---:|---:|---:|---:|---:|---|"]


def cell_line(row: Row, st: dict | None, expert: float, order: str) -> str:
    """One row of the markdown table."""
    paper = f"{row.mean:.1f} +- {row.std:.1f}" if not math.isnan(row.mean) else "figure only"
    method = f"mbirl_sac, model width {row.model_hidden}" if row.model_hidden else LABELS.get(
        row.method, row.method)
    head = f"| {row.setting} | {row.env_id} | {row.num_expert_trajs} | {method} |"
    if st is None:
        return (f"{head} - | - ({paper_steps(row)}) | missing | missing | {paper} | "
                f"{fmt_num(expert)} | - | {order} |")
    return (f"{head} {' '.join(map(str, st['seeds']))} | {st['budget']} ({paper_steps(row)}, "
            f"{st['budget'] / paper_steps(row):.2g}x) | {fmt_ci(st['best_iqm'], st['best_ci'])} | "
            f"{fmt_ci(st['final_iqm'], st['final_ci'])} | {paper} | {fmt_num(expert)} | "
            f"{st['demos']} | {order} |")


def csv_row(table: str, row: Row, st: dict, order: str) -> dict:
    """One row of <table>.csv."""
    return {"table": table, "setting": row.setting, "env_id": row.env_id,
            "num_expert_trajs": row.num_expert_trajs, "method": row.label,
            "seeds": " ".join(map(str, st["seeds"])), "env_steps": st["budget"],
            "best_iqm": st["best_iqm"], "best_ci_low": st["best_ci"][0],
            "best_ci_high": st["best_ci"][1], "final_iqm": st["final_iqm"],
            "final_ci_low": st["final_ci"][0], "final_ci_high": st["final_ci"][1],
            "best_per_seed": " ".join(f"{v:.1f}" for v in st["best"]),
            "paper_mean": row.mean, "paper_std": row.std, "paper_env_steps": paper_steps(row),
            "demo_return_here": st["demos"], "ordering_vs_ours": order}


def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items()}
                    for r in rows)


def report(table: str, rows: list[Row], seeds, out_root: Path, report_dir: Path) -> str:
    """Write <table>.md, <table>.csv and the learning curves into report_dir; return the
    markdown."""
    experts = read_paper_experts() if table != "ablation_capacity" else {}
    report_dir.mkdir(parents=True, exist_ok=True)
    cells, curves, run_dirs = collect_cells(rows, seeds, out_root)
    ours = {(r.setting, r.env_id, r.num_expert_trajs): (r, st) for r, st in cells
            if r.method == "Ours" and r.model_hidden is None}
    lines, out_csv = report_header(table, out_root), []
    for row, st in cells:
        # a table without an Expert row (the policy ablation) has the main table's for the same task
        # and demo count
        key = (row.setting, row.env_id, row.num_expert_trajs)
        e = experts.get((row.table, *key),
                        experts.get(("stochastic_main", *key), (math.nan, math.nan)))
        order = cell_order(row, st, ours.get(key))
        lines.append(cell_line(row, st, e[0], order))
        if st is not None:
            out_csv.append(csv_row(table, row, st, order))
    if table == "ablation_capacity":
        lines += ["", "The paper gives this ablation as a figure (return and model error against "
                      "the model width), "
                  "not as numbers: there is no paper column to compare with.", ""]
        lines += capacity_lines(cells, run_dirs, report_dir / f"{table}__model_error.png")
    text = "\n".join(lines) + "\n"
    (report_dir / f"{table}.md").write_text(text)
    if out_csv:
        write_csv(report_dir / f"{table}.csv", out_csv)
    for key, entries in curves.items():
        name = f"{table}__{key[0].replace(':', '')}__{short_env(key[1])}__n{key[2]}.png"
        plot_curves(key, entries, report_dir / name)
    if len(curves) > 1:
        plot_overview(curves, report_dir / f"{table}__overview.png")
    return text


def capacity_lines(cells: list, run_dirs: dict, png: Path) -> list[str]:
    """The capacity ablation's second half: the model's held-out error (eval.csv's model_error: the
    elites' one-step mean squared error on the newest held-out real transitions) at the last
    evaluation every seed reached, against the width, beside the best return; and the error's
    curves, the paper's other figure."""
    lines = ["| model width | seeds | model error at the last evaluation, IQM [95% CI] | best "
             "return IQM [95% CI] |",
             "|---:|---|---:|---:|"]
    errors = {}
    for row, st in cells:
        if st is None:
            lines.append(f"| {row.model_hidden} | - | missing | missing |")
            continue
        errs = {
            s: [(k, v) for k, v in read_eval(d / "eval.csv", "model_error") if k <= st["budget"]]
                for s, d in run_dirs[row].items()}
        errors[row.model_hidden] = errs
        last = [e[-1][1] for e in errs.values() if e]
        m, ci = (float(iqm(last)), stratified_ci([last])) if last else (math.nan,
                                                                        (math.nan, math.nan))
        lines.append(f"| {row.model_hidden} | {' '.join(map(str, st['seeds']))} | "
                     f"{fmt_ci(m, ci, 4)} | {fmt_ci(st['best_iqm'], st['best_ci'])} |")
    if errors:
        plot_model_error(errors, png)
    return lines


def plot_model_error(errors: dict[int, dict], path: Path) -> None:
    """The model's held-out error against env steps, one line per width (IQM over seeds at common
    steps)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for i, (width, errs) in enumerate(sorted(errors.items())):
        common = sorted(
            set.intersection(*({k for k, v in e if math.isfinite(v)} for e in errs.values())))
        if common:
            ys = np.array([[dict(e)[k] for k in common] for e in errs.values()])
            ax.plot(common, iqm(ys, axis=0), color=f"C{i}",
                    label=f"width {width} ({len(errs)} seed(s))")
    ax.set_yscale("log")
    ax.set_xlabel("env steps")
    ax.set_ylabel("model error (held-out one-step MSE, IQM)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def curve_band(logs: dict[int, list], budget: int):
    """Steps every seed evaluated at (up to budget) and the IQM with its 95% CI at each."""
    common = sorted(set.intersection(*({s for s, _ in r if s <= budget} for r in logs.values())))
    ys = np.array([[dict(r)[s] for s in common] for r in logs.values()])
    bands = [stratified_ci([ys[:, i]], n_resamples=500) for i in range(len(common))]
    return np.array(common), iqm(ys, axis=0), np.array([b[0] for b in bands]), np.array(
        [b[1] for b in bands])


def draw_curves(ax, key, entries, title_size: float = 9, paper_in_legend: bool = True) -> None:
    """One cell group's learning curves on ax: each method's IQM over seeds with its 95% CI band,
    and the paper's best as a dashed line of the method's colour."""
    setting, env_id, n = key
    for i, (row, logs, budget) in enumerate(entries):
        colour = COLOURS.get(row.method, f"C{i}") if row.model_hidden is None else f"C{i}"
        x, m, lo, hi = curve_band(logs, budget)
        name = LABELS.get(row.method,
                          row.method) + (f" h{row.model_hidden}" if row.model_hidden else "")
        ax.plot(x, m, color=colour, label=f"{name} ({len(logs)} seeds)")
        if not np.all(np.isnan(lo)):
            ax.fill_between(x, lo, hi, color=colour, alpha=0.2)
        if not math.isnan(row.mean):
            ax.axhline(row.mean, color=colour, ls="--", lw=1,
                       label=f"paper {name} (best, {row.env_steps:,} steps)" if paper_in_legend
                       else None)
    ax.set_xlabel("environment steps" if not env_id.startswith("ALE/")
                  else "agent steps (x4 frames)")
    ax.set_title(f"{env_id}, {setting}, {n} expert trajectories", fontsize=title_size)
    ax.legend(fontsize=6)


def plot_curves(key, entries, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    draw_curves(ax, key, entries)
    ax.set_ylabel("evaluation return (IQM over seeds, 95% CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_overview(curves: dict, path: Path, columns: int = 3) -> None:
    """Every cell group of the report in one figure, one panel each, in the table's order. The step
    axis is logarithmic, since the on-policy rows run 10x the off-policy rows' budget."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_rows = -(-len(curves) // columns)
    fig, axes = plt.subplots(n_rows, columns, figsize=(5 * columns, 3.6 * n_rows), squeeze=False)
    for ax, (key, entries) in zip(axes.flat, curves.items()):
        draw_curves(ax, key, entries, title_size=8, paper_in_legend=False)
        ax.set_xscale("log")
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(curves):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("evaluation return (IQM, 95% CI)")
    fig.suptitle("IQM over seeds with 95% CI bands; dashed: the paper's best return of the method "
                 "of the same colour, at the paper's budget", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------
class Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


class ShowDefaults(argparse.HelpFormatter):
    """--help gives every option's default: '(default: X)' where its help does not say it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS):
            return text
        value = action.default
        value = " ".join(map(str, value)) if isinstance(value, (list, tuple)) else value
        return f"{text} (default: {value})".replace("%", "%%")


def resources_arg(text: str) -> dict:
    """--ray-resources: a JSON object of resource names to positive amounts."""
    try:
        res = json.loads(text)
    except ValueError:
        res = None
    if not (isinstance(res, dict) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
            for v in res.values())):
        raise argparse.ArgumentTypeError(f"{text!r} is not a JSON object of resource names to "
                                         """positive amounts, e.g. '{"node2": 1}'""")
    return res


def build_parser() -> Parser:
    p = Parser(description="Reproduce one of the paper's tables on Ray; see docs/reproduce.md.",
               formatter_class=ShowDefaults)
    p.add_argument("--table", required=True, choices=TABLES, help="the paper's table to reproduce")
    p.add_argument("--envs", nargs="+", help="tasks to keep (default: all of the table's)")
    p.add_argument("--methods", nargs="+", help="methods to keep, the paper's names (default: all)")
    p.add_argument("--num-expert-trajs", nargs="+", type=int,
                   help="demo counts to keep (default: all)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 5, 10],
                   help="seeds (default: 0 5 10, the paper's)")
    p.add_argument("--budget-scale", type=float, default=1.0,
                   help="fraction of the paper's env steps per run (default: 1, the paper's "
                        f"budget; a sweep above {ASK_ABOVE_CPU_HOURS:g} CPU-hours needs --yes)")
    p.add_argument("--yes", action="store_true",
                   help=f"start a sweep estimated above {ASK_ABOVE_CPU_HOURS:g} CPU-hours")
    p.add_argument("--out-root", default="runs/reproduce",
                   help="where runs, logs and demonstrations go")
    p.add_argument("--dry-run", action="store_true",
                   help="list the runs and their CPU-hours, run nothing")
    p.add_argument("--report", action="store_true",
                   help="only rebuild statistics, curves and table from the logs")
    p.add_argument("--report-dir", help="where --report writes (default: <out-root>/report)")
    p.add_argument("--address", help="Ray cluster to join (default: start a local one)")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray instance (default: all)")
    p.add_argument("--ray-resources", type=resources_arg, default=None,
                   help="custom Ray resources every task asks for, as JSON, e.g. '{\"node2\": 1}' "
                        "to place the runs on the nodes started with --resources "
                        "'{\"node2\": 1}' (default: none)")
    p.add_argument("--engine", choices=("ray", "processes"), default="ray",
                   help="ray, or a local process pool (concurrent.futures)")
    p.add_argument("--run-args", default="",
                   help="extra flags for every MuJoCo learner run, quoted (default: none)")
    p.add_argument("--atari-preset", default="small", choices=("paper", "small", "tiny"),
                   help="meirl_atari --preset")
    p.add_argument("--atari-args", default="",
                   help="extra flags for every variants/atari_variants.py run, quoted (default: "
                        "none)")
    p.add_argument("--imitation-python", default=str(ROOT / ".venv-imitation" / "bin" / "python"),
                   help="python of the imitation venv for GAIL and AIRL (default: "
                        ".venv-imitation/bin/python in the repository)")
    p.add_argument("--progress-every", type=float, default=60.0,
                   help="seconds between progress lines")
    return p


def parse(argv=None) -> argparse.Namespace:
    a = build_parser().parse_args(argv)
    if not (a.budget_scale > 0 and math.isfinite(a.budget_scale)):
        raise UsageError(f"--budget-scale must be a positive number, got {a.budget_scale}")
    for seed in a.seeds:
        check_seed(seed, "--seeds")
    if not (a.progress_every > 0 and math.isfinite(a.progress_every)):
        raise UsageError("--progress-every must be a positive number of seconds, got "
                         f"{a.progress_every}")
    if len(set(a.seeds)) != len(a.seeds):
        raise UsageError(f"--seeds has duplicates: {' '.join(map(str, a.seeds))}")
    if a.dry_run and a.report:
        raise UsageError("--dry-run and --report exclude each other")
    if a.num_cpus is not None and a.num_cpus < 1:
        raise UsageError(f"--num-cpus must be >= 1, got {a.num_cpus}")
    if a.ray_resources and a.engine != "ray":
        raise UsageError("--ray-resources needs --engine ray")
    return a


def main(argv=None) -> int:
    try:
        a = parse(argv)
        rows = select_rows(read_paper_rows(a.table), a.envs, a.methods, a.num_expert_trajs)
        out_root = Path(a.out_root).resolve()
        if a.report:
            print(report(a.table, rows, a.seeds, out_root,
                         Path(a.report_dir or out_root / "report").resolve()), end="")
            return 0
        if a.report_dir:
            raise UsageError("--report-dir needs --report")
        if any(r.kind == "imitation"
               for r in rows) and not a.dry_run and not Path(a.imitation_python).is_file():
            raise UsageError(f"GAIL/AIRL rows need the imitation venv ({a.imitation_python} is "
                             "missing): create it as docs/reproduce.md says, or leave them out "
                             "with --methods")
        dac = dac_flags(sys.executable) if any(r.method == "DAC" for r in rows) else DAC_AS_FLAGS
        runs = expand(rows, a.seeds, a.budget_scale, out_root, sys.executable, a.imitation_python,
                      dac, tuple(shlex.split(a.run_args)), a.atari_preset,
                      tuple(shlex.split(a.atari_args)))
        if not a.dry_run:
            check_cost(runs, a.num_cpus, a.yes)
    except (UsageError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.dry_run:
        dry_run(runs, a.num_cpus)
        return 0
    # a killed sweep still shuts Ray down and ends its runs
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        return sweep(runs, out_root, a.engine, a.address, a.num_cpus, a.progress_every,
                     a.ray_resources)
    except UsageError as e:  # the cluster cannot hold the runs: nothing was submitted
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the same command resumes the sweep", file=sys.stderr)
        return 130


def _interrupt(signum, frame):
    raise KeyboardInterrupt


if __name__ == "__main__":
    sys.exit(main())
