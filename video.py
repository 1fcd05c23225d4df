"""Frames of MuJoCo episodes and GIFs of them: scripts/render_policy.py's side-by-side GIFs and the
engine's --capture-video evaluation GIFs (runs/.../videos/step_<N>.gif).

Rendering needs OpenGL. On a machine without a display (and no MUJOCO_GL of the user's) the
environments made here render with MuJoCo's software renderer, OSMesa (Debian: `apt install
libosmesa6`).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import gymnasium as gym

import mujoco_demos as md
from runfiles import UsageError

VIDEO_EVERY, VIDEO_SIZE, VIDEO_FPS = 4, 160, 25  # --capture-video: every 4th frame, 160 px, 25 fps


def use_software_gl() -> None:
    """Without a display, OSMesa: gymnasium reads MUJOCO_GL at the first frame, PyOpenGL its
    platform when it is first imported (which rendering does)."""
    if not os.environ.get("DISPLAY") and "MUJOCO_GL" not in os.environ:
        os.environ["MUJOCO_GL"] = "osmesa"
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


def rendering_env(env_id: str, size: int) -> gym.Env:
    """gymnasium's env_id rendering size x size RGB frames."""
    md.check_env_id(env_id)
    use_software_gl()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # v4 deprecation warning, as in md.make_env
        return gym.make(env_id, render_mode="rgb_array", width=size, height=size)


def close_rendering(env: gym.Env) -> None:
    """env.close(), which frees MuJoCo's OpenGL contexts, and their later frees made no-ops:
    the objects outlive the env (tracebacks hold them), and OSMesa's free at the interpreter's
    exit runs after its library is unloaded and prints a traceback."""
    renderer = getattr(env.unwrapped, "mujoco_renderer", None)
    viewers = list(renderer._viewers.values()) if renderer is not None else []
    env.close()
    for viewer in viewers:
        viewer.opengl_context.free = lambda: None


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
    """The run's stochastic task (md.make_env's: args.env_id, noise_std, noise_mode), rendering
    size x size RGB frames."""
    return md.GaussianDynamicsNoise(rendering_env(args.env_id, size), args.noise_std,
                                    args.noise_mode)


def rendering_failed(e: Exception) -> UsageError:
    """The one line for a renderer that does not start (no OpenGL)."""
    first = (str(e).strip().splitlines() or [""])[0]
    return UsageError(f"rendering failed ({type(e).__name__}: {first}); MuJoCo needs OpenGL, e.g. "
                      "MUJOCO_GL=osmesa with libosmesa6 installed")


def check_rendering(env_id: str) -> None:
    """Render one tiny frame of env_id, or refuse in one line (before a run starts)."""
    env = rendering_env(env_id, 8)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # GLFW's warnings without a display: the error says it
            env.reset(seed=0)
            env.render()
    except Exception as e:  # no OpenGL: MuJoCo's renderer fails on its first frame
        raise rendering_failed(e) from None
    finally:
        close_rendering(env)


def can_render(env_id: str) -> bool:
    """Whether MuJoCo renders a frame of env_id here (check_rendering, answered instead of
    refused)."""
    try:
        check_rendering(env_id)
        return True
    except UsageError:
        return False


def save_gif(path: Path, frames: list, fps: int) -> None:
    """frames as an endlessly looping GIF at path (its folder created)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, frames, duration=1000 / fps, loop=0)


def recorded_episode(args, act, seed: int, path: Path) -> dict:
    """md.policy_episodes' episode of policy act on seed, played on a rendering copy of the run's
    task (the same return: rendering reads the simulation, never steps it), its frames written to
    path as a GIF."""
    env = FrameRecorder(render_env(args, VIDEO_SIZE), VIDEO_EVERY, max_steps=10**9)
    try:
        (episode,) = md.policy_episodes(env, act, 1, seed)
    finally:
        close_rendering(env)
    save_gif(path, env.frames, VIDEO_FPS)
    return episode
