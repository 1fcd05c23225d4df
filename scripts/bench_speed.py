"""Env steps per second of ME-IRL vs plain SAC (same networks, same batch), in one process, one run.

    python scripts/bench_speed.py                       # Hopper-v4, 1,000 measured steps per variant
    python scripts/bench_speed.py --env-id InvertedPendulum-v4 --steps 500

Each variant runs for --starting-step pre-training steps plus --steps training steps; only the training
phase (after STARTING_STEP, where ME-IRL does all its work) is timed, evaluation and checkpoints excluded.
Two plain-SAC baselines, both on the true reward:
  * "plain SAC (sac_expert.py)": the experts' SAC, the baseline the issue names: CleanRL's settings
    ([256, 256] actor and critics, batch 256, actor updated twice every second step);
  * "plain SAC (meirl_mujoco --plain-sac)": meirl_mujoco's own SAC at the paper's sizes (actor [64, 64],
    critics [128, 128], batch 128): exactly the SAC inside ME-IRL, so the ratio to it is ME-IRL's overhead.
Demonstrations come from a randomly initialised actor (speed does not depend on their quality), so
the benchmark needs no shipped expert. Writes results/mujoco/speed/bench_speed.{csv,md} (or --out).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import meirl_mujoco as mm  # noqa: E402
import mujoco_demos as md  # noqa: E402
import sac_expert  # noqa: E402
from runfiles import UsageError, check_seed  # noqa: E402

EXPERT_SAC = "plain SAC (sac_expert.py)"
SMALL_SAC = "plain SAC (meirl_mujoco --plain-sac)"
BASELINE = "ME-IRL (paper settings) at --baseline-commit"
VARIANTS = {
    EXPERT_SAC: None,
    SMALL_SAC: {"plain_sac": True},
    BASELINE: {},
    "ME-IRL (paper settings)": {},
    "ME-IRL --compile": {"compile": True},
    "ME-IRL --model-bf16": {"model_bf16": True},
    "ME-IRL --model-bf16 --rollout-every 10": {"model_bf16": True, "rollout_every": 10},
    "ME-IRL --rollout-every 10": {"rollout_every": 10},
    "ME-IRL --rollout-every 10 --model-train-every 4": {"rollout_every": 10, "model_train_every": 4},
    "DAC (--reward-shaping none --no-model-rollouts --model-action-ratio 0)": {
        "reward_shaping": "none", "model_rollouts": False, "model_action_ratio": 0.0},
}


@dataclasses.dataclass
class Bench:
    env_id: str = "Hopper-v4"
    """task to time"""
    steps: int = 1000
    """timed training steps per variant (after STARTING_STEP)"""
    starting_step: int = 500
    """untimed pre-training steps per variant (fills D_env, trains the model)"""
    seed: int = 0
    """seed of every variant"""
    variants: tuple[str, ...] = tuple(VARIANTS)
    """which variants to run (names as in VARIANTS)"""
    baseline_commit: str | None = None
    """git commit whose meirl_mujoco.py is timed as the baseline variant (checked out in a temporary worktree)"""
    machine_note: str = "2-core machine"
    """free text about the machine's load, written under the table"""
    out: str = "results/mujoco/speed/bench_speed"
    """output path without extension (.csv and .md are written)"""
    force: bool = False
    """replace the .csv and .md at --out if they exist"""


def random_actor_demos(env_id: str, folder: Path) -> Path:
    env = md.make_env(env_id, 0.5)
    torch.manual_seed(0)
    actor = md.Actor(env.observation_space.shape[0], env.action_space.shape[0], env.action_space.low,
                     env.action_space.high, hidden=16)
    md.save_actor(actor, folder / "actor.pt", {})
    return md.collect_demos(env_id, 0.5, 10, 0, expert=folder / "actor.pt", out=folder / "demo.npz", progress=False)


