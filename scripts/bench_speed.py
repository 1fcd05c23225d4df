"""Steady-state env steps per second of ME-IRL and of plain SAC, every variant in one process, one
thread.

    python scripts/bench_speed.py --baseline-commit HEAD~1  # Hopper-v4, the default variants
    python scripts/bench_speed.py --variants "ME-IRL (paper settings)" "ME-IRL --compile" \
        --steps 2000

Each variant runs --starting-step pre-training steps, then --warmup-steps training steps
(compilation included), then the --steps training steps of the window. Only the window is timed:
from the wall-clock of its first env step to that of the step after its last, so evaluation,
checkpoints and the warm-up stay outside it; the warm-up's own time is reported on its own line. Two
plain-SAC baselines, on the true reward:
  * "plain SAC (sac_expert.py)": the experts' SAC (CleanRL's sizes: [256, 256], batch 256, the actor
    updated twice every second step);
  * "plain SAC (meirl_mujoco --plain-sac)": meirl_mujoco's own SAC at the paper's sizes, exactly the
    SAC inside ME-IRL, so the ratio to it is ME-IRL's overhead.
The ME-IRL, DAC and small-SAC variants run variants/mujoco_variants.py (meirl_mujoco.py's loop with
the variant flags). `--baseline-commit` times that engine (where the commit has one, else the
commit's meirl_mujoco.py, which held those flags) and sac_expert.py as they were at that commit,
from a temporary git worktree, in the same process, each with the commit's own project modules.
Demonstrations come from a randomly initialised actor (speed does not depend on their quality).
Writes results/mujoco/speed/bench_speed.{csv,md} (or --out).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import mujoco_demos as md  # noqa: E402
import sac_expert  # noqa: E402
import variants.mujoco_variants as vm  # noqa: E402
from runfiles import UsageError, check_seed  # noqa: E402

MAKE_ENV = md.make_env

EXPERT_SAC = "plain SAC (sac_expert.py)"
SMALL_SAC = "plain SAC (meirl_mujoco --plain-sac)"
AT_BASELINE = " at --baseline-commit"
BASELINE = "ME-IRL (paper settings)" + AT_BASELINE
EXPERT_BASELINE = EXPERT_SAC + AT_BASELINE
SMALL_BASELINE = SMALL_SAC + AT_BASELINE
# name -> (script, its flags); a script's baseline variant runs that script from --baseline-commit;
# "engine" is the file with main, Args and the variant flags (see engine_file)
VARIANTS = {
    EXPERT_BASELINE: ("sac_expert", {}),
    EXPERT_SAC: ("sac_expert", {}),
    "plain SAC (sac_expert.py --compile)": ("sac_expert", {"compile": True}),
    SMALL_BASELINE: ("engine", {"plain_sac": True}),
    SMALL_SAC: ("engine", {"plain_sac": True}),
    "plain SAC (meirl_mujoco --plain-sac --compile)": ("engine", {"plain_sac": True,
                                                                   "compile": True}),
    BASELINE: ("engine", {}),
    "ME-IRL (paper settings)": ("engine", {}),
    "ME-IRL --compile": ("engine", {"compile": True}),
    "ME-IRL --model-bf16": ("engine", {"model_bf16": True}),
    "ME-IRL --rollout-every 10": ("engine", {"rollout_every": 10}),
    "ME-IRL --compile --model-train-every 2": ("engine", {"compile": True, "model_train_every": 2}),
    "DAC (--method dac)": ("engine", {"method": "dac"}),
    "DAC (--method dac --compile)": ("engine", {"method": "dac", "compile": True}),
}
DEFAULT_VARIANTS = (EXPERT_BASELINE, EXPERT_SAC, "plain SAC (sac_expert.py --compile)",
                    SMALL_BASELINE, SMALL_SAC, "plain SAC (meirl_mujoco --plain-sac --compile)",
                    BASELINE, "ME-IRL (paper settings)", "ME-IRL --compile")


@dataclasses.dataclass
class Bench:
    env_id: str = "Hopper-v4"
    """task to time"""
    steps: int = 2000
    """training steps in the timed window of each variant"""
    warmup_steps: int = 1000
    """training steps before the window (compilation included), timed on their own"""
    starting_step: int = 300
    """pre-training steps per variant (fills D_env, trains the model), not timed"""
    seed: int = 0
    """seed of every variant"""
    device: str = "cpu"
    """--device of the ME-IRL, DAC and small-SAC variants (sac_expert.py runs on the CPU)"""
    variants: tuple[str, ...] = DEFAULT_VARIANTS
    """which variants to run (names as in VARIANTS)"""
    baseline_commit: str | None = None
    """git commit whose MuJoCo engine and sac_expert.py are the baseline variants (a worktree)"""
    machine_note: str = "2-core machine"
    """free text about the machine's load, written under the table"""
    out: str = "results/mujoco/speed/bench_speed"
    """output path without extension (.csv and .md are written)"""
    force: bool = False
    """replace the .csv and .md at --out if they exist"""


