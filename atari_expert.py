"""PPO expert for the sticky-action Atari tasks, and its 10 demonstration trajectories.

    python atari_expert.py --game SpaceInvaders --cpu-budget-s 1200
    python atari_expert.py --game SpaceInvaders --cpu-budget-s 1800 --resume --ship
    python atari_expert.py --game SpaceInvaders --ship \\
        --record-only experts/atari/SpaceInvaders-v5/ppo_agent.pt

The paper's expert is Dreamer-v2 trained for 400k frames (Supplementary "Atari Experiment
Details"). Dreamer-v2 at the paper's sizes does not train on two shared CPU cores in the time this
project has, so the project's expert is a small PPO (CleanRL `ppo_atari.py` hyper-parameters, a
Nature-style CNN on 4 stacked 64x64 grayscale frames). It differs from the paper's expert; its
return is recorded honestly in experts/atari/manifest.json next to the paper's.

Design notes:
- the envs are atari_env.make_env's (`ALE/<Game>-v5` at frameskip 1, each action repeated 4
  frames with the last two max-pooled, sticky actions 0.25), stepped by hand: one list of single
  envs, reset by hand after `terminated or truncated`, so gymnasium 1.x autoreset semantics never
  matter.
- observations are preprocessed exactly as the learners do (atari_env.preprocess: grayscale,
  area-resized to 64x64 uint8); the demonstrations store those single frames and the pipeline's
  name (atari_env.OBS_PIPELINE), so the IRL agent sees what the expert saw (the expert additionally
  stacks the last 4) and demonstrations from another pipeline are refused.
- training rewards are sign-clipped (as in CleanRL); reported returns are the raw game scores.
- --life-loss-done ends the return at each lost life in training (CleanRL's EpisodicLifeEnv, off by
  default); the game goes on, and evaluation and the demonstrations are whole games.
- training stops at --total-timesteps agent steps or when this process has used --cpu-budget-s
  seconds of CPU time, whichever first; the steps reached go into the manifest.
- the learning rate decays linearly to 0 over --total-timesteps of the run as resumed, so a run
  resumed to a longer budget anneals over the whole of it.
- checkpoints (network, optimiser, counters, RNG states, the games under way with their
  emulators' states, CPU time used, arguments) are written atomically; --resume continues from
  one after checking that only the budget grew, with the logs cut back to the checkpoint's step,
  and trains as the run would have without the interruption (with a longer budget, the learning
  rate anneals over that one).
- at the end the stochastic policy plays --num-trajectories episodes (seeds seed + 1e6 + i); these
  are both the evaluation and the demonstrations, kept in <run-dir>/trajectories. With --ship they
  replace experts/atari/<Game>-v5 (traj_XX.npz, ppo_agent.pt, the manifest entry) only if they beat
  the shipped policy replayed on the same episodes; an entry recorded through another observation
  pipeline is replaced without that comparison, its figures kept under "replaces".
- with --eval-every N, every N updates the policy plays --eval-episodes validation games (seeds
  seed + 2e6 + i, disjoint from training and from the final episodes; sampled actions, capped at
  --max-trajectory-steps; torch's RNG is forked, so training is the same with or without them),
  logged to evaluations.csv; the policy of the best one is kept (best_agent.pt, and in the
  checkpoint, so a resumed run keeps it), and --evaluate-policy best plays the final episodes with
  it. Training games are no substitute: a long game is played by many successive policies.
- --record-only PATH skips training and plays the episodes with the policy weights at PATH (to
  re-record demonstrations through the current observation pipeline).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import shutil
import sys
import time
from pathlib import Path
from typing import Literal

import ale_py
import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn

gym.register_envs(ale_py)

ROOT = Path(__file__).resolve().parent
PAPER_EXPERT_RETURN = {"SpaceInvaders": (445.5, 129.0), "BattleZone": (22300.0, 3662.0)}


@dataclasses.dataclass
class Args:
    game: Game = "SpaceInvaders"
    """Atari game, SpaceInvaders or BattleZone"""
    seed: int = 1
    """seed of torch, numpy, python and the envs"""
    total_timesteps: int = 2_000_000
    """agent steps (all envs together) to train for at most"""
    cpu_budget_s: float = 1200.0
    """stop training once this process has used this many CPU seconds (checked every update)"""
    num_envs: int = 8
    """parallel envs (stepped in turn in this process)"""
    num_steps: int = 128
    """rollout length per env per update"""
    learning_rate: float = 2.5e-4
    """Adam learning rate, annealed linearly to 0 over --total-timesteps"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 4
    """minibatches per epoch"""
    update_epochs: int = 4
    """PPO epochs per update"""
    clip_coef: float = 0.1
    """PPO clipping coefficient"""
    ent_coef: float = 0.01
    """entropy bonus coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """gradient clipping norm"""
    frame_stack: int = 4
    """frames stacked as the policy input"""
    life_loss_done: bool = False
    """in training only, a lost life ends the return (CleanRL's EpisodicLifeEnv), not the game"""
    checkpoint_every: int = 20
    """full checkpoint every this many updates"""
    eval_every: int = 0
    """every this many updates, play --eval-episodes validation games; keep the best (0: never)"""
    eval_episodes: int = 3
    """validation games per periodic evaluation"""
    evaluate_policy: Literal["last", "best"] = "last"
    """policy that plays the final episodes: the last, or the best of the periodic evaluations"""
    num_trajectories: int = 10
    """episodes played at the end: evaluation and shipped demonstrations"""
    max_trajectory_steps: int = 10_000
    """cap on a demonstration's length (agent steps); a capped episode is marked truncated"""
    run_dir: str | None = None
    """checkpoints and logs (default runs/atari_expert/<game>__seed<seed>)"""
    out_dir: str = "experts/atari"
    """where shipped trajectories and manifest.json go"""
    resume: bool = False
    """continue from run_dir/checkpoint.pt"""
    ship: bool = False
    """replace the shipped expert of this game if this one beats it on the same episodes"""
    record_only: str | None = None
    """policy weights (ppo_agent.pt) to play the episodes with, skipping training"""
    threads: int = 1
    """torch CPU threads (0: every core)"""


# ---------------------------------------------------------------- env
# the env and the frames are atari_env.py's, the learners' own, so the shipped demonstrations are
# exactly what the IRL agent sees
sys.path.insert(0, str(Path(__file__).resolve().parent))
from atari_env import (OBS_PIPELINE, Game, check_memory, check_threads, env_state,  # noqa: E402
                       make_env, preprocess, restore_env, set_threads)
from atari_nets import BYTES_PER_PARAMETER, MAX_ACTIONS, linear_parameters  # noqa: E402
from runfiles import run_cli  # noqa: E402
from runfiles import (UsageError, atomic_save, check_positive, check_range,  # noqa: E402
                      check_resume_args, check_seed, check_writable_dir, flag_names,
                      load_checkpoint, previous_path, remove_stale_tmp, truncate_csv)


# ---------------------------------------------------------------- network
class Agent(nn.Module):
    """Nature-CNN actor-critic for 4x64x64 inputs (64x64 instead of 84x84: 4x4x64 features)."""

    def __init__(self, n_actions: int, frame_stack: int = 4):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(frame_stack, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
            nn.Flatten(), nn.Linear(64 * 4 * 4, 256), nn.ReLU(),
        )
        self.actor = nn.Linear(256, n_actions)
        self.critic = nn.Linear(256, 1)

    @staticmethod
    def parameter_count(n_actions: int, frame_stack: int) -> int:
        """The parameters of Agent(n_actions, frame_stack)."""
        convs = ((frame_stack, 32, 8), (32, 64, 4), (64, 64, 3))
        return (sum(i * o * k * k + o for i, o, k in convs) + linear_parameters(64 * 4 * 4, 256)
                + linear_parameters(256, n_actions) + linear_parameters(256, 1))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(obs.float() / 255.0)
        return self.actor(h), self.critic(h).squeeze(-1)


class StackedEnv:
    """One env plus its last `k` preprocessed frames; resets by hand, keeps the episode record
    (its frames only with keep_frames: a training game needs its actions and rewards alone)."""

    # with the emulator's state, what the next step depends on (StackedEnv.state)
    FIELDS = ("n_resets", "stack", "frames", "actions", "rewards", "ret", "lives", "life_lost")

    def __init__(self, game: str, seed: int, k: int, keep_frames: bool = True):
        self.env, self.k, self.seed = make_env(game, seed), k, seed
        self.n_resets, self.keep_frames = 0, keep_frames

    def reset(self) -> np.ndarray:
        frame, _ = self.env.reset(seed=self.seed + 10_000 * self.n_resets)
        self.n_resets += 1
        f = preprocess(frame)
        self.stack = [f] * self.k
        self.frames = [f] if self.keep_frames else []
        self.actions, self.rewards, self.ret = [], [], 0.0
        self.lives, self.life_lost = self.env.unwrapped.ale.lives(), False
        return np.stack(self.stack)

    def step(self, action: int):
        frame, r, term, trunc, info = self.env.step(action)
        self.life_lost, self.lives = info["lives"] < self.lives, info["lives"]
        f = preprocess(frame)
        self.stack = self.stack[1:] + [f]
        if self.keep_frames:
            self.frames.append(f)
        self.actions.append(action)
        self.rewards.append(r)
        self.ret += r
        return np.stack(self.stack), float(r), bool(term), bool(trunc)

    def state(self) -> dict:
        """The game under way, the emulator and its sticky-action draws included."""
        return dict({k: getattr(self, k) for k in self.FIELDS}, ale=env_state(self.env))

    def load(self, state: dict) -> None:
        """Continue the game that `state` saved: the next step is the one it would have been."""
        for k in self.FIELDS:
            setattr(self, k, state[k])
        restore_env(self.env, state["ale"])


def training_done(term: bool, trunc: bool, life_lost: bool, life_loss_done: bool) -> float:
    """1.0 where GAE stops bootstrapping: game over, the step cap (rare: a truncation is treated
    as a termination here), and with --life-loss-done a lost life, while the game itself goes on."""
    return float(term or trunc or (life_loss_done and life_lost))


def learning_rate_at(update: int, num_updates: int, lr0: float) -> float:
    """Linear decay from lr0 at update 1 to lr0 / num_updates at the last update of the run."""
    return lr0 * (1.0 - (update - 1.0) / num_updates)


# fields a resumed run may change: they do not touch the training (a longer --total-timesteps may
# differ too)
RESUME_IGNORES = ("resume", "threads", "cpu_budget_s", "ship", "out_dir", "record_only", "run_dir",
                  "evaluate_policy")
VALIDATION_SEED = 2_000_000  # periodic evaluations play seeds seed + this + i
WINDOW = 20  # training games in the moving mean of the progress line


def read_run_checkpoint(path: Path) -> dict:
    """runfiles.load_checkpoint plus the check that it is an atari_expert.py run."""
    ck = load_checkpoint(path)
    if not isinstance(ck, dict) or any(k not in ck for k in ("agent", "update", "envs")):
        raise UsageError(f"{path} is not an atari_expert.py checkpoint with its games' state; "
                         "start a new --run-dir")
    return ck


def load_agent(path: Path, n_actions: int, frame_stack: int) -> Agent:
    agent = Agent(n_actions, frame_stack)
    try:
        agent.load_state_dict(torch.load(path, weights_only=True))
    except Exception as e:
        raise UsageError(f"{path} holds no {n_actions}-action policy for {frame_stack} stacked "
                         f"frames ({type(e).__name__})") from None
    return agent


# ---------------------------------------------------------------- demonstrations
def play_trajectories(agent: Agent, args: Args, first_seed: int | None = None,
                      n: int | None = None) -> list[dict]:
    """Stochastic policy on `n` episodes of seeds first_seed + i (default: the final evaluation's,
    seed + 1e6 + i, --num-trajectories of them), one dict per episode. torch's RNG is seeded from
    first_seed inside a fork, so two policies see the same draws and the caller's RNG is
    untouched."""
    first_seed = args.seed + 1_000_000 if first_seed is None else first_seed
    trajs = []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(first_seed)
        for i in range(args.num_trajectories if n is None else n):
            trajs.append(play_episode(agent, args, first_seed + i))
            print(f"trajectory {i}: return {trajs[-1]['ret']:.1f}, "
                  f"{len(trajs[-1]['actions'])} steps", flush=True)
    return trajs


def play_episode(agent: Agent, args: Args, seed: int) -> dict:
    env = StackedEnv(args.game, seed, args.frame_stack)
    obs, done, truncated = env.reset(), False, False
    while not done:
        with torch.no_grad():
            logits, _ = agent(torch.as_tensor(obs)[None])
        a = int(torch.distributions.Categorical(logits=logits).sample())
        obs, _, term, trunc = env.step(a)
        truncated = trunc or len(env.actions) >= args.max_trajectory_steps
        done = term or truncated
    return dict(
        frames=np.stack(env.frames).astype(np.uint8),
        actions=np.asarray(env.actions, np.int64),
        rewards=np.asarray(env.rewards, np.float32),
        terminated=np.bool_(not truncated),
        ret=env.ret,
    )


def write_trajectories(trajs: list[dict], gdir: Path, game: str, n_actions: int) -> None:
    gdir.mkdir(parents=True, exist_ok=True)
    for i, t in enumerate(trajs):
        tmp = gdir / f"traj_{i:02d}.tmp.npz"
        np.savez_compressed(tmp, frames=t["frames"], actions=t["actions"], rewards=t["rewards"],
                            terminated=t["terminated"], game=np.str_(game),
                            n_actions=np.int64(n_actions), obs_pipeline=np.str_(OBS_PIPELINE))
        os.replace(tmp, gdir / f"traj_{i:02d}.npz")
    # a longer earlier set must not mix in
    for stale in sorted(gdir.glob("traj_*.npz"))[len(trajs):]:
        stale.unlink()


def manifest_entry(trajs, args: Args, steps: int, cpu_s: float, cmd: str, num_updates: int) -> dict:
    rets = np.array([t["ret"] for t in trajs])
    return {
        "env_id": f"ALE/{args.game}-v5",
        "algorithm": "PPO (CleanRL ppo_atari hyper-parameters, Nature-CNN on 4x64x64 grayscale)",
        "agent_steps": steps,
        "frames": steps * 4,
        "train_cpu_seconds": round(cpu_s, 1),
        "learning_rate_schedule":
            f"linear from {args.learning_rate:g} to 0 over {num_updates} updates",
        "seed": args.seed,
        "num_trajectories": len(trajs),
        "evaluation_seeds": [args.seed + 1_000_000 + i for i in range(len(trajs))],
        "trajectory_lengths": [int(len(t["actions"])) for t in trajs],
        "return_mean": float(rets.mean()),
        "return_std": float(rets.std()),
        "returns": rets.tolist(),
        "paper_expert_return": list(PAPER_EXPERT_RETURN[args.game]),
        "paper_expert_algorithm": "Dreamer-v2, 400k frames",
        "observation_pipeline": OBS_PIPELINE,
        "observation": "64x64 grayscale uint8, one (max-pooled) frame per agent step; "
        "frames[t] is the observation before actions[t], frames has len(actions)+1 rows",
        "command": cmd,
        "args": dataclasses.asdict(args),
        "files": "traj_00..NN.npz (demonstrations), ppo_agent.pt (policy weights)",
    }


def ship(trajs: list[dict], entry: dict, args: Args, n_actions: int, agent: Agent,
         run_progress: Path | None) -> bool:
    """Replace the shipped expert if this one beats it on the same episodes; returns whether it
    did."""
    out = ROOT / args.out_dir  # an absolute out_dir replaces ROOT
    gdir = out / f"{args.game}-v5"
    manifest_path = out / "manifest.json"
    manifest = read_manifest(manifest_path)
    current = manifest.get(args.game)
    if current is not None and (gdir / "ppo_agent.pt").exists():
        if current.get("observation_pipeline") == OBS_PIPELINE:
            shipped_agent = load_agent(gdir / "ppo_agent.pt", n_actions, args.frame_stack)
            replayed = play_trajectories(shipped_agent, args)
            shipped_mean = float(np.mean([t["ret"] for t in replayed]))
            if entry["return_mean"] <= shipped_mean:
                print(f"not shipped: {entry['return_mean']:.1f} does not beat the shipped "
                      f"expert's {shipped_mean:.1f} on the same {len(trajs)} episodes")
                return False
            entry["replaced_return_same_episodes"] = shipped_mean
        kept = ("agent_steps", "return_mean", "return_std", "command", "observation_pipeline")
        entry["replaces"] = {k: current[k] for k in kept if k in current}
    write_trajectories(trajs, gdir, args.game, n_actions)
    # the policy that played them (about 1.4 MB)
    torch.save(agent.state_dict(), gdir / "ppo_agent.pt")
    if run_progress is not None:
        shutil.copyfile(run_progress, gdir / "train_progress.csv")
    if (gdir / "train_progress.csv").exists():
        entry["files"] += ", train_progress.csv (training episodes)"
    manifest[args.game] = entry
    tmp = manifest_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, manifest_path)
    print(f"shipped {len(trajs)} trajectories to {gdir}: return {entry['return_mean']:.1f} +- "
          f"{entry['return_std']:.1f}")
    return True


