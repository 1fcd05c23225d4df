"""Stochastic MuJoCo, shipped SAC experts and expert demonstrations.

This module is the one place that defines *which* environment the experts and the IRL learner
see (paper, Section 5 "MuJoCo Experiment Setup": agent-unknown Gaussian noise, mean 0, std 0.5,
added to the interaction steps) and how demonstrations are stored.

Command line:
    python mujoco_demos.py collect  --env-id Hopper-v4 --noise-std 0.5 --num-trajs 10 --seed 0
    python mujoco_demos.py evaluate --env-id Hopper-v4 --noise-std 0.5 --episodes 50

From Python (what meirl_mujoco.py uses):
    demos = get_demonstrations("Hopper-v4", noise_std=0.5, num_trajs=10, seed=0)
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import hashlib
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Literal

import gymnasium as gym
import mujoco
import numpy as np
import torch
import torch.nn as nn

from runfiles import (UsageError, atomic_save, check_writable_dir, done_line, parse_cli,
                      sha256_file)

ROOT = Path(__file__).resolve().parent
EXPERT_DIR = ROOT / "experts"
MANIFEST = EXPERT_DIR / "manifest.json"
DEMO_DIR = ROOT / "demos"
SUPPORTED_ENVS = (
    "InvertedPendulum-v4",
    "InvertedDoublePendulum-v4",
    "Hopper-v4",
    "HalfCheetah-v4",
    "Walker2d-v4",
)
DEMO_FORMAT_VERSION = 1
NoiseMode = Literal["action", "state"]


# bad demonstration files or arguments: one line for the user (the name other modules import)
DemoError = UsageError


# ----------------------------------------------------------------------------------------------
# Stochastic dynamics
# ----------------------------------------------------------------------------------------------
class GaussianDynamicsNoise(gym.Wrapper):
    """Agent-unknown Gaussian noise on every interaction step (paper, Section 5).

    mode="action" (default): the executed action is clip(a + eps, low, high), eps ~ N(0, std^2 I).
        The agent only ever sees the action it chose, so from its point of view the transition
        T(s'|s,a) becomes stochastic. This is the most common reading of "noise added to the
        environmental interaction steps" and keeps the noise scale comparable across tasks,
        because every task but InvertedPendulum has actions in [-1, 1].
    mode="state": the action is executed as chosen, then eps ~ N(0, std^2 I) scaled by the
        simulator timestep is added to the joint velocities (process noise), and the observation
        is recomputed. Offered because the paper's sentence reads as naturally this way.

    The generator is seeded from the seed given to reset(), so a seeded run is reproducible;
    std = 0 returns the wrapped env's transitions unchanged and draws no random numbers. Like
    gymnasium's RecordEpisodeStatistics it counts each episode's return and length, and keeps
    (return, length) of the episodes that ended until pop_finished() takes them (for the logs).
    """

    def __init__(self, env: gym.Env, std: float, mode: NoiseMode = "action"):
        super().__init__(env)
        if not np.isfinite(std) or std < 0:
            raise DemoError(f"noise std must be a finite number >= 0, got {std}")
        if mode not in ("action", "state"):
            raise DemoError(f"noise mode must be 'action' or 'state', got {mode!r}")
        self.std, self.mode = float(std), mode
        self.noise_rng = np.random.default_rng()
        self.last_noise = None
        self.episode_return, self.episode_length = 0.0, 0
        self.finished = collections.deque(maxlen=1000)  # bounded where nobody takes them

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            # an independent stream: the noise must not be correlated with the env's own RNG
            self.noise_rng = np.random.default_rng([seed, 0x5EED])
        self.episode_return, self.episode_length = 0.0, 0
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        out = self.noisy_step(action)
        self.episode_return += float(out[1])
        self.episode_length += 1
        if out[2] or out[3]:
            self.finished.append((self.episode_return, self.episode_length))
            self.episode_return, self.episode_length = 0.0, 0
        return out

    def pop_finished(self) -> list[tuple[float, int]]:
        """(return, length) of each episode that ended since the last call."""
        out = list(self.finished)
        self.finished.clear()
        return out

    def noisy_step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if self.std == 0.0:
            return self.env.step(action)
        if self.mode == "action":
            self.last_noise = self.noise_rng.normal(0.0, self.std, size=action.shape)
            low, high = self.action_space.low, self.action_space.high
            return self.env.step(np.clip(action + self.last_noise, low, high))
        obs, reward, terminated, truncated, info = self.env.step(action)
        sim = self.env.unwrapped
        self.last_noise = self.noise_rng.normal(0.0, self.std, size=sim.data.qvel.shape)
        sim.set_state(sim.data.qpos.copy(), sim.data.qvel + self.last_noise * sim.dt)
        return sim._get_obs(), reward, terminated, truncated, info


def check_env_id(env_id: str) -> None:
    if env_id not in SUPPORTED_ENVS:
        raise DemoError(f"unknown env id {env_id!r}; supported: {', '.join(SUPPORTED_ENVS)}")


def make_env(env_id: str, noise_std: float = 0.5, noise_mode: NoiseMode = "action") -> gym.Env:
    """The paper's stochastic task: gymnasium's v4 env (TimeLimit 1000) plus dynamics noise."""
    check_env_id(env_id)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # v4 deprecation warning: the paper uses v4 on purpose
        env = gym.make(env_id)
    return GaussianDynamicsNoise(env, noise_std, noise_mode)


# ----------------------------------------------------------------------------------------------
# The episode in progress, saved so that a resumed run continues it exactly
# ----------------------------------------------------------------------------------------------
MJ_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def env_state(env) -> dict:
    """MuJoCo integration state, time-limit counter, the episode's counts and every RNG of the
    noisy env."""
    sim = env.unwrapped
    mj = np.empty(mujoco.mj_stateSize(sim.model, MJ_STATE))
    mujoco.mj_getState(sim.model, sim.data, mj, MJ_STATE)
    return {"mujoco": mj, "elapsed_steps": env.env._elapsed_steps,
            "episode": (env.episode_return, env.episode_length),
            "noise_rng": copy.deepcopy(env.noise_rng.bit_generator.state),
            "env_rng": copy.deepcopy(sim.np_random.bit_generator.state),
            "action_space_rng": copy.deepcopy(env.action_space.np_random.bit_generator.state)}


def set_env_state(env, s: dict) -> None:
    """Restore what env_state saved."""
    sim = env.unwrapped
    mujoco.mj_setState(sim.model, sim.data, s["mujoco"], MJ_STATE)
    env.env._elapsed_steps = s["elapsed_steps"]
    env.episode_return, env.episode_length = s["episode"]
    env.noise_rng.bit_generator.state = s["noise_rng"]
    sim.np_random.bit_generator.state = s["env_rng"]
    env.action_space.np_random.bit_generator.state = s["action_space_rng"]


# ----------------------------------------------------------------------------------------------
# Expert actor (the architecture sac_expert.py trains and ships)
# ----------------------------------------------------------------------------------------------
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


class Actor(nn.Module):
    """CleanRL's SAC actor: tanh-squashed Gaussian, rescaled to the action bounds."""

    def __init__(self, obs_dim: int, act_dim: int, low, high, hidden: int = 256):
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, hidden
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )
        self.mean = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high,
                                                                               dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)

    def forward(self, obs):
        h = self.net(obs)
        log_std = torch.tanh(self.log_std(h))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return self.mean(h), log_std

    def sample(self, obs, eps):
        """Squashed-Gaussian action from standard-normal draws `eps` [batch, act_dim], its log-prob,
        and the deterministic action. The arithmetic is torch.distributions.Normal's rsample and
        log_prob, term by term, without its argument validation."""
        mean, log_std = self(obs)
        std = log_std.exp()
        x = mean + eps * std
        y = torch.tanh(x)
        action = y * self.action_scale + self.action_bias
        normal_log_prob = -((x - mean) ** 2) / (2 * std**2) - std.log() - LOG_SQRT_2PI
        log_prob = normal_log_prob - torch.log(self.action_scale * (1 - y.pow(2)) + 1e-6)
        return action, log_prob.sum(1, keepdim=True), torch.tanh(
            mean) * self.action_scale + self.action_bias

    def get_action(self, obs):
        """sample() with fresh draws from torch's global generator."""
        return self.sample(obs, torch.empty(obs.shape[0], self.act_dim).normal_())

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action (the tanh of the mean), the one used for evaluation and demos."""
        o = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
        mean, _ = self(o)
        return (torch.tanh(mean) * self.action_scale + self.action_bias)[0].numpy()


def expert_filename(env_id: str, noise_std: float) -> str:
    return f"{env_id}__std{noise_std:g}.pt"


def save_actor(actor: Actor, path: Path, meta: dict) -> None:
    blob = {
        "state_dict": actor.state_dict(),
        "obs_dim": actor.obs_dim,
        "act_dim": actor.act_dim,
        "hidden": actor.hidden,
        "meta": json.dumps(meta),
    }
    atomic_save(blob, path, checkpoint=False)


def load_actor(path: Path) -> tuple[Actor, dict]:
    """An actor written by save_actor; DemoError for a missing, truncated or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise DemoError(f"expert weights not found: {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        actor = Actor(blob["obs_dim"], blob["act_dim"], np.zeros(blob["act_dim"]),
                      np.ones(blob["act_dim"]), blob["hidden"])
        actor.load_state_dict(blob["state_dict"])
        meta = json.loads(blob["meta"])
    except Exception as e:  # truncated zip, an .npz, a foreign checkpoint: all end here
        raise DemoError(f"{path} is not a readable expert file written by sac_expert.py "
                        f"({type(e).__name__})") from None
    actor.eval()
    return actor, meta


