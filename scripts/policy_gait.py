"""What a trained meirl_mujoco.py policy does on its evaluation episodes: return, length, distance.

    python scripts/policy_gait.py RUN_DIR [RUN_DIR ...] [--episodes 10]
    python scripts/policy_gait.py RUN_DIR --extract RUN_DIR/actor.pt  # keeps what it reads (kB)

For each run folder (its args.json and checkpoint.pt, or the actor.pt --extract wrote) it rebuilds
the actor, plays the deterministic policy on the run's own evaluation episodes (meirl_mujoco's
deterministic_episodes: the same env, noise and episode seeds as eval.csv's rows)
and reports per run the mean return, the mean episode length and the mean distance the torso's root
joint moved along x (qpos[0]) by the episode's end. On Hopper-v4 a return near 1000 is either a
hop forward that falls early or an episode of 1000 steps that barely moves (the alive bonus is 1 per
step): the length and the distance tell which. The checkpoint's last step is reported with it, since
the policy is the one at the end of the run, not the best evaluation's.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import meirl_mujoco as mm  # noqa: E402
import mujoco_demos as md  # noqa: E402
import variants.mujoco_variants as vm  # noqa: E402
from mujoco_nets import Actor  # noqa: E402
from runfiles import UsageError, atomic_save, load_checkpoint, run_cli  # noqa: E402


@dataclasses.dataclass
class Cli:
    """Return, episode length and x distance of trained meirl_mujoco.py policies on their evaluation
    episodes."""

    runs: tyro.conf.Positional[tuple[Path, ...]]
    """run folders of meirl_mujoco.py or variants/mujoco_variants.py, each holding args.json and
    checkpoint.pt (or the actor.pt --extract wrote)"""
    episodes: int = 10
    """evaluation episodes per run (seeds from the evaluation's base, as in eval.csv)"""
    extract: Path | None = None
    """with one run: also write its actor and checkpoint step (all this script reads) to this new
    file"""


def actor_file(run: Path) -> Path | None:
    return next((p for p in (run / "checkpoint.pt", run / "actor.pt") if p.is_file()), None)


def final_actor(run: Path, env, extract: Path | None = None) -> tuple[Actor, int]:
    """The run's final actor (from checkpoint.pt or actor.pt) for env's spaces, and its step;
    with extract, also written there."""
    args = vm.stored_args(run)  # the engine's Args: a teaching-file run at its defaults
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    actor = Actor(obs_dim, act_dim, env.action_space.low, env.action_space.high, args.policy_hidden)
    path = actor_file(run)
    ck = (load_checkpoint(path) if path.name == "checkpoint.pt"
          else torch.load(path, weights_only=True))
    if extract is not None:
        atomic_save({"step": ck["step"], "actor": ck["actor"]}, extract, checkpoint=False)
    actor.load_state_dict(ck["actor"])
    return actor, int(ck["step"])


def gait(run: Path, episodes: int, extract: Path | None = None) -> dict:
    """Mean return, length and x distance of the run's final deterministic policy on its evaluation
    episodes."""
    args = vm.stored_args(run)
    env = md.make_env(args.env_id, args.noise_std, args.noise_mode)
    actor, step = final_actor(run, env, extract)
    played = md.policy_episodes(env, actor.act, episodes, mm.EVAL_SEED_BASE)
    env.close()
    return {"run": run.as_posix(), "step": step, "episodes": episodes,
            "return": float(np.mean([e["return"] for e in played])),
            "length": float(np.mean([len(e["rew"]) for e in played])),
            "distance": float(np.mean([e["x_distance"] for e in played]))}


def table(rows: list[dict]) -> str:
    out = ["| run | checkpoint step | episodes | return | length | x distance |",
           "|---|---:|---:|---:|---:|---:|"]
    out += [f"| {r['run']} | {r['step']} | {r['episodes']} | {r['return']:.1f} | "
            f"{r['length']:.0f} | {r['distance']:.2f} |" for r in rows]
    return "\n".join(out) + "\n"


def main(cli: Cli) -> int:
    missing = [str(r) for r in cli.runs if not (r / "args.json").is_file() or actor_file(r) is None]
    if missing:
        raise UsageError("no args.json and checkpoint.pt (or actor.pt) of an ME-IRL run in: "
                         f"{', '.join(missing)}")
    if cli.episodes < 1:
        raise UsageError(f"--episodes must be positive, got {cli.episodes}")
    if cli.extract is not None and (len(cli.runs) != 1 or cli.extract.exists()):
        raise UsageError(f"--extract takes one run and a new file (got {len(cli.runs)} runs, "
                         f"{cli.extract})")
    torch.set_num_threads(1)
    print(table([gait(r, cli.episodes, cli.extract) for r in cli.runs]), end="")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main, Cli))