def read_manifest(path: Path) -> dict:
    """The shipped experts' manifest.json ({} where there is none yet); a UsageError when it is
    no JSON object of entries."""
    if not path.exists():
        return {}
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UsageError(f"{path} is not a readable manifest ({type(e).__name__}); repair it or "
                         "choose another --out-dir") from None
    if not isinstance(manifest, dict):
        raise UsageError(f"{path} holds no manifest entries; repair it or choose another "
                         "--out-dir")
    return manifest


def check_ship_target(args: Args) -> None:
    """Before any training: --ship can write its files under --out-dir."""
    out = ROOT / args.out_dir
    check_writable_dir(out / f"{args.game}-v5", "--out-dir")
    read_manifest(out / "manifest.json")


def training_of_shipped_weights(weights: Path, args: Args) -> dict:
    """The training record of the shipped expert when `weights` are its ppo_agent.pt (same bytes),
    else unknown training fields."""
    out = ROOT / args.out_dir
    shipped = out / f"{args.game}-v5" / "ppo_agent.pt"
    manifest_path = out / "manifest.json"
    unknown = dict(agent_steps=None, frames=None, train_cpu_seconds=None,
                   learning_rate_schedule=None)
    if (not (shipped.exists() and manifest_path.exists())
            or shipped.read_bytes() != weights.read_bytes()):
        return unknown
    record = read_manifest(manifest_path).get(args.game, {})
    keep = ("agent_steps", "frames", "train_cpu_seconds", "learning_rate_schedule", "seed")
    return dict(unknown, **{k: record[k] for k in keep if k in record},
                training_command=record.get("training_command", record.get("command")))


