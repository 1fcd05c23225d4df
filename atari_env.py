"""The sticky-action Atari envs and their frames, shared by the learners and the expert.

Each agent step repeats the action 4 frames and observes the pixel-wise max of the last two
(SpaceInvaders draws its bolts on odd frames, which the last frame alone never shows); sticky
actions 0.25 are the task's stochasticity (paper Sec. 5, "Stochastic Atari Task"); frames are
ALE grayscale, area-resized to 64x64 uint8 as Dreamer does. Every demonstration file and
checkpoint records OBS_PIPELINE, and a reader refuses frames of any other pipeline. The
demonstration files atari_expert.py writes are read here.
"""

from __future__ import annotations

import os
import pickle
import zipfile
import zlib
from pathlib import Path
from typing import Literal, NamedTuple

import ale_py
import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F

from runfiles import UsageError

gym.register_envs(ale_py)

ROOT = Path(__file__).resolve().parent

Game = Literal["SpaceInvaders", "BattleZone"]
OBS_PIPELINE = ("ALE v5 frameskip 1, sticky 0.25; repeat 4, max of the last 2 frames; "
                "grayscale; area 64x64")


class MaxPoolFrameSkip(gym.Wrapper):
    """Repeat each action `skip` frames and return the pixel-wise max of the last two, as
    gymnasium's AtariPreprocessing(frame_skip=skip, noop_max=0) does at the native 210x160 size
    (without its OpenCV dependency). Sticky actions stay the inner env's, drawn per frame."""

    def __init__(self, env: gym.Env, skip: int = 4):
        super().__init__(env)
        if env.unwrapped._frameskip != 1:
            raise ValueError("MaxPoolFrameSkip needs an env with frameskip=1")
        self.skip = skip

    def step(self, action):
        total, last_two = 0.0, []
        for _ in range(self.skip):
            frame, r, term, trunc, info = self.env.step(action)
            total += float(r)
            last_two = last_two[-1:] + [frame]
            if term or trunc:
                break
        return np.maximum(last_two[0], last_two[-1]), total, term, trunc, info


def make_env(game: str, seed: int) -> gym.Env:
    """ALE/<game>-v5 stepped 4 frames per agent step, the last two max-pooled; sticky actions
    0.25; grayscale 210x160 frames."""
    env = MaxPoolFrameSkip(gym.make(f"ALE/{game}-v5", obs_type="grayscale", frameskip=1), 4)
    env.action_space.seed(seed)
    return env


def env_state(env: gym.Env) -> bytes:
    """make_env's env as bytes: the emulator with its random generator (the sticky actions)."""
    return pickle.dumps(env.unwrapped.ale.cloneState(include_rng=True))


def restore_env(env: gym.Env, state: bytes) -> None:
    """Continue `env` from env_state's bytes, the next step as it would have been."""
    env.reset()  # gymnasium steps an env only after a reset
    env.unwrapped.ale.restoreState(pickle.loads(state))


def memory_bytes() -> int | None:
    """This machine's physical memory in bytes (None where the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def check_memory(nbytes: float, what: str) -> None:
    """A UsageError when `nbytes`, the memory that `what` (flags and values) asks for, exceed
    this machine's."""
    total = memory_bytes()
    if total is not None and nbytes > total:
        raise UsageError(f"{what} would need about {nbytes / 2**30:.3g} GiB of memory, more than "
                         f"this machine's {total / 2**30:.3g} GiB; choose a smaller value")


def check_threads(threads: int) -> None:
    """A UsageError unless --threads is 0 (every core, as in meirl_mujoco.py) up to this
    machine's core count: more threads than cores only contend for them."""
    cores = os.cpu_count() or 1
    if not 0 <= threads <= cores:
        raise UsageError(f"--threads must be in [0, {cores}] on this machine of {cores} CPU cores "
                         f"(0: every core), got {threads}")


def set_threads(threads: int) -> None:
    """torch's CPU threads: --threads, every core for 0."""
    torch.set_num_threads(threads or os.cpu_count() or 1)


def preprocess(frame: np.ndarray) -> np.ndarray:
    """210x160 grayscale -> 64x64 uint8 by area interpolation (Dreamer's cv2.INTER_AREA)."""
    x = torch.as_tensor(frame, dtype=torch.float32)[None, None]
    x = F.interpolate(x, size=(64, 64), mode="area")
    return x[0, 0].round().clamp(0, 255).to(torch.uint8).numpy()


# ---------------------------------------------------------------- demonstration files
class Demo(NamedTuple):
    """One expert game: frames (T+1, 64, 64), actions (T,), whether it ended in game over."""
    frames: np.ndarray
    actions: np.ndarray
    terminated: bool
    score: float


def demo_dir_of(demo_dir: str | None, game: str) -> Path:
    """The demonstrations' folder: --demo-dir, or the shipped expert's games of `game`."""
    return Path(demo_dir) if demo_dir else ROOT / "experts" / "atari" / f"{game}-v5"


def demo_files(demo_dir: Path, num: int) -> list[Path]:
    """The first `num` traj_*.npz files of demo_dir; too few is a UsageError."""
    files = sorted(demo_dir.glob("traj_*.npz"))
    if not files:
        raise UsageError(f"no traj_*.npz demonstrations in {demo_dir}")
    if len(files) < num:
        raise UsageError(f"{demo_dir} holds {len(files)} demonstrations, "
                         f"--num-expert-trajs asks for {num}")
    return files[:num]


def read_demos(files: list[Path], game: str, n_actions: int) -> list[Demo]:
    """A Demo of each atari_expert.py file; a damaged file, another game or pipeline, or frames
    or actions of the wrong shape are a UsageError."""
    trajs = []
    for f in files:
        try:
            with np.load(f) as d:
                frames, actions, demo_game = d["frames"], d["actions"], str(d["game"])
                terminated, score = bool(d["terminated"]), float(d["rewards"].sum())
                demo_actions = int(d["n_actions"])
                pipeline = str(d["obs_pipeline"]) if "obs_pipeline" in d.files else None
        except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
            raise UsageError(f"{f} is not a readable demonstration file "
                             f"({type(e).__name__}: {e})") from None
        if pipeline != OBS_PIPELINE:
            raise UsageError(f"{f} was recorded through another observation pipeline "
                             f"({pipeline!r}); re-record it with atari_expert.py --record-only")
        if demo_game != game:
            raise UsageError(f"{f} holds {demo_game} demonstrations, not {game}")
        if demo_actions != n_actions:
            raise UsageError(f"{f} has {demo_actions} actions, ALE/{game}-v5 has {n_actions}")
        if frames.dtype != np.uint8 or frames.ndim != 3 or frames.shape[1:] != (64, 64):
            raise UsageError(f"{f}: frames must be uint8 (T+1, 64, 64), "
                             f"got {frames.dtype} {frames.shape}")
        if actions.ndim != 1 or len(frames) != len(actions) + 1 or len(actions) < 1:
            raise UsageError(f"{f}: need len(frames) == len(actions) + 1, "
                             f"got {len(frames)} and {len(actions)}")
        if actions.min() < 0 or actions.max() >= n_actions:
            raise UsageError(f"{f}: actions outside 0..{n_actions - 1}")
        trajs.append(Demo(frames, actions, terminated, score))
    return trajs
