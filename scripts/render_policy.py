"""A GIF of trained policies: one evaluation episode of each run's final actor, side by side.

    python scripts/render_policy.py RUN_DIR [RUN_DIR ...] --out hopper.gif [--episode 0]

Each RUN_DIR holds args.json and checkpoint.pt (or the actor.pt of scripts/policy_gait.py
--extract). The episode is eval.csv's episode number --episode: the same env, noise and seed, the
policy deterministic, so the return printed is that episode's. A run whose episode ends first
holds its last frame. Rendering needs OpenGL; on a machine without a display MuJoCo's software
renderer is used (Debian: `apt install libosmesa6`; video.py, whose frame recorder this uses).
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
sys.path.insert(0, str(ROOT / "scripts"))

# first: video picks MuJoCo's OpenGL backend (osmesa without a display) before anything renders
from video import (FrameRecorder, close_rendering, render_env, rendering_failed,  # noqa: E402
                   save_gif)
import meirl_mujoco as mm  # noqa: E402
import mujoco_demos as md  # noqa: E402
import variants.mujoco_variants as vm  # noqa: E402
from policy_gait import actor_file, final_actor  # noqa: E402
from runfiles import UsageError, run_cli  # noqa: E402


@dataclasses.dataclass
class Cli:
    """A GIF of one evaluation episode of trained meirl_mujoco.py policies, side by side."""

    runs: tyro.conf.Positional[tuple[Path, ...]]
    """run folders of meirl_mujoco.py or variants/mujoco_variants.py"""
    out: Path
    """the GIF to write (a new file)"""
    episode: int = 0
    """which evaluation episode (its seed is the evaluation's base plus this)"""
    every: int = 4
    """keep every N-th frame"""
    size: int = 240
    """frame width and height in pixels"""
    fps: int = 25
    """frames per second of the GIF"""
    max_steps: int = 1000
    """stop the episode after this many steps"""


def check(cli: Cli) -> None:
    missing = [str(r) for r in cli.runs if not (r / "args.json").is_file() or actor_file(r) is None]
    if missing:
        raise UsageError("no args.json and checkpoint.pt (or actor.pt) of a run in "
                         f"{', '.join(missing)}")
    if cli.out.exists():
        raise UsageError(f"{cli.out} exists; name a new file")
    if cli.out.suffix.lower() != ".gif":
        raise UsageError(f"--out must end in .gif, got {cli.out}")
    for name in ("every", "size", "fps", "max_steps"):
        if getattr(cli, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be positive")
    if cli.episode < 0:
        raise UsageError(f"--episode must be 0 or more, got {cli.episode}")


def played(run: Path, cli: Cli) -> tuple[list, str]:
    """The frames of the run's evaluation episode cli.episode, and a line that describes it."""
    args = vm.stored_args(run)
    env = FrameRecorder(render_env(args, cli.size), cli.every, cli.max_steps)
    actor, step = final_actor(run, env)
    try:
        ep = md.policy_episodes(env, actor.act, 1, mm.EVAL_SEED_BASE + cli.episode)[0]
    except Exception as e:  # no OpenGL: MuJoCo's renderer fails on its first frame
        raise rendering_failed(e) from None
    finally:
        close_rendering(env)
    return env.frames, (f"{run}: {args.env_id} noise std {args.noise_std}, policy at step {step}, "
                        f"evaluation episode {cli.episode}: return {ep['return']:.1f} over "
                        f"{len(ep['rew'])} steps, x distance {ep['x_distance']:.2f}")


def side_by_side(clips: list[list]) -> list:
    """One frame per time step, the clips' frames left to right; a finished clip holds its last."""
    n = max(len(c) for c in clips)
    return [np.concatenate([c[min(t, len(c) - 1)] for c in clips], axis=1) for t in range(n)]


def main(cli: Cli) -> int:
    check(cli)
    torch.set_num_threads(1)
    clips, lines = zip(*(played(run, cli) for run in cli.runs))
    frames = side_by_side(list(clips))
    save_gif(cli.out, frames, cli.fps)
    print(f"{cli.out}: {len(frames)} frames of {cli.size * len(clips)} x {cli.size} pixels")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main, Cli))