# ---------------------------------------------------------------- main
def check_args(args: Args) -> None:
    """Refuse bad arguments before anything is written."""
    if args.game not in PAPER_EXPERT_RETURN:
        raise UsageError(f"unknown game {args.game!r}; "
                         f"choose one of {', '.join(PAPER_EXPERT_RETURN)}")
    check_positive(args, ("num_envs", "num_steps", "num_trajectories", "max_trajectory_steps",
                          "total_timesteps", "update_epochs", "num_minibatches",
                          "checkpoint_every", "frame_stack", "eval_episodes"))
    check_threads(args.threads)
    check_seed(args.seed)
    check_numbers(args)
    if args.record_only is not None and args.resume:
        raise UsageError("--record-only plays a saved policy; it takes no --resume")
    if args.eval_every < 0:
        raise UsageError(f"--eval-every must be >= 0 (0: never), got {args.eval_every}")
    if args.evaluate_policy == "best" and (args.eval_every == 0 or args.record_only is not None):
        raise UsageError("--evaluate-policy best needs the periodic evaluations of --eval-every N "
                         "(and no --record-only)")


def check_numbers(args: Args) -> None:
    """The float flags within their meaningful ranges, and a rollout that fits in memory."""
    # a clip of 0 freezes the policy; a vf-coef of 0 leaves GAE an untrained critic
    check_positive(args, ("learning_rate", "clip_coef", "vf_coef", "max_grad_norm"))
    for name in ("gamma", "gae_lambda", "clip_coef"):
        check_range(args, name, 0.0, 1.0)
    if not (args.ent_coef >= 0 and math.isfinite(args.ent_coef)):
        raise UsageError(f"--ent-coef must be a finite number >= 0, got {args.ent_coef}")
    if not args.cpu_budget_s > 0:  # inf: no CPU budget
        raise UsageError(f"--cpu-budget-s must be > 0 (inf: no limit), got {args.cpu_budget_s}")
    # the uint8 rollout, one float32 minibatch of it, and the network with its gradients and
    # Adam's moments (its first layer grows with --frame-stack)
    frames = args.num_envs * args.num_steps * args.frame_stack
    network = BYTES_PER_PARAMETER * Agent.parameter_count(MAX_ACTIONS, args.frame_stack)
    check_memory(frames * 64 * 64 * (1 + 4 / args.num_minibatches) + network,
                 f"--num-envs {args.num_envs} --num-steps {args.num_steps} "
                 f"--frame-stack {args.frame_stack}")