def random_actor_demos(env_id: str, folder: Path) -> Path:
    env = md.make_env(env_id, 0.5)
    torch.manual_seed(0)
    actor = md.Actor(env.observation_space.shape[0], env.action_space.shape[0],
                     env.action_space.low, env.action_space.high, hidden=16)
    md.save_actor(actor, folder / "actor.pt", {})
    return md.collect_demos(env_id, 0.5, 10, 0, expert=folder / "actor.pt", out=folder / "demo.npz",
                            progress=False)


def engine_file(folder: Path) -> Path:
    """The file of a checkout that provides main and Args with the variant flags: the engine
    variants/mujoco_variants.py where it exists, else meirl_mujoco.py (which held them all)."""
    engine = folder / "variants" / "mujoco_variants.py"
    return engine if engine.is_file() else folder / "meirl_mujoco.py"


def baseline_module(commit: str, folder: Path, script: str):
    """`script` as it was at `commit`, imported under another name from a temporary git worktree,
    with the worktree's own top-level modules (meirl_mujoco, mujoco_nets, runfiles...) behind its
    imports; this process's modules of those names are put back afterwards."""
    import importlib.util
    import subprocess

    if not folder.exists():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(folder), commit],
                       check=True, capture_output=True)
    path = engine_file(folder) if script == "engine" else folder / f"{script}.py"
    local = [p.stem for p in folder.glob("*.py")]
    saved = {name: sys.modules.pop(name) for name in local if name in sys.modules}
    sys.path.insert(0, str(folder))
    try:
        spec = importlib.util.spec_from_file_location(f"{path.stem}_baseline", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses look their module up there
        spec.loader.exec_module(module)
    finally:
        # the engine puts its checkout's root on sys.path itself
        sys.path[:] = [p for p in sys.path if p not in (str(folder), str(folder.resolve()))]
        for name in local:
            sys.modules.pop(name, None)  # the commit's copy lives on in the baseline's references
        sys.modules.update(saved)
    return module


def clocked(make_env, stamps: list):
    """make_env whose envs append the wall-clock of every step call to stamps (the env object is
    unchanged, so checkpoints still see its own wrappers)."""
    def make(*a, **kw):
        env = make_env(*a, **kw)
        step = env.step

        def timed_step(action):
            stamps.append(time.perf_counter())
            return step(action)

        env.step = timed_step
        return env

    return make


def run_variant(name: str, module, b: Bench, demo: Path, run_dir: Path) -> dict:
    """Run one variant to the end of its window; its warm-up and window rates from the env-step
    clock."""
    script, flags = VARIANTS[name]
    stamps: list[float] = []
    total = b.starting_step + b.warmup_steps + b.steps
    if script == "sac_expert":
        # sac_expert builds its envs with md.make_env
        module.md.make_env = clocked(MAKE_ENV, stamps)
        known = {f.name for f in dataclasses.fields(module.Args)}
        module.main(module.Args(**{k: v for k, v in dict(
            env_id=b.env_id, seed=b.seed, total_timesteps=total, learning_starts=b.starting_step,
            eval_every=10**9, checkpoint_every=10**9, run_dir=str(run_dir), ship=False,
            **flags).items()
            if k in known}))
    else:
        module.make_noisy_env = clocked(module.make_noisy_env, stamps)  # the commit's own env
        known = {f.name for f in dataclasses.fields(module.Args)}
        device = {"device": b.device} if "device" in known else {}
        module.main(
            module.Args(env_id=b.env_id, seed=b.seed, demo_path=str(demo), total_timesteps=total,
                                starting_step=b.starting_step, eval_every=10**9, eval_episodes=1,
                                log_every=10**9, checkpoint_every=10**9, run_dir=str(run_dir),
                        **device,
                                **flags))
    start, window = b.starting_step, b.starting_step + b.warmup_steps
    stamps.append(time.perf_counter())  # the end of the last step
    warm_s = stamps[window] - stamps[start]
    return {"variant": name, "env_id": b.env_id, "warmup_steps": b.warmup_steps,
            "warmup_s": round(warm_s, 3), "timed_steps": b.steps,
            "sps": round(b.steps / (stamps[total] - stamps[window]), 1)}


def gpu_name(device: str) -> str:
    """The device the ME-IRL, DAC and small-SAC variants ran on, in words."""
    if device != "cpu" and torch.cuda.is_available():
        return f"cuda ({torch.cuda.get_device_name(0)})"
    return "the CPU"


def checked_out_path(b: Bench) -> Path:
    """The output path of b (without extension), after refusing an unknown variant, a bad number,
    task or seed, and an existing output without --force (UsageError)."""
    unknown = [v for v in b.variants if v not in VARIANTS]
    if unknown:
        raise UsageError(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    if b.steps < 1 or b.starting_step < 1 or b.warmup_steps < 0:
        raise UsageError("--steps and --starting-step must be positive, --warmup-steps >= 0")
    md.check_env_id(b.env_id)
    check_seed(b.seed)
    out_path = ROOT / b.out if not Path(b.out).is_absolute() else Path(b.out)
    existing = [p for p in (out_path.with_suffix(".csv"), out_path.with_suffix(".md"))
                if p.exists()]
    if existing and not b.force:
        raise UsageError(f"{existing[0]} exists: pass --force to replace it or choose another "
                         "--out")
    return out_path


def run_variants(b: Bench) -> list[dict]:
    """The row of every variant of b that runs (a baseline one needs --baseline-commit), each in
    a temporary run folder; the baseline's worktree is removed afterwards."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        demo = random_actor_demos(b.env_id, tmp)
        try:
            for i, name in enumerate(b.variants):
                script = VARIANTS[name][0]
                module = {"engine": vm, "sac_expert": sac_expert}[script]
                if name.endswith(AT_BASELINE):
                    if b.baseline_commit is None:
                        continue
                    module = baseline_module(b.baseline_commit, tmp / "baseline", script)
                try:
                    row = run_variant(name, module, b, demo, tmp / f"run{i}")
                finally:
                    md.make_env = MAKE_ENV
                    if hasattr(module, "make_noisy_env"):
                        module.make_noisy_env = MAKE_ENV
                rows.append(row)
                print(f"{name}: warm-up {row['warmup_steps']} steps in {row['warmup_s']} s; "
                      f"{row['sps']} env steps/s over the {row['timed_steps']}-step window",
                      flush=True)
        finally:
            if b.baseline_commit is not None and (tmp / "baseline").exists():
                import subprocess

                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(tmp / "baseline")],
                               capture_output=True)
    return rows


def add_ratios(rows: list[dict]) -> None:
    """Give each row its time per step against both plain SACs and its speed against its
    baseline (nan where that variant did not run)."""
    for key, ref in (("cost_vs_expert_sac", EXPERT_SAC), ("cost_vs_small_sac", SMALL_SAC)):
        base = next((r["sps"] for r in rows if r["variant"] == ref), float("nan"))
        for r in rows:
            r[key] = round(base / r["sps"], 2)
    for r in rows:
        script, flags = VARIANTS[r["variant"]]
        ref = (EXPERT_BASELINE if script == "sac_expert" else SMALL_BASELINE
               if flags.get("plain_sac")
               else BASELINE)
        base = next((x["sps"] for x in rows if x["variant"] == ref), float("nan"))
        r["speedup_vs_baseline"] = round(r["sps"] / base, 2)


def markdown_table(b: Bench, rows: list[dict]) -> str:
    """The .md table of the rows, under a line on the settings and the machine."""
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")),
               platform.processor()) if Path("/proc/cpuinfo").exists() \
        else platform.processor()
    lines = [f"Steady-state speed on {b.env_id}, seed {b.seed}: {b.starting_step} pre-training "
             f"steps, {b.warmup_steps} warm-up training steps (compilation included), then a "
             f"{b.steps}-step timed window; {cpu} ({platform.machine()}, {os.cpu_count()} cores), "
             f"torch {torch.__version__}, 1 torch thread, the ME-IRL learner on "
             f"{gpu_name(b.device)}, {b.machine_note}.", ""]
    if b.baseline_commit is not None:
        lines[0] += f" Baseline: the MuJoCo engine and sac_expert.py at commit {b.baseline_commit}."
    lines += ["| variant | warm-up s | env steps/s | time per step vs sac_expert.py SAC | vs "
              "--plain-sac SAC | speed vs its baseline |", "|---|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['variant']} | {r['warmup_s']} | {r['sps']} | {r['cost_vs_expert_sac']}x | "
              f"{r['cost_vs_small_sac']}x | {r['speedup_vs_baseline']}x |" for r in rows]
    return "\n".join(lines) + "\n"


def main(b: Bench) -> int:
    try:
        out_path = checked_out_path(b)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    rows = run_variants(b)
    add_ratios(rows)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with open(out_path.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    text = markdown_table(b, rows)
    out_path.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Bench)))