def check_actor_fits(actor: Actor, meta: dict, env: gym.Env, env_id: str, name: str) -> None:
    """Refuse an expert trained on another task: by its recorded env id, else by its dimensions."""
    if meta.get("env_id") not in (None, env_id):
        raise DemoError(f"expert {name} was trained on {meta['env_id']}, not {env_id}")
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    if (actor.obs_dim, actor.act_dim) != (obs_dim, act_dim):
        raise DemoError(f"expert {name} has obs/act dims {actor.obs_dim}/{actor.act_dim}, "
                        f"{env_id} has {obs_dim}/{act_dim}")


def read_manifest() -> dict:
    return json.loads(MANIFEST.read_text()) if MANIFEST.is_file() else {}


def update_manifest(key: str, entry: dict) -> None:
    import fcntl

    MANIFEST.parent.mkdir(parents=True, exist_ok=True)
    with open(MANIFEST.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        manifest = read_manifest()
        manifest[key] = entry
        tmp = MANIFEST.with_suffix(".tmp")
        tmp.write_text(json.dumps(dict(sorted(manifest.items())), indent=2) + "\n")
        os.replace(tmp, MANIFEST)


def shipped_expert(env_id: str, noise_std: float) -> Path:
    check_env_id(env_id)
    path = EXPERT_DIR / expert_filename(env_id, noise_std)
    if not path.is_file():
        have = sorted(read_manifest())
        raise DemoError(
            f"no shipped expert for {env_id} with noise std {noise_std:g} (shipped: "
            f"{', '.join(have) or 'none'}); train one with: python sac_expert.py --env-id {env_id} "
            f"--noise-std {noise_std:g}"
        )
    return path


def load_expert(env_id, noise_std, n, demo_path=None, noise_mode="action", demo_seed=0,
                device=None):
    """D_exp: the first n episodes of the demonstrations, as tensors on `device` (and their start
    rows, mean return and the sha256 of what the run imitates, which a resume must match)."""
    demos = get_demonstrations(env_id, noise_std, n, demo_seed, noise_mode, demo_path)
    starts = demos["episode_starts"]
    if len(starts) < n:
        raise UsageError(f"demonstrations hold {len(starts)} trajectories, --num-expert-trajs asks "
                         f"for {n}")
    end = starts[n] if len(starts) > n else len(demos["observations"])
    out = {k: torch.as_tensor(demos[key][:end], dtype=torch.float32) for k, key in
           (("obs", "observations"), ("actions", "actions"), ("next_obs", "next_observations"))}
    out["terminated"] = torch.as_tensor(demos["terminated"][:end], dtype=torch.bool).view(-1, 1)
    out["episode_starts"] = np.asarray(starts[:n])
    out["return_mean"] = float(np.mean(demos["episode_returns"][:n]))
    out["sha256"] = demo_digest(out)
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in out.items()}