def record_policy(args: Args, run_dir: Path, cmd: str) -> None:
    """--record-only: the episodes played by the saved weights, no training."""
    if not Path(args.record_only).is_file():
        raise UsageError(f"--record-only {args.record_only} is not a file")
    if (run_dir / "trajectories").exists():
        raise UsageError(f"{run_dir / 'trajectories'} exists; choose another --run-dir")
    n_actions = int(make_env(args.game, args.seed).action_space.n)
    agent = load_agent(Path(args.record_only), n_actions, args.frame_stack)
    trajs = play_trajectories(agent, args)
    write_trajectories(trajs, run_dir / "trajectories", args.game, n_actions)
    entry = manifest_entry(trajs, args, 0, 0.0, cmd, 0)
    entry.update(training_of_shipped_weights(Path(args.record_only), args),
                 recorded_with=str(args.record_only))
    finish(trajs, entry, args, n_actions, agent, run_dir)


def checkpoint_to_resume(args: Args, run_dir: Path, ckpt_path: Path) -> dict | None:
    """The checkpoint that --resume continues (None for a fresh run), once it is known that these
    arguments may continue it."""
    has_checkpoint = ckpt_path.exists() or previous_path(ckpt_path).exists()
    if args.resume and not has_checkpoint:
        raise UsageError(f"--resume given but {ckpt_path} does not exist")
    if not args.resume and has_checkpoint:
        raise UsageError(f"{ckpt_path} exists; pass --resume to continue it or choose another "
                         "--run-dir")
    if not args.resume and run_dir.is_dir() and any(run_dir.iterdir()):
        raise UsageError(f"{run_dir} already holds another run's files (and no checkpoint to "
                         "resume); choose another --run-dir")
    if not args.resume:
        return None
    remove_stale_tmp(run_dir)
    ck = read_run_checkpoint(ckpt_path)
    if ck.get("obs_pipeline") != OBS_PIPELINE:
        raise UsageError(f"{ckpt_path} was trained through another observation pipeline; "
                         "start a new --run-dir")
    defaults = {f.name: f.default for f in dataclasses.fields(Args)}
    changed, _ = check_resume_args(ck.get("args", {}), dataclasses.asdict(args),
                                   ignore=RESUME_IGNORES, defaults=defaults)
    if changed:
        raise UsageError(f"--resume with different {flag_names(changed)} than {ckpt_path} was "
                         "written with; only a longer budget may differ")
    return ck


