"""Model-Enhanced IRL on sticky-action Atari with a Dreamer-v2 RSSM (paper Sec. 5 "Stochastic Atari
Task", Supplementary "Atari Experiment Details", RSSM hyper-parameter table). CleanRL-style, one file.

    python meirl_atari.py --game SpaceInvaders --preset small
    python meirl_atari.py --game SpaceInvaders --preset small --method cnn-airl
    python meirl_atari.py --game BattleZone --preset paper            # table sizes; for GPUs
    python meirl_atari.py --game SpaceInvaders --preset small --resume

Method (--method meirl). A Dreamer-v2 RSSM (LayerNorm GRU with update-gate bias -1, 32x32
straight-through categorical latents, KL balancing 0.8, Dreamer-v2's Atari free nats 0 and KL
scale 0.1, so the prior is trained on every update) is trained on real sequences (agent replay
and expert demos). Its filtered posterior state s_t = (h_t, z_t) is the state of the IRL problem. The transition-aware shaped reward
(paper Eq. "reward shaping", Def. of f_theta) is computed in latent space,

    f(s_t, a_t) = R_theta(s_t, a_t) + gamma (1 - d) E_{z' ~ prior(h')}[phi_theta(h', z')] - phi_theta(s_t),
    h' = GRU(h_t, z_t, a_t),

i.e. the expectation over the next state is taken under the RSSM prior (the learned transition
model), never the single observed next frame. D = exp(f) / (exp(f) + pi(a|s)) (paper Eq.
"discriminator"), trained by cross-entropy (expert = 1, policy = 0); the paper's policy reward is
log D - log(1 - D) = f - log pi(a|s). SAC adds the entropy -alpha log pi itself, so ME-IRL gives SAC
f alone (--policy-reward f) and counts the entropy once; CNN-AIRL keeps f at temperature alpha + 1.

Policy optimisation: discrete SAC (Christodoulou 2019, CleanRL `sac_atari.py`) on the detached
latent features, with the expectation over actions taken exactly (categorical actor). Why: the
paper's method is an off-policy SAC learner fed from a replay buffer; discrete SAC keeps that
structure (same losses, exact sums over the |A| actions instead of reparameterisation), while
Dreamer-style actor-critic in imagination would change the learner as well as the reward.

Baseline (--method cnn-airl, Tucker et al. 2018 / Fu et al. 2018): no world model; a CNN
discriminator on 4 stacked frames with f = g(s, a) + gamma (1 - d) h(s') - h(s) using the observed
next frame stack s', and discrete SAC with CNN encoders on the same stacks.

Design choices where the paper is silent (see docs/meirl_atari.md): each agent step repeats the
action 4 frames and observes the max of the last two (objects drawn on alternate frames stay
visible), grayscale, area-resized to 64x64; the policy is evaluated both sampled and greedy on the
same episodes; at a termination d = 1 drops the potential of the
absorbing next state (as AIRL implementations do); E_prior is a Monte-Carlo mean over
--num-prior-samples latent samples; no synthetic model rollouts feed the policy (the model enters
only through E_prior[phi]); one world-model, one discriminator and one SAC update every
--train-every env steps.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import random
import sys
import time
import zipfile
import zlib
from pathlib import Path
from typing import Literal, NamedTuple, get_args

import ale_py
import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

from runfiles import (UsageError, atomic_save, check_resume_args, check_seed, check_writable_dir, flag_names,
                      load_checkpoint, previous_path, remove_stale_tmp, run_cli, run_info, truncate_csv)

gym.register_envs(ale_py)

Game = Literal["SpaceInvaders", "BattleZone"]
Method = Literal["meirl", "cnn-airl"]
Preset = Literal["paper", "small", "tiny"]
PolicyReward = Literal["soft-logit", "logit", "f"]
DiscNegatives = Literal["policy-actions", "replay"]
RewardNorm = Literal["none", "running"]

# Sizes per preset. "paper" is the RSSM table (Supplementary, "RSSM hyper-parameters for Atari
# experiments") with Dreamer-v2's Atari batch 16 x 50 and the Atari100k budget of 100k agent steps
# (400k frames). "small" keeps the Atari100k budget with networks that run at 50-90 agent steps
# per CPU second (measured, see docs/meirl_atari.md): 20-35 CPU minutes; "tiny" is for tests only.
PRESETS = {
    "paper": dict(cnn_multiplier=48, dense_units=400, recurrent_size=600, hidden_size=600,
                  stochastic_size=32, discrete_size=32, mlp_layers=4, batch_size=16,
                  sequence_length=50, total_timesteps=100_000, learning_starts=5_000, train_every=5,
                  buffer_size=100_000, eval_every=10_000, eval_episodes=10, checkpoint_every=10_000),
    "small": dict(cnn_multiplier=4, dense_units=128, recurrent_size=128, hidden_size=128,
                  stochastic_size=16, discrete_size=16, mlp_layers=2, batch_size=4,
                  sequence_length=16, total_timesteps=100_000, learning_starts=2_000, train_every=16,
                  buffer_size=100_000, eval_every=10_000, eval_episodes=10, checkpoint_every=10_000),
    "tiny": dict(cnn_multiplier=2, dense_units=16, recurrent_size=16, hidden_size=16,
                 stochastic_size=4, discrete_size=4, mlp_layers=1, batch_size=2,
                 sequence_length=6, total_timesteps=48, learning_starts=16, train_every=8,
                 buffer_size=64, eval_every=48, eval_episodes=1, checkpoint_every=24),
}


@dataclasses.dataclass
class Args:
    game: Game = "SpaceInvaders"
    """Atari game, SpaceInvaders or BattleZone"""
    method: Method = "meirl"
    """meirl (RSSM, transition-aware shaping) or cnn-airl (the paper's baseline)"""
    preset: Preset = "small"
    """paper | small | tiny: fills every size/budget field left unset below"""
    seed: int = 0
    """seed of torch, numpy, python and the envs"""
    demo_dir: str | None = None
    """directory of expert traj_*.npz (default experts/atari/<game>-v5)"""
    num_expert_trajs: int = 10
    """expert trajectories to use (the paper uses 10)"""
    run_dir: str | None = None
    """logs and checkpoints (default runs/meirl_atari/<game>__<method>__<preset>__seed<seed>)"""
    resume: bool = False
    """continue from run_dir/checkpoint.pt"""
    threads: int = 1
    """torch CPU threads"""
    device: str = "cpu"
    """torch device (cuda for the paper preset on a GPU)"""
    # ---- sizes and budgets (None = from --preset)
    cnn_multiplier: int | None = None
    """CNN channel multiplier m (channels m, 2m, 4m, 8m; paper 48)"""
    dense_units: int | None = None
    """width of the RSSM input layer and of all MLP heads (paper 400)"""
    recurrent_size: int | None = None
    """GRU state size (paper 600)"""
    hidden_size: int | None = None
    """hidden width of the transition (prior) and representation (posterior) models (paper 600)"""
    stochastic_size: int | None = None
    """number of categorical latents (paper 32)"""
    discrete_size: int | None = None
    """classes per categorical latent (paper 32)"""
    mlp_layers: int | None = None
    """hidden layers of every MLP head (paper 4)"""
    batch_size: int | None = None
    """sequences per batch, for the agent replay and for the demos each (Dreamer-v2: 16)"""
    sequence_length: int | None = None
    """steps per training sequence (Dreamer-v2: 50)"""
    burn_in: int = 0
    """steps filtered before each training sequence to warm the RSSM up; only the world model trains on them"""
    total_timesteps: int | None = None
    """agent steps to run (x4 frames; Atari100k = 100k)"""
    learning_starts: int | None = None
    """uniform random actions before any update"""
    train_every: int | None = None
    """one world-model + discriminator + SAC update every this many agent steps"""
    buffer_size: int | None = None
    """agent replay capacity in steps (circular)"""
    eval_every: int | None = None
    """evaluate the policy every this many agent steps"""
    eval_episodes: int | None = None
    """episodes per evaluation"""
    checkpoint_every: int | None = None
    """atomic full checkpoint every this many agent steps"""
    # ---- fixed hyper-parameters
    kl_balance: float = 0.8
    """KL balancing alpha: weight of KL(sg(post) || prior) (Dreamer-v2; paper table 0.8)"""
    free_nats: float = 0.0
    """free nats of the KL terms (Dreamer-v2 Atari 0; paper table 1.0)"""
    free_nats_per_step: bool = False
    """apply the free nats to each step's KL (DreamerV3's free bits), not to the batch average (Dreamer-v2)"""
    free_nats_prior: bool = True
    """the free nats clip the prior's KL term too (Dreamer-v2, DreamerV3); off: the posterior's only"""
    kl_scale: float = 0.1
    """KL regulariser scale (Dreamer-v2 Atari 0.1; paper table 1.0)"""
    wm_lr: float = 2e-4
    """world-model Adam learning rate (Dreamer-v2 Atari)"""
    wm_grad_clip: float = 100.0
    """world-model gradient norm clip (Dreamer-v2)"""
    disc_lr: float = 3e-4
    """discriminator (R_theta, phi_theta / g, h) learning rate"""
    policy_lr: float = 3e-4
    """actor learning rate"""
    q_lr: float = 3e-4
    """critic learning rate"""
    gamma: float = 0.99
    """discount factor of the shaping and of SAC"""
    tau: float = 0.005
    """critic target smoothing"""
    target_entropy_scale: float = 0.43
    """SAC target entropy as a fraction of log|A| (CleanRL sac_atari: 0.89)"""
    num_prior_samples: int = 8
    """Monte-Carlo samples of z' ~ prior for E_RSSM[phi(z')]"""
    policy_reward: PolicyReward | None = None
    """f, soft-logit (f at temperature alpha + 1) or logit (f - log pi); unset: f for meirl, soft-logit for cnn-airl"""
    reward_norm: RewardNorm = "none"
    """policy reward normalisation: none, or running (minus a running mean, over a running std; imitation's)"""
    disc_negatives: DiscNegatives = "policy-actions"
    """discriminator negatives: replay states with actions of the current pi, or the stored replay actions"""
    wm_updates: int = 1
    """world-model gradient steps per update, each on fresh sequences"""
    disc_updates: int = 1
    """discriminator gradient steps per update on the same batch (both methods)"""
    frame_stack: int = 4
    """stacked frames for the CNN-AIRL baseline"""
    eval_max_steps: int = 27_000
    """cap on an evaluation episode (agent steps; ALE's own cap is 27k)"""


# ---------------------------------------------------------------- small helpers
# the choice fields; a value outside them reaches resolve() only from Python, tyro refuses it on the command line
CHOICES = {"game": Game, "method": Method, "preset": Preset, "policy_reward": PolicyReward,
           "disc_negatives": DiscNegatives, "reward_norm": RewardNorm}


# each method's own policy reward: f counts SAC's entropy once, while CNN-AIRL's larger rewards saturate its
# policy without soft-logit's fixed temperature of 1 (docs/meirl_atari.md, "Does the policy see the game?")
DEFAULT_POLICY_REWARD = {"meirl": "f", "cnn-airl": "soft-logit"}


def resolve(args: Args) -> Args:
    if args.policy_reward is None:
        args = dataclasses.replace(args, policy_reward=DEFAULT_POLICY_REWARD.get(args.method))
    for name, kind in CHOICES.items():
        if getattr(args, name) not in get_args(kind):
            raise UsageError(f"unknown --{name.replace('_', '-')} {getattr(args, name)!r}; "
                             f"choose one of {', '.join(get_args(kind))}")
    filled = {k: (v if getattr(args, k) is None else getattr(args, k)) for k, v in PRESETS[args.preset].items()}
    args = dataclasses.replace(args, **filled)
    check_seed(args.seed)
    if args.sequence_length < 2 or args.batch_size < 1 or args.num_expert_trajs < 1:
        raise UsageError("need --sequence-length >= 2, --batch-size >= 1, --num-expert-trajs >= 1")
    if args.burn_in < 0:
        raise UsageError(f"--burn-in must be >= 0, got {args.burn_in}")
    if not args.sequence_length + args.burn_in <= args.learning_starts <= args.buffer_size:
        raise UsageError("need --sequence-length + --burn-in <= --learning-starts <= --buffer-size")
    if args.total_timesteps < 1 or args.train_every < 1 or args.eval_every < 1 or args.checkpoint_every < 1:
        raise UsageError("--total-timesteps, --train-every, --eval-every, --checkpoint-every must be >= 1")
    if args.wm_updates < 1 or args.disc_updates < 1:
        raise UsageError("--wm-updates and --disc-updates must be >= 1")
    for name in ("eval_episodes", "eval_max_steps", "num_prior_samples", "frame_stack", "threads"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("wm_lr", "disc_lr", "policy_lr", "q_lr", "wm_grad_clip"):
        if not np.isfinite(getattr(args, name)) or getattr(args, name) <= 0:
            raise UsageError(f"--{name.replace('_', '-')} must be a positive number, got {getattr(args, name)}")
    for name, lo, hi in (("gamma", 0.0, 1.0), ("tau", 0.0, 1.0), ("kl_balance", 0.0, 1.0),
                         ("target_entropy_scale", 0.0, 1.0)):
        if not lo <= getattr(args, name) <= hi:
            raise UsageError(f"--{name.replace('_', '-')} must lie in [{lo:g}, {hi:g}], got {getattr(args, name)}")
    if not (args.free_nats >= 0 and args.kl_scale >= 0 and np.isfinite(args.free_nats + args.kl_scale)):
        raise UsageError("--free-nats and --kl-scale must be finite and >= 0")
    return args


EVAL_COLUMNS = ["global_step", "frames", "wall_s", "return_mean", "return_std", "returns", "length_mean", "lengths",
                "greedy_return_mean", "greedy_return_std", "greedy_returns", "greedy_lengths"]
PROGRESS_COLUMNS = ["global_step", "wall_s", "sps", "episode_return", "disc_loss", "q_loss", "actor_loss", "entropy",
                    "alpha", "reward_mean", "wm_loss", "kl", "episode_length", "prior_grad_norm"]
# earlier names of Args fields and of their values, for reading checkpoints saved under them
RENAMED_FIELDS = {"total_steps": "total_timesteps", "num_demos": "num_expert_trajs", "reward_form": "policy_reward"}
RENAMED_VALUES = {"policy_reward": {"log-d": "logit", "soft-log-d": "soft-logit"}}
# fields a resumed run may change: they do not alter what the run computes up to its budget
RESUME_IGNORES = ("resume", "run_dir", "threads", "checkpoint_every")


def stored_args(saved: dict) -> dict:
    """A checkpoint's arguments under the current field names and values."""
    out = {}
    for k, v in saved.items():
        k = RENAMED_FIELDS.get(k, k)
        out[k] = RENAMED_VALUES.get(k, {}).get(v, v)
    return out


def read_run_checkpoint(path: Path, device) -> dict:
    """runfiles.load_checkpoint plus the check that it is a meirl_atari.py run; its args under current names."""
    ck = load_checkpoint(path, map_location=device)
    needed = ("args", "global_step", "buffer", "sac", "disc")
    if not isinstance(ck, dict) or any(k not in ck for k in needed):
        raise UsageError(f"{path} is not a meirl_atari.py checkpoint")
    return dict(ck, args=stored_args(ck["args"]))


def check_resume(ck: dict, args: Args, path: Path) -> None:
    pipeline = ck.get("obs_pipeline", LEGACY_OBS_PIPELINE)
    if pipeline != OBS_PIPELINE:
        raise UsageError(f"{path} was trained through another observation pipeline ({pipeline!r}); start a new --run-dir")
    defaults = {f.name: f.default for f in dataclasses.fields(Args)}
    changed, _ = check_resume_args(ck["args"], dataclasses.asdict(args), ignore=RESUME_IGNORES, defaults=defaults)
    if changed:
        raise UsageError(f"--resume with different {flag_names(changed)} than {path} was written with; only a longer "
                         "--total-timesteps may differ")


def open_log(path: Path, columns: list[str]):
    """Append-mode CSV writer; the header is written when the file is new."""
    new = not path.exists()
    fh = open(path, "a", newline="")
    w = csv.writer(fh)
    if new:
        w.writerow(columns)
    return fh, w


def mlp(inp: int, out: int, width: int, layers: int) -> nn.Sequential:
    mods, d = [], inp
    for _ in range(layers):
        mods += [nn.Linear(d, width), nn.ELU()]
        d = width
    return nn.Sequential(*mods, nn.Linear(d, out))


# ---------------------------------------------------------------- env
# Recorded in every demonstration file and checked when it is loaded: demonstrations seen through
# another pipeline (the earlier one kept only the last of 4 frames, so SpaceInvaders' bolts, drawn
# on odd frames, never appeared) are refused.
OBS_PIPELINE = "ALE v5 frameskip 1, sticky 0.25; repeat 4, max of the last 2 frames; grayscale; area 64x64"
LEGACY_OBS_PIPELINE = "ALE v5 frameskip 4, sticky 0.25; last frame only; grayscale; area 64x64"


class MaxPoolFrameSkip(gym.Wrapper):
    """Repeat each action `skip` frames and return the pixel-wise max of the last two, as gymnasium's
    AtariPreprocessing(frame_skip=skip, noop_max=0) does at the native 210x160 size (without its
    OpenCV dependency). Sticky actions stay the inner env's, drawn per frame."""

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
    """ALE/<game>-v5 stepped 4 frames per agent step, the last two max-pooled; sticky actions 0.25
    (the stochasticity of the task); grayscale 210x160 frames."""
    env = MaxPoolFrameSkip(gym.make(f"ALE/{game}-v5", obs_type="grayscale", frameskip=1), 4)
    env.action_space.seed(seed)
    return env


def preprocess(frame: np.ndarray) -> np.ndarray:
    """210x160 grayscale -> 64x64 uint8 by area interpolation (Dreamer's cv2.INTER_AREA)."""
    x = torch.as_tensor(frame, dtype=torch.float32)[None, None]
    x = F.interpolate(x, size=(64, 64), mode="area")
    return x[0, 0].round().clamp(0, 255).to(torch.uint8).numpy()


# ---------------------------------------------------------------- data
class SequenceBuffer:
    """Flat circular store in Dreamer's layout: row t holds obs_t, the action that led to it,
    is_first_t and is_terminal_t. Transitions are (row t, row t+1) with is_first_{t+1} = 0."""

    def __init__(self, capacity: int):
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.obs = np.zeros((capacity, 64, 64), np.uint8)
        self.prev_action = np.zeros(capacity, np.int64)
        self.is_first = np.zeros(capacity, np.bool_)
        self.is_terminal = np.zeros(capacity, np.bool_)

    def add(self, obs, prev_action, is_first, is_terminal) -> None:
        i = self.pos
        self.obs[i], self.prev_action[i] = obs, prev_action
        self.is_first[i], self.is_terminal[i] = is_first, is_terminal
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def _order(self, idx: np.ndarray) -> np.ndarray:
        """Logical index (0 = oldest row) -> physical row."""
        start = self.pos if self.size == self.capacity else 0
        return (start + idx) % self.capacity

    def sample_sequences(self, batch: int, length: int, rng: np.random.Generator) -> dict:
        """(T, B) arrays of `length` consecutive rows; episode starts inside are marked is_first."""
        starts = rng.integers(0, self.size - length + 1, size=batch)
        rows = self._order(starts[None, :] + np.arange(length)[:, None])
        out = dict(obs=self.obs[rows], prev_action=self.prev_action[rows],
                   is_first=self.is_first[rows].copy(), is_terminal=self.is_terminal[rows])
        out["is_first"][0] = True  # no context before a sequence: start from the initial state
        return out

    def stacked(self, rows: np.ndarray, k: int) -> np.ndarray:
        """(N, k, 64, 64) frame stacks ending at physical `rows`, repeating an episode's first frame."""
        oldest = self._order(np.zeros(1, np.int64))[0]
        cols, cur = [rows], rows.copy()
        for _ in range(k - 1):
            back = (cur - 1) % self.capacity
            cur = np.where(self.is_first[cur] | (cur == oldest), cur, back)
            cols.append(cur)
        return self.obs[np.stack(cols[::-1], axis=1)]

    def sample_transitions(self, batch: int, rng: np.random.Generator) -> np.ndarray:
        """Physical rows t with a valid successor t+1 (same episode)."""
        out = []
        while sum(len(o) for o in out) < batch:
            logical = rng.integers(0, self.size - 1, size=2 * batch)
            rows = self._order(logical)
            nxt = self._order(logical + 1)
            out.append(rows[~self.is_first[nxt]])
        return np.concatenate(out)[:batch]

    def state(self) -> dict:
        return dict(obs=self.obs[: self.size], prev_action=self.prev_action[: self.size],
                    is_first=self.is_first[: self.size], is_terminal=self.is_terminal[: self.size],
                    pos=self.pos, size=self.size)

    def load(self, s: dict) -> None:
        n = s["size"]
        self.obs[:n], self.prev_action[:n] = s["obs"], s["prev_action"]
        self.is_first[:n], self.is_terminal[:n] = s["is_first"], s["is_terminal"]
        self.pos, self.size = s["pos"], n


def load_demos(demo_dir: Path, game: str, n_actions: int, num: int, pipeline: str = OBS_PIPELINE) -> SequenceBuffer:
    """The first `num` expert npz files (atari_expert.py) of demo_dir -> a SequenceBuffer; any mismatch, a
    damaged file, or demonstrations recorded through another observation pipeline than `pipeline` is a
    UsageError."""
    return demo_buffer(read_demos(demo_files(demo_dir, num), game, n_actions, pipeline))


def demo_dir_of(demo_dir: str | None, game: str) -> Path:
    """The demonstrations' folder: --demo-dir, or the shipped expert's games of `game`."""
    return Path(demo_dir) if demo_dir else Path(__file__).resolve().parent / "experts" / "atari" / f"{game}-v5"


def demo_files(demo_dir: Path, num: int) -> list[Path]:
    """The first `num` traj_*.npz files of demo_dir; too few is a UsageError."""
    files = sorted(demo_dir.glob("traj_*.npz"))
    if not files:
        raise UsageError(f"no traj_*.npz demonstrations in {demo_dir}")
    if len(files) < num:
        raise UsageError(f"{demo_dir} holds {len(files)} demonstrations, --num-expert-trajs asks for {num}")
    return files[:num]


class Demo(NamedTuple):
    """One expert game: frames (T+1, 64, 64), actions (T,), whether it ended in game over, its score."""
    frames: np.ndarray
    actions: np.ndarray
    terminated: bool
    score: float


def read_demos(files: list[Path], game: str, n_actions: int, pipeline: str = OBS_PIPELINE) -> list[Demo]:
    """A Demo of each expert npz file, validated as load_demos says."""
    trajs = []
    for f in files:
        try:
            with np.load(f) as d:
                frames, actions, demo_game = d["frames"], d["actions"], str(d["game"])
                terminated, score = bool(d["terminated"]), float(d["rewards"].sum())
                demo_actions = int(d["n_actions"])
                demo_pipeline = str(d["obs_pipeline"]) if "obs_pipeline" in d.files else LEGACY_OBS_PIPELINE
        except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
            raise UsageError(f"{f} is not a readable demonstration file ({type(e).__name__}: {e})") from None
        if demo_pipeline != pipeline:
            raise UsageError(f"{f} was recorded through another observation pipeline ({demo_pipeline!r}, this run "
                             f"uses {pipeline!r}); re-record it with atari_expert.py --record-only")
        if demo_game != game:
            raise UsageError(f"{f} holds {demo_game} demonstrations, not {game}")
        if demo_actions != n_actions:
            raise UsageError(f"{f} has {demo_actions} actions, ALE/{game}-v5 has {n_actions}")
        if frames.dtype != np.uint8 or frames.ndim != 3 or frames.shape[1:] != (64, 64):
            raise UsageError(f"{f}: frames must be uint8 (T+1, 64, 64), got {frames.dtype} {frames.shape}")
        if actions.ndim != 1 or len(frames) != len(actions) + 1 or len(actions) < 1:
            raise UsageError(f"{f}: need len(frames) == len(actions) + 1, got {len(frames)} and {len(actions)}")
        if actions.min() < 0 or actions.max() >= n_actions:
            raise UsageError(f"{f}: actions outside 0..{n_actions - 1}")
        trajs.append(Demo(frames, actions, terminated, score))
    return trajs


def demo_buffer(trajs: list[Demo]) -> SequenceBuffer:
    """Whole demonstrations one after another: frame t with the action before it, the first flagged."""
    buf = SequenceBuffer(sum(len(t.frames) for t in trajs))
    for frames, actions, terminated, _ in trajs:
        T = len(actions)
        for t in range(T + 1):
            buf.add(frames[t], actions[t - 1] if t > 0 else 0, t == 0, terminated and t == T)
    return buf


# ---------------------------------------------------------------- RSSM maths (Dreamer-v2)
def straight_through_sample(logits: torch.Tensor) -> torch.Tensor:
    """One-hot sample of each categorical latent (last dim = classes); the gradient of the
    probabilities passes straight through the sampling (Dreamer-v2 Sec. 2, Alg. 1)."""
    probs = logits.softmax(-1)
    index = torch.distributions.Categorical(logits=logits).sample()
    one_hot = F.one_hot(index, logits.shape[-1]).to(probs.dtype)
    return one_hot + probs - probs.detach()


def categorical_kl(p_logits: torch.Tensor, q_logits: torch.Tensor) -> torch.Tensor:
    """KL(p || q) of independent categoricals (..., latents, classes), summed over latents."""
    p_log, q_log = p_logits.log_softmax(-1), q_logits.log_softmax(-1)
    return (p_log.exp() * (p_log - q_log)).sum(-1).sum(-1)


def kl_balanced_loss(post_logits, prior_logits, alpha: float, free_nats: float, per_step: bool = False,
                     clip_prior: bool = True):
    """Dreamer-v2 KL balancing: alpha KL(sg(post)||prior) + (1-alpha) KL(post||sg(prior)). Free nats
    clip a term from below: on its batch average (Dreamer-v2), where a term under the free nats
    passes no gradient at all, or on each step before averaging (DreamerV3's free bits), where only
    the steps under the free nats pass none. With clip_prior off only the posterior's term is clipped:
    the free nats still keep the posterior from collapsing onto the prior, and the prior, which
    E_prior[phi(z')] needs, is trained on every update. Returns (loss, mean KL)."""
    lhs = categorical_kl(post_logits.detach(), prior_logits)
    rhs = categorical_kl(post_logits, prior_logits.detach())
    if not per_step:
        lhs, rhs = lhs.mean(), rhs.mean()
    free = torch.tensor(free_nats, dtype=lhs.dtype, device=lhs.device)
    prior_term = torch.maximum(lhs, free) if clip_prior else lhs
    loss = alpha * prior_term.mean() + (1 - alpha) * torch.maximum(rhs, free).mean()
    return loss, lhs.detach().mean()


class LayerNormGRUCell(nn.Module):
    """Dreamer-v2 GRU: one linear map of [x, h], LayerNorm, update gate biased by -1 so that the
    state is kept by default early in training."""

    def __init__(self, inp: int, hidden: int, update_bias: float = -1.0):
        super().__init__()
        self.linear = nn.Linear(inp + hidden, 3 * hidden, bias=False)
        self.norm = nn.LayerNorm(3 * hidden)
        self.update_bias = update_bias

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        reset, cand, update = self.norm(self.linear(torch.cat([x, h], -1))).chunk(3, -1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update + self.update_bias)
        return update * cand + (1 - update) * h


class RSSM(nn.Module):
    """Recurrent state-space model: h_t = GRU(h_{t-1}, [z_{t-1}, a_{t-1}]), prior p(z_t | h_t),
    posterior q(z_t | h_t, e_t). is_first resets h, z and the action to zero inside a sequence."""

    def __init__(self, n_actions, embed_dim, stoch, discrete, recurrent, dense, hidden):
        super().__init__()
        self.n_actions, self.stoch, self.discrete, self.recurrent = n_actions, stoch, discrete, recurrent
        self.inp = nn.Sequential(nn.Linear(stoch * discrete + n_actions, dense), nn.ELU())
        self.gru = LayerNormGRUCell(dense, recurrent)
        self.prior_net = nn.Sequential(nn.Linear(recurrent, hidden), nn.ELU(), nn.Linear(hidden, stoch * discrete))
        self.post_net = nn.Sequential(nn.Linear(recurrent + embed_dim, hidden), nn.ELU(),
                                      nn.Linear(hidden, stoch * discrete))

    @property
    def feature_dim(self) -> int:
        return self.recurrent + self.stoch * self.discrete

    def initial(self, batch: int, device=None):
        return (torch.zeros(batch, self.recurrent, device=device),
                torch.zeros(batch, self.stoch * self.discrete, device=device))

    def recurrent_step(self, h, z, a_onehot):
        return self.gru(self.inp(torch.cat([z, a_onehot], -1)), h)

    def prior_logits(self, h):
        return self.prior_net(h).view(*h.shape[:-1], self.stoch, self.discrete)

    def observe_step(self, h, z, a_onehot, embed, is_first):
        keep = 1.0 - is_first.float()[:, None]
        h, z, a_onehot = h * keep, z * keep, a_onehot * keep
        h = self.recurrent_step(h, z, a_onehot)
        prior = self.prior_logits(h)
        post = self.post_net(torch.cat([h, embed], -1)).view(-1, self.stoch, self.discrete)
        z = straight_through_sample(post).flatten(1)
        return h, z, post, prior

    def observe(self, embeds, actions_onehot, is_first):
        """Filter a (T, B) sequence; returns h, z, posterior and prior logits stacked over T."""
        h, z = self.initial(embeds.shape[1], embeds.device)
        hs, zs, posts, priors = [], [], [], []
        for t in range(embeds.shape[0]):
            h, z, post, prior = self.observe_step(h, z, actions_onehot[t], embeds[t], is_first[t])
            hs.append(h), zs.append(z), posts.append(post), priors.append(prior)
        return torch.stack(hs), torch.stack(zs), torch.stack(posts), torch.stack(priors)


class Encoder(nn.Module):
    """Dreamer-v2 pixel encoder: 4 convs, kernel 4, stride 2, channels m-2m-4m-8m, ELU."""

    def __init__(self, m: int, in_ch: int = 1):
        super().__init__()
        layers, c = [], in_ch
        for mult in (1, 2, 4, 8):
            layers += [nn.Conv2d(c, mult * m, 4, 2), nn.ELU()]
            c = mult * m
        self.net = nn.Sequential(*layers, nn.Flatten())
        self.out_dim = 8 * m * 2 * 2

    def forward(self, obs_u8: torch.Tensor) -> torch.Tensor:
        x = obs_u8.float() / 255.0 - 0.5
        return self.net(x if x.dim() == 4 else x[:, None])


class Decoder(nn.Module):
    """Dreamer-v2 pixel decoder: dense to 32m, transposed convs kernels 5-5-6-6 -> 64x64 mean."""

    def __init__(self, feat: int, m: int):
        super().__init__()
        self.m = m
        self.fc = nn.Linear(feat, 32 * m)
        self.net = nn.Sequential(
            nn.ConvTranspose2d(32 * m, 4 * m, 5, 2), nn.ELU(),
            nn.ConvTranspose2d(4 * m, 2 * m, 5, 2), nn.ELU(),
            nn.ConvTranspose2d(2 * m, m, 6, 2), nn.ELU(),
            nn.ConvTranspose2d(m, 1, 6, 2),
        )

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.net(self.fc(feat).view(-1, 32 * self.m, 1, 1))[:, 0]


class WorldModel(nn.Module):
    def __init__(self, n_actions: int, a: Args):
        super().__init__()
        self.encoder = Encoder(a.cnn_multiplier)
        self.rssm = RSSM(n_actions, self.encoder.out_dim, a.stochastic_size, a.discrete_size,
                         a.recurrent_size, a.dense_units, a.hidden_size)
        self.decoder = Decoder(self.rssm.feature_dim, a.cnn_multiplier)
        self.continue_head = mlp(self.rssm.feature_dim, 1, a.dense_units, a.mlp_layers)  # discount model


def filter_sequences(wm: WorldModel, batch: dict, n_actions: int):
    """Encode and filter a (T, B) batch of real sequences: h, z, posterior and prior logits over T."""
    T, B = batch["obs"].shape[:2]
    embed = wm.encoder(batch["obs"].flatten(0, 1)).view(T, B, -1)
    actions = F.one_hot(batch["prev_action"], n_actions).float()
    return wm.rssm.observe(embed, actions, batch["is_first"])


def image_nll_of(decoder, feat, obs_u8):
    """Unit-Gaussian NLL of (T, B) uint8 frames under the decoder's means at features feat (T, B, .),
    summed over pixels of x / 255 - 0.5, averaged over frames (Dreamer-v2's image loss)."""
    T, B = obs_u8.shape[:2]
    recon = decoder(feat.flatten(0, 1)).view(T, B, 64, 64)
    return 0.5 * ((recon - (obs_u8.float() / 255.0 - 0.5)) ** 2).sum((-1, -2)).mean()


def world_model_loss(wm: WorldModel, batch: dict, n_actions: int, a: Args):
    """Dreamer-v2 loss on real sequences: image NLL (unit Gaussian) + continue NLL + KL term.
    Returns (loss, metrics, h, z) with h, z the filtered posterior states (T, B, .)."""
    h, z, post, prior = filter_sequences(wm, batch, n_actions)
    feat = torch.cat([h, z], -1)
    image_nll = image_nll_of(wm.decoder, feat, batch["obs"])
    cont_logits = wm.continue_head(feat).squeeze(-1)
    cont_nll = F.binary_cross_entropy_with_logits(cont_logits, 1.0 - batch["is_terminal"].float())
    kl_loss, kl = kl_balanced_loss(post, prior, a.kl_balance, a.free_nats, a.free_nats_per_step, a.free_nats_prior)
    loss = image_nll + cont_nll + a.kl_scale * kl_loss
    return loss, dict(image_nll=image_nll.item(), cont_nll=cont_nll.item(), kl=kl.item()), h, z


def world_model_step(wm: WorldModel, opt, agent_b: dict, exp_b: dict, n_actions: int, a: Args):
    """One clipped Adam step of the world model on agent and expert sequences side by side (batch
    dim 1). Returns (loss, metrics, h, z) of the pre-step model, as world_model_loss."""
    both = {k: torch.cat([agent_b[k], exp_b[k]], 1) for k in agent_b}
    loss, metrics, h, z = world_model_loss(wm, both, n_actions, a)
    opt.zero_grad()
    loss.backward()
    metrics["prior_grad_norm"] = grad_norm(wm.rssm.prior_net.parameters())
    nn.utils.clip_grad_norm_(wm.parameters(), a.wm_grad_clip)
    opt.step()
    return loss, metrics, h, z


def grad_norm(params) -> float:
    """L2 norm of the gradients of `params` (0 where none reached them)."""
    sq = [p.grad.pow(2).sum() for p in params if p.grad is not None]
    return float(torch.stack(sq).sum().sqrt()) if sq else 0.0


def after_burn_in(batch: dict, n: int) -> dict:
    """The (T, B) batch without its first n steps, whose filtered states only warm up the RSSM."""
    return {k: v[n:] for k, v in batch.items()}


def latent_transitions(h, z, batch: dict) -> dict:
    """(T, B) filtered states of one batch -> flat transitions (t, t+1) inside an episode; the
    action of transition t is the one stored with row t+1 (Dreamer layout)."""
    valid = ~batch["is_first"][1:]
    feat = torch.cat([h, z], -1)
    return dict(feat=feat[:-1][valid], h=h[:-1][valid], z=z[:-1][valid], feat_next=feat[1:][valid],
                a=batch["prev_action"][1:][valid], done=batch["is_terminal"][1:][valid].float())


# ---------------------------------------------------------------- shaping and discriminator
def shaped_reward_f(R_sa, phi_s, phi_next, done, gamma):
    """f = R(s,a) + gamma (1 - d) E[phi(s')] - phi(s) (paper, transition-aware shaping)."""
    return R_sa + gamma * (1.0 - done) * phi_next - phi_s


def airl_logit(f, log_pi):
    """logit of D = exp(f) / (exp(f) + pi(a|s)); it is also log D - log(1 - D), the policy reward."""
    return f - log_pi


def discriminator_loss(logit_expert, logit_policy):
    """Cross-entropy of D (paper Eq. "disc_loss"): expert labelled 1, policy labelled 0."""
    return (F.binary_cross_entropy_with_logits(logit_expert, torch.ones_like(logit_expert))
            + F.binary_cross_entropy_with_logits(logit_policy, torch.zeros_like(logit_policy)))


class RunningNorm(nn.Module):
    """(x - mean) / sqrt(var + eps) with the mean and variance of every value seen so far, updated by
    batch (Chan et al.'s parallel update); the default output normalisation of imitation's AIRL reward."""

    def __init__(self, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.register_buffer("mean", torch.zeros(()))
        self.register_buffer("var", torch.ones(()))
        self.register_buffer("count", torch.zeros(()))

    def update(self, x: torch.Tensor) -> None:
        n, m, v = x.numel(), x.mean(), x.var(unbiased=False)
        total = self.count + n
        delta = m - self.mean
        self.var.copy_((self.var * self.count + v * n + delta ** 2 * self.count * n / total) / total)
        self.mean.add_(delta * n / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / torch.sqrt(self.var + self.eps)


class LatentShaping(nn.Module):
    """R_theta(s, a) (one output per action) and phi_theta(s) on latent features s = (h, z)."""

    def __init__(self, feat: int, n_actions: int, width: int, layers: int):
        super().__init__()
        self.R = mlp(feat, n_actions, width, layers)
        self.phi = mlp(feat, 1, width, layers)


@torch.no_grad()
def prior_next_features(rssm: RSSM, h, z, a_onehot, k: int):
    """K samples of s' = (h', z'), h' = GRU(h, z, a), z' ~ prior(h'): shape (K, N, feat)."""
    h_next = rssm.recurrent_step(h, z, a_onehot)
    logits = rssm.prior_logits(h_next)
    idx = torch.distributions.Categorical(logits=logits).sample((k,))
    z_next = F.one_hot(idx, rssm.discrete).float().flatten(2)
    return torch.cat([h_next.expand(k, *h_next.shape), z_next], -1)


def latent_f(shaping: LatentShaping, rssm: RSSM, feat, h, z, actions, done, a: Args, n_actions: int):
    """f on latent transitions, with E_RSSM[phi(s')] as a Monte-Carlo mean over the prior."""
    onehot = F.one_hot(actions, n_actions).float()
    R_sa = shaping.R(feat).gather(-1, actions[:, None]).squeeze(-1)
    phi_s = shaping.phi(feat).squeeze(-1)
    phi_next = shaping.phi(prior_next_features(rssm, h, z, onehot, a.num_prior_samples)).squeeze(-1).mean(0)
    return shaped_reward_f(R_sa, phi_s, phi_next, done, a.gamma)


class CNNAIRLDisc(nn.Module):
    """CNN-AIRL: f = g(s, a) + gamma (1 - d) h(s') - h(s) on stacked frames, observed s'."""

    def __init__(self, n_actions: int, a: Args):
        super().__init__()
        self.enc = Encoder(a.cnn_multiplier, a.frame_stack)
        self.g = mlp(self.enc.out_dim, n_actions, a.dense_units, a.mlp_layers)
        self.h = mlp(self.enc.out_dim, 1, a.dense_units, a.mlp_layers)

    def f(self, s, actions, s_next, done, gamma):
        e, e_next = self.enc(s), self.enc(s_next)
        g_sa = self.g(e).gather(-1, actions[:, None]).squeeze(-1)
        return shaped_reward_f(g_sa, self.h(e).squeeze(-1), self.h(e_next).squeeze(-1), done, gamma)


# ---------------------------------------------------------------- discrete SAC
class DiscreteSAC(nn.Module):
    """Actor and twin critics over |A| actions; `encoder` maps inputs to features (identity on
    latent features, a CNN per network on frame stacks for CNN-AIRL, as CleanRL sac_atari)."""

    def __init__(self, feat_dim: int, n_actions: int, width: int, layers: int, make_encoder=None):
        super().__init__()
        enc = make_encoder or (lambda: nn.Identity())
        self.actor_enc, self.critic_enc, self.target_enc = enc(), enc(), enc()
        self.actor = mlp(feat_dim, n_actions, width, layers)
        self.q1, self.q2 = mlp(feat_dim, n_actions, width, layers), mlp(feat_dim, n_actions, width, layers)
        self.q1_t, self.q2_t = mlp(feat_dim, n_actions, width, layers), mlp(feat_dim, n_actions, width, layers)
        self.target_enc.load_state_dict(self.critic_enc.state_dict())
        self.q1_t.load_state_dict(self.q1.state_dict())
        self.q2_t.load_state_dict(self.q2.state_dict())
        self.log_alpha = nn.Parameter(torch.zeros(()))

    def policy(self, x):
        """(probs, log_probs) of the categorical actor."""
        logits = self.actor(self.actor_enc(x))
        return logits.softmax(-1), logits.log_softmax(-1)

    def critic_params(self):
        return [*self.critic_enc.parameters(), *self.q1.parameters(), *self.q2.parameters()]

    def actor_params(self):
        return [*self.actor_enc.parameters(), *self.actor.parameters()]

    def soft_update(self, tau: float):
        for net, tgt in ((self.critic_enc, self.target_enc), (self.q1, self.q1_t), (self.q2, self.q2_t)):
            for p, pt in zip(net.parameters(), tgt.parameters()):
                pt.data.mul_(1 - tau).add_(tau * p.data)


def sac_losses(sac: DiscreteSAC, s, actions, reward, s_next, done, gamma, target_entropy, extra_temperature=0.0):
    """Discrete SAC (Christodoulou 2019): expectations over actions are exact sums. extra_temperature is added to
    alpha in the soft value and the actor loss (1 for soft-logit: reward f - log pi == reward f at alpha + 1)."""
    alpha = sac.log_alpha.exp().detach() + extra_temperature
    with torch.no_grad():
        p_next, logp_next = sac.policy(s_next)
        e_next = sac.target_enc(s_next)
        q_next = torch.min(sac.q1_t(e_next), sac.q2_t(e_next))
        v_next = (p_next * (q_next - alpha * logp_next)).sum(-1)
        target = reward + gamma * (1.0 - done) * v_next
    e = sac.critic_enc(s)
    q1, q2 = sac.q1(e), sac.q2(e)
    q_loss = (F.mse_loss(q1.gather(-1, actions[:, None]).squeeze(-1), target)
              + F.mse_loss(q2.gather(-1, actions[:, None]).squeeze(-1), target))
    p, logp = sac.policy(s)
    with torch.no_grad():
        q_min = torch.min(q1, q2)
    actor_loss = (p * (alpha * logp - q_min)).sum(-1).mean()
    entropy = -(p.detach() * logp.detach()).sum(-1)
    alpha_loss = (sac.log_alpha * (entropy - target_entropy)).mean()
    return q_loss, actor_loss, alpha_loss, entropy.mean()


# ---------------------------------------------------------------- agent wrapper for acting
class Player:
    """Plays one env with the current policy: keeps the online state (RSSM posterior or frame stack)."""

    def __init__(self, method, wm, sac, n_actions, frame_stack, device):
        self.method, self.wm, self.sac, self.n_actions, self.k, self.device = method, wm, sac, n_actions, frame_stack, device

    def reset(self, frame):
        self.prev_action, self.first = 0, True
        if self.method == "meirl":
            self.h, self.z = self.wm.rssm.initial(1, self.device)
        else:
            self.stack = [frame] * self.k

    @torch.no_grad()
    def observe(self, frame) -> torch.Tensor:
        """Advance the online state by one frame; returns the policy's input (1, .)."""
        if self.method == "meirl":
            embed = self.wm.encoder(torch.as_tensor(frame, device=self.device)[None])
            a = F.one_hot(torch.tensor([self.prev_action], device=self.device), self.n_actions).float()
            first = torch.tensor([self.first], device=self.device)
            self.h, self.z, _, _ = self.wm.rssm.observe_step(self.h, self.z, a, embed, first)
            x = torch.cat([self.h, self.z], -1)
        else:
            self.stack = self.stack[1:] + [frame]
            x = torch.as_tensor(np.stack(self.stack), device=self.device)[None]
        self.first = False
        return x

    @torch.no_grad()
    def act(self, frame, rng: np.random.Generator | None = None, greedy: bool = False) -> int:
        x = self.observe(frame)
        if rng is not None:  # uniform exploration before learning starts (state still tracked)
            action = int(rng.integers(self.n_actions))
        else:
            probs, _ = self.sac.policy(x)
            action = int(probs[0].argmax()) if greedy else int(torch.multinomial(probs[0], 1))
        self.prev_action = action
        return action


def eta_text(step: int, total: int, learn_step0: int | None, learn_t0: float | None, now: float | None = None) -> str:
    """The time left at the wall-clock rate since the first update (evaluations included); none before it."""
    if learn_step0 is None or step <= learn_step0:
        return "ETA after the first update"
    rate = (step - learn_step0) / max((time.time() if now is None else now) - learn_t0, 1e-9)
    return f"ETA {(total - step) / rate / 60:.0f} min"


def evaluate(actor: Player, env: gym.Env, seed: int, episodes: int, max_steps: int,
             greedy: bool = False) -> tuple[list[float], list[int]]:
    """Game scores and lengths (agent steps) of the sampled or greedy policy on episodes reset with
    seeds seed, seed + 1, ... (a seeded reset fixes the sticky-action draws too)."""
    returns, lengths = [], []
    for ep in range(episodes):
        frame, _ = env.reset(seed=seed + ep)
        f = preprocess(frame)
        actor.reset(f)
        ret, done, t = 0.0, False, 0
        while not done and t < max_steps:
            frame, r, term, trunc, _ = env.step(actor.act(f, greedy=greedy))
            f, ret, done, t = preprocess(frame), ret + r, term or trunc, t + 1
        returns.append(ret)
        lengths.append(t)
    return returns, lengths


# ---------------------------------------------------------------- main
def main(args: Args) -> None:
    args = resolve(args)
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    root = Path(__file__).resolve().parent
    demo_dir = demo_dir_of(args.demo_dir, args.game)
    run_dir = Path(args.run_dir or root / "runs" / "meirl_atari" /
                   f"{args.game}__{args.method}__{args.preset}__seed{args.seed}")
    ckpt_path = run_dir / "checkpoint.pt"
    check_writable_dir(run_dir)
    if args.resume and not (ckpt_path.exists() or previous_path(ckpt_path).exists()):
        raise UsageError(f"--resume given but {ckpt_path} does not exist")
    if not args.resume and run_dir.exists() and any(run_dir.iterdir()):
        raise UsageError(f"{run_dir} is not empty; pass --resume or choose another --run-dir")
    ck = None
    if args.resume:
        remove_stale_tmp(run_dir)
        ck = read_run_checkpoint(ckpt_path, dev)
        check_resume(ck, args, ckpt_path)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    env, eval_env = make_env(args.game, args.seed), make_env(args.game, args.seed)
    n_actions = int(env.action_space.n)
    demo_games = read_demos(demo_files(demo_dir, args.num_expert_trajs), args.game, n_actions)
    demos = demo_buffer(demo_games)
    if demos.size < args.sequence_length + args.burn_in:
        raise UsageError(f"demonstrations hold {demos.size} steps, fewer than --sequence-length + --burn-in")
    run_dir.mkdir(parents=True, exist_ok=True)

    # ---- networks and optimisers
    target_entropy = args.target_entropy_scale * float(np.log(n_actions))
    if args.method == "meirl":
        wm = WorldModel(n_actions, args).to(dev)
        feat = wm.rssm.feature_dim
        disc = LatentShaping(feat, n_actions, args.dense_units, args.mlp_layers).to(dev)
        sac = DiscreteSAC(feat, n_actions, args.dense_units, args.mlp_layers).to(dev)
        wm_opt = torch.optim.Adam(wm.parameters(), lr=args.wm_lr, eps=1e-5)
    else:
        wm, wm_opt = None, None
        disc = CNNAIRLDisc(n_actions, args).to(dev)
        enc_dim = Encoder(args.cnn_multiplier, args.frame_stack).out_dim
        sac = DiscreteSAC(enc_dim, n_actions, args.dense_units, args.mlp_layers,
                          make_encoder=lambda: Encoder(args.cnn_multiplier, args.frame_stack)).to(dev)
    disc_opt = torch.optim.Adam(disc.parameters(), lr=args.disc_lr)
    q_opt = torch.optim.Adam(sac.critic_params(), lr=args.q_lr)
    actor_opt = torch.optim.Adam(sac.actor_params(), lr=args.policy_lr)
    alpha_opt = torch.optim.Adam([sac.log_alpha], lr=args.q_lr)
    modules = dict(disc=disc, sac=sac, disc_opt=disc_opt, q_opt=q_opt, actor_opt=actor_opt, alpha_opt=alpha_opt)
    reward_norm = RunningNorm().to(dev) if args.reward_norm == "running" else None
    if reward_norm is not None:
        modules.update(reward_norm=reward_norm)
    if wm is not None:
        modules.update(wm=wm, wm_opt=wm_opt)
    buffer = SequenceBuffer(args.buffer_size)
    actor = Player(args.method, wm, sac, n_actions, args.frame_stack, dev)

    global_step, episodes, elapsed_before = 0, 0, 0.0
    if ck is not None:
        try:
            for k, m in modules.items():
                m.load_state_dict(ck[k])
        except (KeyError, RuntimeError, ValueError) as e:
            raise UsageError(f"{ckpt_path} does not fit this run ({type(e).__name__}); start a new --run-dir") from None
        buffer.load(ck["buffer"])
        global_step, episodes, elapsed_before = ck["global_step"], ck["episodes"], ck["elapsed"]
        random.setstate(ck["py_rng"])
        np.random.set_state(ck["np_rng"])
        torch.set_rng_state(ck["torch_rng"])
        rng = ck["rng"]
        print(f"resumed {run_dir} at step {global_step}")

    def checkpoint():
        atomic_save(dict({k: m.state_dict() for k, m in modules.items()}, buffer=buffer.state(),
                         global_step=global_step, episodes=episodes, elapsed=elapsed_before + time.time() - t0,
                         py_rng=random.getstate(), np_rng=np.random.get_state(),
                         torch_rng=torch.get_rng_state(), rng=rng, args=dataclasses.asdict(args),
                         obs_pipeline=OBS_PIPELINE), ckpt_path)

    from torch.utils.tensorboard import SummaryWriter

    if ck is None:
        (run_dir / "args.json").write_text(json.dumps(dataclasses.asdict(args), indent=2) + "\n")
        info = run_info(float(np.mean([g.score for g in demo_games])))
        (run_dir / "run_info.json").write_text(json.dumps(info, indent=2) + "\n")
    else:
        if args.total_timesteps != ck["args"]["total_timesteps"]:
            print(f"resume: budget extended from {ck['args']['total_timesteps']} to {args.total_timesteps} agent steps "
                  "(args.json keeps the original; resumes.jsonl records this)")
        with open(run_dir / "resumes.jsonl", "a") as fh:
            fh.write(json.dumps(dict(global_step=global_step, total_timesteps=args.total_timesteps, argv=sys.argv[1:])) + "\n")
        for name in ("eval.csv", "progress.csv"):  # rows written after the checkpoint are written again
            truncate_csv(run_dir / name, global_step)
    writer = SummaryWriter(str(run_dir / "tb"), purge_step=global_step if ck is not None else None)
    eval_file, eval_csv = open_log(run_dir / "eval.csv", EVAL_COLUMNS)
    prog_file, prog_csv = open_log(run_dir / "progress.csv", PROGRESS_COLUMNS)

    def to_dev(batch: dict) -> dict:
        return {k: torch.as_tensor(v, device=dev) for k, v in batch.items()}

    # ---- one update of world model, discriminator and policy
    def update() -> dict:
        m = {}
        if args.method == "meirl":
            for _ in range(args.wm_updates):
                window = args.burn_in + args.sequence_length
                agent_b = to_dev(buffer.sample_sequences(args.batch_size, window, rng))
                exp_b = to_dev(demos.sample_sequences(args.batch_size, window, rng))
                wm_loss, wm_m, h, z = world_model_step(wm, wm_opt, agent_b, exp_b, n_actions, args)
            m.update(wm_m, wm_loss=wm_loss.item())
            # latent transitions (t, t+1) inside the sequences after the burn-in; features are
            # detached so the adversarial losses never shape the world model
            h, z, B = h.detach(), z.detach(), args.batch_size
            pol = latent_transitions(h[args.burn_in:, :B], z[args.burn_in:, :B], after_burn_in(agent_b, args.burn_in))
            exp = latent_transitions(h[args.burn_in:, B:], z[args.burn_in:, B:], after_burn_in(exp_b, args.burn_in))

            def f_of(p):
                return latent_f(disc, wm.rssm, p["feat"], p["h"], p["z"], p["a"], p["done"], args, n_actions)

            s, s_next = pol["feat"], pol["feat_next"]
        else:
            rows_p = buffer.sample_transitions(args.batch_size * args.sequence_length, rng)
            rows_e = demos.sample_transitions(args.batch_size * args.sequence_length, rng)

            def trans(buf, rows):
                nxt = (rows + 1) % buf.capacity
                return dict(s=torch.as_tensor(buf.stacked(rows, args.frame_stack), device=dev),
                            s_next=torch.as_tensor(buf.stacked(nxt, args.frame_stack), device=dev),
                            a=torch.as_tensor(buf.prev_action[nxt], device=dev),
                            done=torch.as_tensor(buf.is_terminal[nxt], device=dev).float())

            pol, exp = trans(buffer, rows_p), trans(demos, rows_e)

            def f_of(p):
                return disc.f(p["s"], p["a"], p["s_next"], p["done"], args.gamma)

            s, s_next = pol["s"], pol["s_next"]
        # discriminator: D = exp(f) / (exp(f) + pi(a|s)), pi from the current actor; its policy side takes actions
        # drawn from this pi (a density ratio against the current generator, see meirl_mujoco.negative_samples)
        with torch.no_grad():
            p_s, logp_s = sac.policy(s)
            logpi_p = logp_s.gather(-1, pol["a"][:, None]).squeeze(-1)
            exp_in = exp["feat"] if args.method == "meirl" else exp["s"]
            logpi_e = sac.policy(exp_in)[1].gather(-1, exp["a"][:, None]).squeeze(-1)
            neg = pol
            if args.disc_negatives == "policy-actions" and args.method == "meirl":
                neg = dict(pol, a=torch.distributions.Categorical(probs=p_s).sample())
            logpi_neg = logp_s.gather(-1, neg["a"][:, None]).squeeze(-1)
        for _ in range(args.disc_updates):
            d_loss = discriminator_loss(airl_logit(f_of(exp), logpi_e), airl_logit(f_of(neg), logpi_neg))
            disc_opt.zero_grad()
            d_loss.backward()
            disc_opt.step()
        # policy reward from the updated discriminator
        with torch.no_grad():
            f_p = f_of(pol)
            raw_reward = airl_logit(f_p, logpi_p) if args.policy_reward == "logit" else f_p
            reward = raw_reward
            if reward_norm is not None:
                reward_norm.update(raw_reward)
                reward = reward_norm(raw_reward)
        q_loss, actor_loss, alpha_loss, entropy = sac_losses(sac, s, pol["a"], reward, s_next, pol["done"],
                                                             args.gamma, target_entropy,
                                                             1.0 if args.policy_reward == "soft-logit" else 0.0)
        q_opt.zero_grad()
        q_loss.backward()
        q_opt.step()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        alpha_opt.zero_grad()
        alpha_loss.backward()
        alpha_opt.step()
        sac.soft_update(args.tau)
        m.update(disc_loss=d_loss.item(), q_loss=q_loss.item(), actor_loss=actor_loss.item(),
                 entropy=entropy.item(), alpha=sac.log_alpha.exp().item(), reward_mean=raw_reward.mean().item())
        return m

    # ---- main loop
    t0, step0 = time.time(), global_step
    frame, _ = env.reset(seed=args.seed + 7919 * episodes)
    f = preprocess(frame)
    actor.reset(f)
    buffer.add(f, 0, True, False)
    ep_ret, ep_len, last_ret, last_len, metrics = 0.0, 0, float("nan"), "", {}
    learn_t0, learn_cpu0, learn_step0 = None, None, None  # learning-phase SPS for summary.json
    eval_s, eval_cpu = 0.0, 0.0
    while global_step < args.total_timesteps:
        explore = rng if global_step < args.learning_starts else None
        action = actor.act(f, explore)
        frame, r, term, trunc, _ = env.step(action)
        f = preprocess(frame)
        ep_ret, ep_len = ep_ret + r, ep_len + 1
        global_step += 1
        buffer.add(f, action, False, term)
        if term or trunc:
            episodes += 1
            last_ret, last_len = ep_ret, ep_len
            writer.add_scalar("charts/episodic_return", ep_ret, global_step)
            writer.add_scalar("charts/episodic_length", ep_len, global_step)
            frame, _ = env.reset(seed=args.seed + 7919 * episodes)
            f = preprocess(frame)
            actor.reset(f)
            buffer.add(f, 0, True, False)
            ep_ret, ep_len = 0.0, 0
        if global_step >= args.learning_starts and global_step % args.train_every == 0:
            metrics = update()
            if learn_t0 is None:  # window opens after the first update: k steps then hold k/train_every updates
                learn_t0, learn_cpu0, learn_step0 = time.time(), time.process_time(), global_step
        if global_step % 100 == 0 or global_step == args.total_timesteps:
            sps = (global_step - step0) / max(time.time() - t0, 1e-9)
            writer.add_scalar("charts/SPS", sps, global_step)
            for k, v in metrics.items():
                writer.add_scalar(f"losses/{k}", v, global_step)
            prog_csv.writerow([global_step, round(elapsed_before + time.time() - t0, 1), round(sps, 2), last_ret]
                              + [metrics.get(k, "") for k in PROGRESS_COLUMNS[4:12]]
                              + [last_len, metrics.get("prior_grad_norm", "")])
            prog_file.flush()
            if global_step % 1000 == 0 or global_step == args.total_timesteps:
                print(f"step {global_step}/{args.total_timesteps} SPS {sps:.1f} {eta_text(global_step, args.total_timesteps, learn_step0, learn_t0)} "
                      f"last_return {last_ret:.1f} " + " ".join(f"{k} {v:.3g}" for k, v in metrics.items()), flush=True)
        if global_step % args.eval_every == 0 or global_step == args.total_timesteps:
            eval_t0, eval_c0 = time.time(), time.process_time()
            eval_actor = Player(args.method, wm, sac, n_actions, args.frame_stack, dev)
            row = []
            for greedy in (False, True):  # the same episode seeds for both
                rets, lens = evaluate(eval_actor, eval_env, args.seed + 100_000 + global_step, args.eval_episodes,
                                      args.eval_max_steps, greedy)
                row += [float(np.mean(rets)), float(np.std(rets)), " ".join(f"{x:g}" for x in rets)]
                row += [] if greedy else [float(np.mean(lens))]
                row += [" ".join(str(n) for n in lens)]
                name = "greedy" if greedy else "sampled"
                writer.add_scalar(f"eval/return_{name}", float(np.mean(rets)), global_step)
                writer.add_scalar(f"eval/length_{name}", float(np.mean(lens)), global_step)
                print(f"eval step {global_step} {name}: return {np.mean(rets):.1f} +- {np.std(rets):.1f}, "
                      f"length {np.mean(lens):.0f}", flush=True)
            eval_csv.writerow([global_step, 4 * global_step, round(elapsed_before + time.time() - t0, 1), *row])
            eval_file.flush()
            if learn_t0 is not None:
                eval_s, eval_cpu = eval_s + time.time() - eval_t0, eval_cpu + time.process_time() - eval_c0
        if global_step % args.checkpoint_every == 0 or global_step == args.total_timesteps:
            checkpoint()
    # agent steps per second while learning (acting + updates, evaluation excluded): per wall-clock
    # second (depends on the machine's load) and per CPU second of this process (what one core gives)
    n_learn = global_step - learn_step0 if learn_t0 is not None else 0
    summary = dict(global_step=global_step, frames=4 * global_step, wall_s=round(time.time() - t0, 1),
                   learning_steps=n_learn, learning_updates=n_learn // args.train_every,
                   learning_sps_wall=n_learn / max(time.time() - learn_t0 - eval_s, 1e-9) if n_learn else None,
                   learning_sps_cpu=n_learn / max(time.process_time() - learn_cpu0 - eval_cpu, 1e-9) if n_learn else None,
                   threads=args.threads, device=args.device, preset=args.preset, method=args.method)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(done_line(summary))
    writer.close()
    eval_file.close()
    prog_file.close()
    env.close()
    eval_env.close()


def done_line(summary: dict) -> str:
    """The last line of a run: its steps and the learning-phase speed of summary.json, if timed."""
    if not summary["learning_steps"]:
        return f"done: {summary['global_step']} steps, no learning steps timed"
    return (f"done: {summary['global_step']} steps, learning-phase SPS "
            f"{summary['learning_sps_wall']:.3g} (wall), "
            f"{summary['learning_sps_cpu']:.3g} (per CPU second)")


def cli(argv: list[str] | None = None) -> int:
    """Entry point: bad input -> one line on stderr and exit status 2."""
    return run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