def baseline_module(commit: str, folder: Path):
    """meirl_mujoco.py as it was at `commit`, imported under another name from a temporary git worktree."""
    import importlib.util
    import subprocess

    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(folder), commit], check=True,
                   capture_output=True)
    spec = importlib.util.spec_from_file_location("meirl_mujoco_baseline", folder / "meirl_mujoco.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def main(b: Bench) -> int:
    unknown = [v for v in b.variants if v not in VARIANTS]
    if unknown or b.steps <= 0 or b.starting_step <= 0:
        print(f"error: unknown variants {unknown} or non-positive --steps/--starting-step", file=sys.stderr)
        return 2
    out_path = ROOT / b.out if not Path(b.out).is_absolute() else Path(b.out)
    existing = [p for p in (out_path.with_suffix(".csv"), out_path.with_suffix(".md")) if p.exists()]
    try:
        md.check_env_id(b.env_id)
        check_seed(b.seed)
        if existing and not b.force:
            raise UsageError(f"{existing[0]} exists: pass --force to replace it or choose another --out")
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        demo = random_actor_demos(b.env_id, tmp)
        for i, name in enumerate(b.variants):
            module = mm
            if name == BASELINE:
                if b.baseline_commit is None:
                    continue
                module = baseline_module(b.baseline_commit, tmp / "baseline")
            if VARIANTS[name] is None:
                se_args = sac_expert.Args(env_id=b.env_id, seed=b.seed, total_timesteps=b.starting_step + b.steps,
                                          learning_starts=b.starting_step, eval_every=10**9, checkpoint_every=10**9,
                                          run_dir=str(tmp / f"run{i}"), ship=False)
                sac_expert.main(se_args)
                t = json.loads((tmp / f"run{i}" / "timing.json").read_text())
                rows.append({"variant": name, "env_id": b.env_id, "timed_steps": t["learning_steps"],
                             "sps": round(t["learning_sps"], 1)})
                print(f"{name}: {t['learning_sps']:.1f} env steps/s over {t['learning_steps']} training steps",
                      flush=True)
                continue
            args = module.Args(env_id=b.env_id, seed=b.seed, demo_path=str(demo), total_timesteps=b.starting_step + b.steps,
                           starting_step=b.starting_step, eval_every=10**9, eval_episodes=1, log_every=10**9,
                           checkpoint_every=10**9, run_dir=str(tmp / f"run{i}"), **VARIANTS[name])
            out = module.main(args)
            rows.append({"variant": name, "env_id": b.env_id, "timed_steps": out["train_steps"],
                         "sps": round(out["train_sps"], 1)})
            print(f"{name}: {out['train_sps']:.1f} env steps/s over {out['train_steps']} training steps", flush=True)
        if b.baseline_commit is not None:
            import subprocess

            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp / "baseline")],
                           capture_output=True)
    for key, ref in (("cost_vs_expert_sac", EXPERT_SAC), ("cost_vs_small_sac", SMALL_SAC), ("speedup_vs_baseline", BASELINE)):
        base = next((r["sps"] for r in rows if r["variant"] == ref), float("nan"))
        for r in rows:
            r[key] = round((r["sps"] / base) if key == "speedup_vs_baseline" else (base / r["sps"]), 2) \
                if r["sps"] else float("nan")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with open(out_path.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    machine = (f"{platform.machine()} CPU, torch {torch.__version__}, 1 torch thread, {b.machine_note}")
    lines = [f"Speed on {b.env_id}: {b.steps} timed steps after {b.starting_step} pre-training steps, seed {b.seed}; "
             f"{machine}.", "", "| variant | env steps/s | time per step vs sac_expert.py SAC | vs --plain-sac SAC | speed vs baseline |",
             "|---|---:|---:|---:|---:|"]
    if b.baseline_commit is not None:
        lines[0] += f" Baseline: meirl_mujoco.py at commit {b.baseline_commit[:12]}."
    lines += [f"| {r['variant']} | {r['sps']} | {r['cost_vs_expert_sac']}x | {r['cost_vs_small_sac']}x | "
              f"{r['speedup_vs_baseline']}x |"
              for r in rows]
    text = "\n".join(lines) + "\n"
    out_path.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Bench)))