def batch_sizes(args: Args) -> tuple[int, int, int]:
    """(batch, minibatch, updates of the whole run) in agent steps and updates."""
    batch_size = args.num_envs * args.num_steps
    minibatch = max(1, batch_size // args.num_minibatches)
    return batch_size, minibatch, max(1, args.total_timesteps // batch_size)


@dataclasses.dataclass
class Learner:
    """What a checkpoint saves besides the arguments and the RNG states."""
    envs: list[StackedEnv]
    n_actions: int
    agent: Agent
    optimizer: torch.optim.Optimizer
    global_step: int
    update: int
    cpu_used: float
    commands: list[str]  # the start and each resume, in order: the training command
    recent: list[float]  # the last WINDOW training games' returns
    best: dict  # the best periodic evaluation so far
    next_obs: torch.Tensor | None = None  # where the next rollout starts; None before the first
    next_done: torch.Tensor | None = None


def start_training(args: Args, cmd: str, ck: dict | None, run_dir: Path) -> Learner:
    """Seeded envs, network and optimiser; with a checkpoint, its state and RNG draws restored."""
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    envs = [StackedEnv(args.game, args.seed + i, args.frame_stack, keep_frames=False)
            for i in range(args.num_envs)]
    n_actions = int(envs[0].env.action_space.n)
    agent = Agent(n_actions, args.frame_stack)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    run = Learner(envs, n_actions, agent, optimizer, global_step=0, update=0, cpu_used=0.0,
                  commands=[cmd], recent=[],
                  best=dict(return_mean=float("-inf"), global_step=None, agent=None))
    if ck is not None:
        resume_training(run, ck, args, run_dir)
    return run


def resume_training(run: Learner, ck: dict, args: Args, run_dir: Path) -> None:
    """Restore the checkpoint into `run` and cut the logs back to its step."""
    run.agent.load_state_dict(ck["agent"])
    run.optimizer.load_state_dict(ck["optimizer"])
    run.global_step, run.update, run.cpu_used = ck["global_step"], ck["update"], ck["cpu_used"]
    random.setstate(ck["py_rng"])
    np.random.set_state(ck["np_rng"])
    torch.set_rng_state(ck["torch_rng"])
    for e, state in zip(run.envs, ck["envs"]):
        e.load(state)
    run.next_obs, run.next_done = ck["next_obs"], ck["next_done"]
    run.recent = ck.get("recent", [])
    run.best = ck.get("best", run.best)
    run.commands = ck.get("commands", ["(the first command was not recorded)"]) + run.commands
    if args.total_timesteps != ck["args"]["total_timesteps"]:
        print(f"resume: budget extended from {ck['args']['total_timesteps']} to "
              f"{args.total_timesteps} agent steps; the learning rate now decays to 0 at "
              f"update {batch_sizes(args)[2]}")
    truncate_csv(run_dir / "progress.csv", run.global_step)
    truncate_csv(run_dir / "evaluations.csv", run.global_step)
    print(f"resumed at step {run.global_step} (update {run.update}, {run.cpu_used:.0f} CPU s used)")


def save_checkpoint(run: Learner, args: Args, cpu_now: float, path: Path) -> None:
    atomic_save(dict(agent=run.agent.state_dict(), optimizer=run.optimizer.state_dict(),
                     global_step=run.global_step, update=run.update, cpu_used=cpu_now,
                     py_rng=random.getstate(), np_rng=np.random.get_state(),
                     torch_rng=torch.get_rng_state(), envs=[e.state() for e in run.envs],
                     next_obs=run.next_obs, next_done=run.next_done,
                     args=dataclasses.asdict(args), obs_pipeline=OBS_PIPELINE, recent=run.recent,
                     best=run.best, commands=run.commands), path)


def rollout_buffers(args: Args) -> dict[str, torch.Tensor]:
    """Storage of one rollout: num_steps rows of num_envs."""
    shape = (args.num_steps, args.num_envs)
    return dict(obs=torch.zeros(shape + (args.frame_stack, 64, 64), dtype=torch.uint8),
                act=torch.zeros(shape, dtype=torch.long), logp=torch.zeros(shape),
                rew=torch.zeros(shape), done=torch.zeros(shape), val=torch.zeros(shape))


def collect_rollout(run: Learner, args: Args, buf: dict, next_obs: torch.Tensor,
                    next_done: torch.Tensor, writer, cpu_start: float):
    """num_steps steps of every env into `buf`; finished games go to progress.csv and are reset.
    Returns the (observation, done) the next rollout starts from."""
    for step in range(args.num_steps):
        run.global_step += args.num_envs
        buf["obs"][step], buf["done"][step] = next_obs, next_done
        with torch.no_grad():
            logits, value = run.agent(next_obs)
        dist = torch.distributions.Categorical(logits=logits)
        action = dist.sample()
        buf["act"][step], buf["logp"][step], buf["val"][step] = action, dist.log_prob(action), value
        obs_list, dones = [], []
        for i, e in enumerate(run.envs):
            o, r, term, trunc = e.step(int(action[i]))
            buf["rew"][step, i] = float(np.sign(r))
            if term or trunc:
                writer.writerow([run.global_step, round(time.process_time() - cpu_start, 1), e.ret,
                                 len(e.actions)])
                run.recent = (run.recent + [e.ret])[-WINDOW:]
                o = e.reset()
            dones.append(training_done(term, trunc, e.life_lost, args.life_loss_done))
            obs_list.append(o)
        next_obs, next_done = torch.as_tensor(np.stack(obs_list)), torch.tensor(dones)
    return next_obs, next_done


def advantages(agent: Agent, args: Args, buf: dict, next_obs: torch.Tensor,
               next_done: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE advantages and the value targets (advantage + value) of the rollout in `buf`."""
    rew, val, done = buf["rew"], buf["val"], buf["done"]
    with torch.no_grad():
        _, next_value = agent(next_obs)
        adv = torch.zeros_like(rew)
        last = torch.zeros(args.num_envs)
        for t in reversed(range(args.num_steps)):
            nonterminal = 1.0 - (next_done if t == args.num_steps - 1 else done[t + 1])
            nv = next_value if t == args.num_steps - 1 else val[t + 1]
            delta = rew[t] + args.gamma * nv * nonterminal - val[t]
            last = delta + args.gamma * args.gae_lambda * nonterminal * last
            adv[t] = last
        return adv, adv + val


def ppo_update(run: Learner, args: Args, buf: dict, adv: torch.Tensor, ret: torch.Tensor) -> None:
    """--update-epochs epochs of clipped-PPO minibatch steps over the rollout."""
    batch_size, minibatch, _ = batch_sizes(args)
    b_obs = buf["obs"].reshape(-1, args.frame_stack, 64, 64)
    b_act, b_logp = buf["act"].reshape(-1), buf["logp"].reshape(-1)
    b_adv, b_ret = adv.reshape(-1), ret.reshape(-1)
    for _ in range(args.update_epochs):
        perm = torch.randperm(batch_size)
        for s in range(0, batch_size, minibatch):
            idx = perm[s : s + minibatch]
            logits, v = run.agent(b_obs[idx])
            dist = torch.distributions.Categorical(logits=logits)
            ratio = (dist.log_prob(b_act[idx]) - b_logp[idx]).exp()
            a = b_adv[idx]
            a = (a - a.mean()) / (a.std() + 1e-8)
            clipped = ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)
            pg = torch.max(-a * ratio, -a * clipped).mean()
            vloss = 0.5 * ((v - b_ret[idx]) ** 2).mean()
            loss = pg + args.vf_coef * vloss - args.ent_coef * dist.entropy().mean()
            run.optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(run.agent.parameters(), args.max_grad_norm)
            run.optimizer.step()


def print_progress(run: Learner, args: Args, cpu_now: float, sps: float, t0: float,
                   cpu_start_run: float) -> None:
    mean_ret = np.mean(run.recent) if run.recent else float("nan")
    # the run stops at whichever comes first: the step budget or the CPU budget, here at the
    # CPU seconds per wall second this process has used since it started or resumed
    cpu_per_s = (time.process_time() - cpu_start_run) / max(time.time() - t0, 1e-9)
    eta = min((args.total_timesteps - run.global_step) / max(sps, 1e-9),
              (args.cpu_budget_s - cpu_now) / max(cpu_per_s, 1e-9))
    print(f"step {run.global_step}/{args.total_timesteps} upd {run.update} "
          f"cpu {cpu_now:.0f}/{args.cpu_budget_s:.0f}s SPS {sps:.0f} "
          f"ETA {max(eta, 0) / 60:.0f} min return(last{WINDOW}) {mean_ret:.1f}", flush=True)


def train(run: Learner, args: Args, run_dir: Path, ckpt_path: Path) -> float:
    """PPO updates until the step or the CPU budget is spent, logging the training games to
    progress.csv; returns the CPU seconds the run has used in all."""
    num_updates = batch_sizes(args)[2]
    cpu_start = time.process_time() - run.cpu_used
    csv_path = run_dir / "progress.csv"
    new_csv = not csv_path.exists()
    with open(csv_path, "a", newline="") as csv_file:
        writer = csv.writer(csv_file)
        if new_csv:
            writer.writerow(["global_step", "cpu_s", "episode_return", "episode_length"])
        buf = rollout_buffers(args)
        if run.next_obs is None:  # a resumed run goes on with the games under way
            run.next_obs = torch.as_tensor(np.stack([e.reset() for e in run.envs]))
            run.next_done = torch.zeros(args.num_envs)
        t0, step0, cpu_start_run = time.time(), run.global_step, time.process_time()
        while run.update < num_updates and time.process_time() - cpu_start < args.cpu_budget_s:
            run.update += 1
            run.optimizer.param_groups[0]["lr"] = learning_rate_at(run.update, num_updates,
                                                                   args.learning_rate)
            run.next_obs, run.next_done = collect_rollout(run, args, buf, run.next_obs,
                                                          run.next_done, writer, cpu_start)
            adv, ret = advantages(run.agent, args, buf, run.next_obs, run.next_done)
            ppo_update(run, args, buf, adv, ret)
            csv_file.flush()
            cpu_now = time.process_time() - cpu_start
            sps = (run.global_step - step0) / max(time.time() - t0, 1e-9)
            if args.eval_every and run.update % args.eval_every == 0:
                run.best = periodic_evaluation(run.agent, args, run_dir / "evaluations.csv",
                                               run.global_step, cpu_now, run.best)
            print_progress(run, args, cpu_now, sps, t0, cpu_start_run)
            if run.update % args.checkpoint_every == 0:
                save_checkpoint(run, args, cpu_now, ckpt_path)
        cpu_total = time.process_time() - cpu_start
        save_checkpoint(run, args, cpu_total, ckpt_path)
    return cpu_total


def final_policy(run: Learner, args: Args) -> dict:
    """Load the policy that plays the final episodes into run.agent (--evaluate-policy); returns
    which one it is."""
    if args.evaluate_policy == "best" and run.best["agent"] is None:
        print("warning: no periodic evaluation was played; the last policy plays the episodes",
              file=sys.stderr)
    elif args.evaluate_policy == "best":
        run.agent.load_state_dict(run.best["agent"])
        print(f"evaluating the policy of the best periodic evaluation: "
              f"{run.best['return_mean']:.1f} at step {run.best['global_step']}")
        return dict(policy="best", global_step=run.best["global_step"],
                    validation_return=run.best["return_mean"])
    return dict(policy="last", global_step=run.global_step)


def main(args: Args) -> None:
    check_args(args)
    set_threads(args.threads)
    name = f"{args.game}__seed{args.seed}"
    run_dir = check_writable_dir(Path(args.run_dir or ROOT / "runs" / "atari_expert" / name))
    ckpt_path = run_dir / "checkpoint.pt"
    cmd = "python atari_expert.py " + " ".join(sys.argv[1:])
    if args.ship:
        check_ship_target(args)
    if args.record_only is not None:
        record_policy(args, run_dir, cmd)
        return
    ck = checkpoint_to_resume(args, run_dir, ckpt_path)
    run_dir.mkdir(parents=True, exist_ok=True)
    if ck is None:
        (run_dir / "args.json").write_text(json.dumps(dataclasses.asdict(args), indent=2) + "\n")

    run = start_training(args, cmd, ck, run_dir)
    cpu_total = train(run, args, run_dir, ckpt_path)
    torch.save(run.agent.state_dict(), run_dir / "agent.pt")
    if run.best["agent"] is not None:
        torch.save(run.best["agent"], run_dir / "best_agent.pt")
    print(f"training stopped at {run.global_step} agent steps, {cpu_total:.0f} CPU s")

    played = final_policy(run, args)
    trajs = play_trajectories(run.agent, args)
    write_trajectories(trajs, run_dir / "trajectories", args.game, run.n_actions)
    entry = manifest_entry(trajs, args, run.global_step, cpu_total, cmd, batch_sizes(args)[2])
    entry["training_command"] = "; then ".join(run.commands)
    entry["evaluated_policy"] = played
    finish(trajs, entry, args, run.n_actions, run.agent, run_dir)


def periodic_evaluation(agent: Agent, args: Args, path: Path, global_step: int, cpu_s: float,
                        best: dict) -> dict:
    """Play the validation games, log them to `path`, and return `best` updated with this policy if
    it scores higher."""
    played = play_trajectories(agent, args, args.seed + VALIDATION_SEED, args.eval_episodes)
    rets = [t["ret"] for t in played]
    mean = float(np.mean(rets))
    new = not path.exists()
    with open(path, "a", newline="") as fh:
        writer = csv.writer(fh)
        if new:
            writer.writerow(["global_step", "cpu_s", "return_mean", "returns"])
        writer.writerow([global_step, round(cpu_s, 1), mean, " ".join(f"{r:g}" for r in rets)])
    print(f"periodic evaluation at step {global_step}: {mean:.1f} over {len(rets)} games "
          f"(best so far {max(best['return_mean'], mean):.1f})", flush=True)
    if mean > best["return_mean"]:
        return dict(return_mean=mean, global_step=global_step,
                    agent={k: v.clone() for k, v in agent.state_dict().items()})
    return best


def finish(trajs, entry: dict, args: Args, n_actions: int, agent: Agent, run_dir: Path) -> None:
    """Record the evaluation beside the run's trajectories; ship when asked."""
    (run_dir / "trajectories" / "entry.json").write_text(json.dumps(entry, indent=2) + "\n")
    print(f"evaluation: {entry['return_mean']:.1f} +- {entry['return_std']:.1f} over {len(trajs)} "
          f"episodes (trajectories in {run_dir / 'trajectories'})")
    if args.ship:
        progress = run_dir / "progress.csv"
        ship(trajs, entry, args, n_actions, agent,
             progress if args.record_only is None and progress.exists() else None)
    else:
        print("not shipped (pass --ship to replace the shipped expert if this one beats it)")


def cli(argv: list[str] | None = None) -> int:
    """Entry point: bad input -> one line on stderr and exit status 2."""
    return run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