def demo_digest(expert: dict) -> str:
    """sha256 of D_exp's transitions and episode starts: the data a run learns from, whatever file
    or cache it was read from."""
    h = hashlib.sha256()
    for k in ("obs", "actions", "next_obs", "terminated", "episode_starts"):
        v = expert[k].numpy() if torch.is_tensor(expert[k]) else np.asarray(expert[k])
        h.update(f"{k}{v.dtype}{v.shape}".encode())
        h.update(np.ascontiguousarray(v).tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
# The tasks' termination rules, and evaluation episodes of any policy
# ----------------------------------------------------------------------------------------------
def terminal_fn(env_id: str):
    """The v4 envs' termination rules written on observations (gymnasium source), so synthetic
    transitions and E_T[phi(s')] know when a predicted s' is terminal (MBPO does the same)."""

    def inverted_pendulum(o):
        return ~torch.isfinite(o).all(-1) | (o[..., 1].abs() > 0.2)

    def inverted_double_pendulum(o):
        # tip height y = 0.6 cos(q1) + 0.6 cos(q1 + q2); obs holds sin q1, sin q2, cos q1, cos q2
        s1, s2, c1, c2 = o[..., 1], o[..., 2], o[..., 3], o[..., 4]
        return ~torch.isfinite(o).all(-1) | (0.6 * c1 + 0.6 * (c1 * c2 - s1 * s2) <= 1.0)

    def hopper(o):
        healthy = (o[..., 1:].abs() < 100).all(-1) & (o[..., 0] > 0.7) & (o[..., 1].abs() < 0.2)
        return ~torch.isfinite(o).all(-1) | ~healthy

    def walker(o):
        healthy = (o[..., 0] > 0.8) & (o[..., 0] < 2.0) & (o[..., 1] > -1.0) & (o[..., 1] < 1.0)
        return ~torch.isfinite(o).all(-1) | ~healthy

    def never(o):
        return ~torch.isfinite(o).all(-1)

    return {"InvertedPendulum-v4": inverted_pendulum, "Hopper-v4": hopper, "Walker2d-v4": walker,
            "InvertedDoublePendulum-v4": inverted_double_pendulum, "HalfCheetah-v4": never}[env_id]


def training_episode_seed(seed: int, episode: int) -> int:
    """Env seed of training episode `episode`: a 64-bit hash above 2**64, so that no run seed's
    stream meets another's, the demonstrations' (0, 1, ...) or evaluation's (EVAL_SEED_BASE + i)."""
    state = np.random.SeedSequence([seed, episode, 0x7EA1]).generate_state(1, np.uint64)[0]
    return (1 << 64) + int(state)


def policy_episodes(env, act, episodes: int, seed_base: int) -> list[dict]:
    """Episodes of the policy act(obs) -> action on env, on seeds seed_base + i: per episode,
    arrays obs, act, next_obs, term, rew, its return and x_distance, how far the root joint moved
    along x (qpos[0], which the locomotion tasks' observations leave out)."""
    out = []
    for i in range(episodes):
        o, _ = env.reset(seed=seed_base + i)
        x0 = float(env.unwrapped.data.qpos[0])
        ep, done, ret = {k: [] for k in ("obs", "act", "next_obs", "term", "rew")}, False, 0.0
        while not done:
            a = act(o)
            o2, r, term, trunc, _ = env.step(a)
            for k, v in zip(ep, (o, a, o2, term, r)):
                ep[k].append(v)
            ret += r
            o, done = o2, term or trunc
        out.append({**{k: np.asarray(v) for k, v in ep.items()}, "return": ret,
                    "x_distance": float(env.unwrapped.data.qpos[0]) - x0})
    return out


def mean_length(episodes: list[dict]) -> float:
    """The mean number of steps of policy_episodes' episodes."""
    return float(np.mean([len(e["rew"]) for e in episodes]))


def final_episodes(env, act, run_dir: Path, total_timesteps: int, episodes: int,
                   seed_base: int) -> float:
    """The final policy on `episodes` fresh episodes, written to run_dir/final.json once per budget
    (a resumed finished run keeps it); their mean return, nan with 0 episodes."""
    path = Path(run_dir) / "final.json"
    done = json.loads(path.read_text()) if path.exists() else {}
    if done.get("step") == total_timesteps:
        return done["return_mean"]
    if episodes == 0:
        return float("nan")
    rets = [e["return"] for e in policy_episodes(env, act, episodes, seed_base)]
    out = {"step": total_timesteps, "episodes": len(rets), "seeds_from": seed_base,
           "return_mean": float(np.mean(rets)), "return_std": float(np.std(rets)),
           "returns": [float(r) for r in rets]}
    path.write_text(json.dumps(out, indent=1) + "\n")
    return out["return_mean"]


def finish_run(env, eval_env, act, run_dir: Path, args, state, timer, seed_base: int) -> dict:
    """A learner's end: the final policy on fresh episodes (final_episodes, seeds from seed_base),
    both envs closed, and the run's summary returned and printed as its last line."""
    final = final_episodes(eval_env, act, run_dir, args.total_timesteps, args.final_eval_episodes,
                           seed_base)
    env.close()
    eval_env.close()
    out = {"run_dir": str(run_dir), "best_return": state.best_return, "final_return": final,
           **timer.summary(args.total_timesteps), "last_return": state.last["return"]}
    print(done_line(out, -(-args.total_timesteps // args.eval_every), args.final_eval_episodes,
                    time.time() - timer.wall0))
    return out


# ----------------------------------------------------------------------------------------------
# Rollouts, evaluation and collection
# ----------------------------------------------------------------------------------------------
def rollout(actor: Actor, env: gym.Env, seed: int) -> dict:
    """One episode with the deterministic expert action; the env's noise stays hidden from it."""
    obs, _ = env.reset(seed=seed)
    traj = {k: [] for k in ("observations", "actions", "next_observations", "rewards", "terminated",
                            "truncated")}
    done = False
    while not done:
        action = actor.act(obs)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for k, v in zip(traj, (obs, action, next_obs, reward, terminated, truncated)):
            traj[k].append(v)
        obs, done = next_obs, terminated or truncated
    return {k: np.asarray(v) for k, v in traj.items()}


def evaluate_actor(actor: Actor, env_id: str, noise_std: float, episodes: int, seed: int,
                   noise_mode: NoiseMode = "action") -> np.ndarray:
    check_episodes(episodes, seed)
    env = make_env(env_id, noise_std, noise_mode)
    returns = [float(rollout(actor, env, seed + i)["rewards"].sum()) for i in range(episodes)]
    env.close()
    return np.asarray(returns)


def check_episodes(episodes: int, seed: int, what: str = "episodes") -> None:
    if episodes < 1:
        raise DemoError(f"--{what} must be >= 1, got {episodes}")
    if seed < 0 or seed + episodes > 2**32:
        raise DemoError(f"--seed must be in [0, 2^32 - {what}], got {seed}")


def demo_path(env_id: str, noise_std: float, num_trajs: int, seed: int,
              noise_mode: NoiseMode = "action") -> Path:
    mode = "" if noise_mode == "action" else f"__{noise_mode}"
    return DEMO_DIR / f"{env_id}__std{noise_std:g}{mode}__n{num_trajs}__seed{seed}.npz"


def package_versions() -> dict:
    import mujoco

    return {"numpy": np.__version__, "torch": torch.__version__, "gymnasium": gym.__version__,
            "mujoco": mujoco.__version__, "python": sys.version.split()[0]}


def collect_demos(env_id: str, noise_std: float, num_trajs: int, seed: int,
                  expert: Path | None = None, out: Path | None = None,
                  noise_mode: NoiseMode = "action", progress: bool = True) -> Path:
    """Roll out the expert for num_trajs episodes (seeds seed, seed+1, ...) into one .npz file.

    Format (all arrays concatenated over episodes, N transitions in total):
      observations, next_observations [N, obs_dim] float32; actions [N, act_dim] float32 (the action
      the expert chose; the dynamics noise is not recorded because the learner must not see it);
      rewards [N] float32 (true env reward, for evaluation only); terminated, truncated [N] bool;
      episode_starts [num_trajs] int64 (index of each episode's first transition);
      episode_returns [num_trajs] float64; meta: a JSON string (env id, noise, expert, seed,
      versions).
    """
    check_env_id(env_id)
    if not 1 <= num_trajs <= 100_000:
        raise DemoError(f"--num-trajs must be between 1 and 100000, got {num_trajs}")
    check_episodes(num_trajs, seed, "num-trajs")
    expert = Path(expert) if expert is not None else shipped_expert(env_id, noise_std)
    actor, expert_meta = load_actor(expert)
    env = make_env(env_id, noise_std, noise_mode)
    check_actor_fits(actor, expert_meta, env, env_id, expert.name)
    from tqdm import tqdm

    trajs = [rollout(actor, env, seed + i)
             for i in tqdm(range(num_trajs), desc=f"collect {env_id}", disable=not progress)]
    env.close()
    lengths = np.array([len(t["rewards"]) for t in trajs])
    data = {k: np.concatenate([t[k] for t in trajs]) for k in trajs[0]}
    for k in ("observations", "actions", "next_observations", "rewards"):
        data[k] = data[k].astype(np.float32)
    data["episode_starts"] = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    data["episode_returns"] = np.array([t["rewards"].sum(dtype=np.float64) for t in trajs])
    meta = {
        "format_version": DEMO_FORMAT_VERSION, "env_id": env_id, "noise_std": float(noise_std),
        "noise_mode": noise_mode, "num_trajs": num_trajs, "seed": seed, "expert_file": expert.name,
        "expert_sha256": sha256_file(expert),
        "expert_return_mean": float(data["episode_returns"].mean()),
        "expert_return_std": float(data["episode_returns"].std()),
        "expert_manifest_return": expert_meta.get("eval_return_mean"),
        "versions": package_versions(),
    }
    data["meta"] = np.array(json.dumps(meta))
    out = Path(out) if out is not None else demo_path(env_id, noise_std, num_trajs, seed,
                                                      noise_mode)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=out.name + ".", suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        np.savez_compressed(f, **data)
    os.replace(tmp, out)
    return out


REQUIRED = {"observations": 2, "actions": 2, "next_observations": 2, "rewards": 1, "terminated": 1,
            "truncated": 1, "episode_starts": 1, "episode_returns": 1}


def check_episodes_of(name: str, data: dict, meta, n: int) -> None:
    """The episode structure a demonstration file claims: starts that begin at row 0 and rise
    within the file, finite returns (one per episode), and a metadata record that is a dict."""
    if not isinstance(meta, dict):
        raise DemoError(f"{name}: its meta record is a {type(meta).__name__}, not a dict")
    starts, returns = data["episode_starts"], data["episode_returns"]
    if len(starts) == 0 or starts[0] != 0 or np.any(np.diff(starts) <= 0) or starts[-1] >= n:
        raise DemoError(f"{name}: episode_starts must rise from 0 within its {n} rows")
    if len(returns) != len(starts) or not np.all(np.isfinite(returns)):
        raise DemoError(f"{name}: episode_returns must be one finite number per episode")


def load_demos(path, env_id: str | None = None, noise_std: float | None = None,
               obs_dim: int | None = None, act_dim: int | None = None) -> dict:
    """Load a demonstration file and check it against what the caller expects; one-line
    DemoError."""
    path = Path(path)
    if not path.is_file():
        raise DemoError(f"demonstration file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
        meta = json.loads(str(data.pop("meta")))
    except Exception as e:  # zip/npz/json corruption all end here
        raise DemoError(
            f"{path.name} is not a readable demonstration file ({type(e).__name__})") from None
    missing = sorted(set(REQUIRED) - set(data))
    if missing:
        raise DemoError(f"{path.name} lacks arrays: {', '.join(missing)}")
    for k, nd in REQUIRED.items():
        if data[k].ndim != nd:
            raise DemoError(f"{path.name}: {k} has {data[k].ndim} dims, expected {nd}")
    n = len(data["observations"])
    for k in ("actions", "next_observations", "rewards", "terminated", "truncated"):
        if len(data[k]) != n:
            raise DemoError(f"{path.name}: {k} has {len(data[k])} rows, observations has {n}")
    if data["observations"].shape != data["next_observations"].shape:
        raise DemoError(f"{path.name}: observations and next_observations differ in shape")
    for k in ("observations", "actions", "next_observations", "rewards"):
        if not np.issubdtype(data[k].dtype, np.floating):
            raise DemoError(f"{path.name}: {k} has dtype {data[k].dtype}, expected float")
        if not np.all(np.isfinite(data[k])):
            raise DemoError(f"{path.name}: {k} contains NaN or inf")
    check_episodes_of(path.name, data, meta, n)
    if env_id is not None and meta.get("env_id") != env_id:
        raise DemoError(f"{path.name} holds demonstrations for {meta.get('env_id')}, not {env_id}")
    if noise_std is not None and not np.isclose(meta.get("noise_std", -1), noise_std):
        raise DemoError(f"{path.name} was recorded with noise std {meta.get('noise_std')}, not "
                        f"{noise_std:g}")
    if obs_dim is not None and data["observations"].shape[1] != obs_dim:
        raise DemoError(f"{path.name}: observation dim {data['observations'].shape[1]}, env has "
                        f"{obs_dim}")
    if act_dim is not None and data["actions"].shape[1] != act_dim:
        raise DemoError(f"{path.name}: action dim {data['actions'].shape[1]}, env has {act_dim}")
    data["meta"] = meta
    return data


def cache_key(expert: Path, env_id: str, noise_std: float, noise_mode: str, num_trajs: int,
              seed: int) -> dict:
    """What a cached demonstration file must have been collected with to be reused."""
    return {"expert_sha256": sha256_file(expert), "env_id": env_id, "noise_std": float(noise_std),
            "noise_mode": noise_mode, "num_trajs": num_trajs, "seed": seed,
            "format_version": DEMO_FORMAT_VERSION}


def stale_reason(meta: dict, key: dict) -> str | None:
    """Why a cached file's meta does not match `key` (None if it matches)."""
    for k, want in key.items():
        if meta.get(k) != want:
            if k == "expert_sha256":
                return ("it was collected from another version of "
                        f"experts/{meta.get('expert_file', '?')}")
            return f"it was collected with {k} {meta.get(k)!r}, not {want!r}"
    return None


def get_demonstrations(env_id: str, noise_std: float = 0.5, num_trajs: int = 10, seed: int = 0,
                       noise_mode: NoiseMode = "action", path: str | None = None) -> dict:
    """Demonstrations for a run: a user file if given, else the cached or freshly collected rollouts
    of the shipped expert for (env_id, noise_std). The cache under demos/ is keyed by the expert
    file's sha256 and the collection settings; a stale or unreadable cache is rebuilt, with one line
    on stderr. A user file that records a shipped expert since replaced is refused."""
    check_env_id(env_id)
    env = make_env(env_id, noise_std, noise_mode)
    dims = dict(obs_dim=env.observation_space.shape[0], act_dim=env.action_space.shape[0])
    env.close()
    if path is not None:
        data = load_demos(path, env_id, noise_std, **dims)
        shipped = EXPERT_DIR / expert_filename(env_id, noise_std)
        recorded = data["meta"].get("expert_sha256")
        if recorded and data["meta"].get("expert_file") == shipped.name and shipped.is_file() \
                and recorded != sha256_file(shipped):
            raise DemoError(f"{path} was collected from an earlier experts/{shipped.name}; "
                            f"recollect it with python mujoco_demos.py collect --env-id {env_id} "
                            f"--noise-std {noise_std:g} --out {path} --force")
        return data
    expert = shipped_expert(env_id, noise_std)
    key = cache_key(expert, env_id, noise_std, noise_mode, num_trajs, seed)
    cached = demo_path(env_id, noise_std, num_trajs, seed, noise_mode)
    if cached.is_file():
        try:
            data = load_demos(cached, env_id, noise_std, **dims)
            reason = stale_reason(data["meta"], key)
        except DemoError as e:
            reason = f"it is unusable ({e})"
        if reason is None:
            return data
        print(f"warning: rebuilding {cached}: {reason}", file=sys.stderr)
    collect_demos(env_id, noise_std, num_trajs, seed, expert=expert, out=cached,
                  noise_mode=noise_mode)
    return load_demos(cached, env_id, noise_std, **dims)


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Collect:
    """Roll out an expert into an .npz demonstration file."""

    env_id: str = "Hopper-v4"
    """one of the five MuJoCo v4 tasks"""
    noise_std: float = 0.5
    """std of the agent-unknown dynamics noise (0 = deterministic)"""
    noise_mode: NoiseMode = "action"
    """where the noise enters: the executed action (default) or the joint velocities"""
    num_trajs: int = 10
    """number of expert trajectories"""
    seed: int = 0
    """seed of the first episode (episode i uses seed + i)"""
    expert: str | None = None
    """expert weights (default: the shipped expert for env and noise)"""
    out: str | None = None
    """output file (default: demos/<env>__std<s>__n<N>__seed<seed>.npz)"""
    force: bool = False
    """replace an existing output file"""


@dataclasses.dataclass
class Evaluate:
    """Evaluate an expert's deterministic policy."""

    env_id: str = "Hopper-v4"
    """one of the five MuJoCo v4 tasks"""
    noise_std: float = 0.5
    """std of the dynamics noise (0 = deterministic)"""
    noise_mode: NoiseMode = "action"
    """where the noise enters: the executed action (default) or the joint velocities"""
    episodes: int = 50
    """number of evaluation episodes"""
    seed: int = 100_000
    """seed of the first episode"""
    expert: str | None = None
    """expert weights (default: the shipped expert for env and noise)"""


def check_output_file(out: Path, force: bool) -> None:
    """Refuse an output that exists (unless force), is a directory, or lies where nothing can be
    written."""
    if out.is_dir():
        raise DemoError(f"--out {out} is a directory; give a file name")
    if out.exists() and not force:
        raise DemoError(f"--out {out} exists; pass --force to replace it or choose another --out")
    if out.parent.exists() and not out.parent.is_dir():
        raise DemoError(f"--out {out} lies under {out.parent}, which is a file; choose another "
                        "--out")
    check_writable_dir(out.parent, "--out folder")


def main(argv=None) -> int:
    try:
        cmd = parse_cli(None, argv, {"collect": Collect, "evaluate": Evaluate})
        if isinstance(cmd, Collect):
            out = Path(cmd.out) if cmd.out else demo_path(cmd.env_id, cmd.noise_std, cmd.num_trajs,
                                                          cmd.seed, cmd.noise_mode)
            check_output_file(out, cmd.force)
            out = collect_demos(cmd.env_id, cmd.noise_std, cmd.num_trajs, cmd.seed,
                                Path(cmd.expert) if cmd.expert else None, out, cmd.noise_mode)
            meta = load_demos(out)["meta"]
            print(f"wrote {out} ({cmd.num_trajs} trajectories, return "
                  f"{meta['expert_return_mean']:.1f} +- {meta['expert_return_std']:.1f})")
        else:
            check_env_id(cmd.env_id)
            check_episodes(cmd.episodes, cmd.seed)
            expert = Path(cmd.expert) if cmd.expert else shipped_expert(cmd.env_id, cmd.noise_std)
            actor, meta = load_actor(expert)
            env = make_env(cmd.env_id, cmd.noise_std)
            check_actor_fits(actor, meta, env, cmd.env_id, expert.name)
            env.close()
            r = evaluate_actor(actor, cmd.env_id, cmd.noise_std, cmd.episodes, cmd.seed,
                               cmd.noise_mode)
            print(f"{cmd.env_id} noise {cmd.noise_std:g} ({cmd.noise_mode}): return {r.mean():.1f} "
                  f"+- {r.std():.1f} over {len(r)} episodes")
    except DemoError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
