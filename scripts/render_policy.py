"""A GIF of trained policies: one evaluation episode of each run's final actor, side by side.

    python scripts/render_policy.py RUN_DIR [RUN_DIR ...] --out hopper.gif [--episode 0]

Each RUN_DIR holds args.json and checkpoint.pt (or the actor.pt of scripts/policy_gait.py
--extract). The episode is eval.csv's episode number --episode: the same env, noise and seed, the
policy deterministic, so the return printed is that episode's. A run whose episode ends first
holds its last frame. Rendering needs OpenGL; on a machine
without a display MuJoCo's software renderer is used (Debian: `apt install libosmesa6`).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

if not os.environ.get("DISPLAY"):  # MuJoCo reads these when it first renders
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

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


class FrameRecorder(gym.Wrapper):
    """Renders every `every`-th step of the env it wraps; ends the episode after max_steps."""

    def __init__(self, env: gym.Env, every: int, max_steps: int):
        super().__init__(env)
        self.every, self.max_steps, self.frames, self.steps = every, max_steps, [], 0

    def reset(self, **kw):
        out = super().reset(**kw)
        self.frames, self.steps = [self.env.render()], 0
        return out

    def step(self, action):
        o, r, term, trunc, info = super().step(action)
        self.steps += 1
        if self.steps % self.every == 0:
            self.frames.append(self.env.render())
        return o, r, term, trunc or self.steps >= self.max_steps, info


def render_env(args, size: int) -> gym.Env:
    """The run's stochastic task (md.make_env's), rendering size x size RGB frames."""
    md.check_env_id(args.env_id)
    base = gym.make(args.env_id, render_mode="rgb_array", width=size, height=size)
    return md.GaussianDynamicsNoise(base, args.noise_std, args.noise_mode)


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
        raise UsageError(f"rendering failed ({type(e).__name__}: {e}); MuJoCo needs OpenGL, e.g. "
                         "MUJOCO_GL=osmesa with libosmesa6 installed") from None
    finally:
        env.close()
    return env.frames, (f"{run}: {args.env_id} noise std {args.noise_std}, policy at step {step}, "
                        f"evaluation episode {cli.episode}: return {ep['return']:.1f} over "
                        f"{len(ep['rew'])} steps, x distance {ep['x_distance']:.2f}")


def side_by_side(clips: list[list]) -> list:
    """One frame per time step, the clips' frames left to right; a finished clip holds its last."""
    n = max(len(c) for c in clips)
    return [np.concatenate([c[min(t, len(c) - 1)] for c in clips], axis=1) for t in range(n)]


def main(cli: Cli) -> int:
    check(cli)
    import imageio.v2 as imageio

    torch.set_num_threads(1)
    clips, lines = zip(*(played(run, cli) for run in cli.runs))
    frames = side_by_side(list(clips))
    imageio.mimsave(cli.out, frames, duration=1000 / cli.fps, loop=0)
    print(f"{cli.out}: {len(frames)} frames of {cli.size * len(clips)} x {cli.size} pixels")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main, Cli))
