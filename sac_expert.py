"""SAC expert for the (stochastic) MuJoCo tasks, CleanRL-style, correct on gymnasium 1.x.

    python sac_expert.py --env-id Hopper-v4 --noise-std 0.5 --total-timesteps 300000
    python sac_expert.py --env-id Hopper-v4 --noise-std 0.5 --total-timesteps 500000 --resume --ship
    python sac_expert.py --env-id HalfCheetah-v4 --noise-std 0 --total-timesteps 800000 \
        --warm-start runs/experts/HalfCheetah-v4__std0__seed1/warm.pt --run-dir
        runs/experts/cheetah_part2

Differences from cleanrl/sac_continuous_action.py that matter on gymnasium 1.x:
- one env, stepped by hand: a time-limit truncation stores the true final observation as s' and
  keeps bootstrapping (only `terminated` stops it); the env is reset after either.
- the dynamics noise (mujoco_demos.GaussianDynamicsNoise) is hidden from the agent: the buffer
  holds the action the actor chose.
- a full checkpoint (networks, optimisers, alpha, replay buffer, every RNG, the episode in progress
  with its MuJoCo state) every --checkpoint-every steps, through runfiles (digest, previous kept);
  --resume continues from it and reproduces the uninterrupted run exactly on the CPU.
- beside it, warm.pt: the networks, optimisers and alpha without the replay buffer (a few MB, small
  enough to keep where the full checkpoint is not); --warm-start continues from it in a new run
  directory, refilling an empty buffer with --learning-starts steps of the current policy before
  updating again. Not exact: the continued run has lost its buffer.
- the best actor by periodic evaluation is kept; with --ship it is evaluated at the end on
  --final-eval-episodes fresh episodes and replaces the expert in experts/ only if it beats that
  expert on the same episodes.
- --compile runs the whole SAC update as one torch.compile graph (eager if compilation fails).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import random
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import mujoco_demos as md
import runfiles as rf
from gradient_steps import MaybeCompiled, configure_compiler, gradient_step, make_adam
from mujoco_demos import env_state, set_env_state
from runfiles import UsageError, rng_states, run_cli, set_rng_states


@dataclasses.dataclass
class Args:
    env_id: str = "Hopper-v4"
    """one of the five MuJoCo v4 tasks"""
    noise_std: float = 0.5
    """std of the agent-unknown dynamics noise (0 = deterministic)"""
    noise_mode: md.NoiseMode = "action"
    """where the noise enters (see mujoco_demos.GaussianDynamicsNoise)"""
    seed: int = 1
    """seed of torch, numpy, python and the env"""
    total_timesteps: int = 300_000
    """environment steps to train for"""
    buffer_size: int = 1_000_000
    """replay buffer capacity"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """target smoothing coefficient"""
    batch_size: int = 256
    """minibatch size"""
    learning_starts: int = 5_000
    """uniform random actions before learning starts"""
    policy_lr: float = 3e-4
    """actor learning rate"""
    q_lr: float = 1e-3
    """critic learning rate"""
    policy_frequency: int = 2
    """actor updates every this many steps (delayed, TD3-style, as in CleanRL)"""
    hidden: int = 256
    """hidden width of actor and critics"""
    alpha: float = 0.2
    """entropy coefficient when not autotuned"""
    autotune: bool = True
    """tune the entropy coefficient towards the target entropy -|A|"""
    eval_every: int = 5_000
    """evaluate the deterministic policy every this many steps"""
    eval_episodes: int = 10
    """episodes per periodic evaluation"""
    final_eval_episodes: int = 50
    """episodes (seeds 100000, 100001, ...) on which --ship compares the new and the shipped
    expert"""
    checkpoint_every: int = 10_000
    """full checkpoint every this many steps"""
    run_dir: str | None = None
    """where checkpoints and logs go (default runs/experts/<env>__std<s>__seed<seed>)"""
    resume: bool = False
    """continue from run_dir/checkpoint.pt"""
    warm_start: str | None = None
    """continue from another run's warm.pt (no replay buffer) in a new --run-dir"""
    ship: bool = False
    """at the end, replace experts/<env>__std<s>.pt if the best actor beats it"""
    threads: int = 1
    """torch CPU threads (0: every core; 1 lets two trainings share two cores)"""
    compile: bool = False
    """run the SAC update as one torch.compile graph"""


# flags that never change what a run computes: a resume may change them freely
RESUME_FREE = ("resume", "run_dir", "ship", "threads", "compile", "checkpoint_every",
               "final_eval_episodes", "warm_start")
# and those a warm start may change besides: the new run refills its own buffer and only has to go
# past the step it starts from
WARM_FREE = RESUME_FREE + ("seed", "buffer_size", "learning_starts", "total_timesteps")
FINAL_EVAL_SEED = 100_000
PERIODIC_EVAL_SEED = 10_000_000
BUFFER_FIELDS = ("obs", "next_obs", "actions", "rewards", "dones")


class SoftQNetwork(nn.Module):
    def __init__(self, obs_dim, act_dim, hidden):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim + act_dim, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, x, a):
        return self.net(torch.cat([x, a], 1))


class ReplayBuffer:
    """Flat numpy buffer; `dones` is `terminated` only (truncation still bootstraps)."""

    def __init__(self, capacity, obs_dim, act_dim):
        self.capacity, self.pos, self.full = capacity, 0, False
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, act_dim), np.float32)
        self.rewards = np.zeros((capacity, 1), np.float32)
        self.dones = np.zeros((capacity, 1), np.float32)

    def __len__(self):
        return self.capacity if self.full else self.pos

    def add(self, o, a, r, o2, d):
        i = self.pos
        (self.obs[i], self.actions[i], self.rewards[i], self.next_obs[i],
         self.dones[i]) = o, a, r, o2, d
        self.pos = (self.pos + 1) % self.capacity
        self.full = self.full or self.pos == 0

    def sample(self, n, rng):
        idx = rng.integers(0, len(self), n)
        return [torch.from_numpy(x[idx])
                for x in (self.obs, self.actions, self.rewards, self.next_obs, self.dones)]

    def state(self):
        n = len(self)
        return {"pos": self.pos, "full": self.full,
                **{k: getattr(self, k)[:n].copy() for k in BUFFER_FIELDS}}

    def load(self, s):
        n = len(s["obs"])
        if n > self.capacity:
            raise UsageError(f"the checkpoint's buffer holds {n} transitions, more than "
                             f"--buffer-size {self.capacity}")
        for k in BUFFER_FIELDS:
            getattr(self, k)[:n] = s[k]
        # a buffer saved exactly full continues in a larger one by appending, not by overwriting
        self.pos, self.full = (s["pos"], True) if n == self.capacity else (n, False)


# ----------------------------------------------------------------------------------------------
# Argument checks
# ----------------------------------------------------------------------------------------------
def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def memory_estimate(args: Args, obs_dim: int, act_dim: int) -> int:
    """Bytes the run holds: the replay buffer twice (it is copied into each checkpoint) plus five
    networks and Adam's two moments for three of them."""
    buffer = args.buffer_size * (2 * obs_dim + act_dim + 2) * 4
    per_net = (obs_dim + act_dim) * args.hidden + args.hidden * args.hidden + 2 * args.hidden
    return 2 * buffer + 11 * per_net * 4 + 8 * args.batch_size * args.hidden * 4


def available_memory() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def validate(args: Args) -> None:
    md.check_env_id(args.env_id)
    if not np.isfinite(args.noise_std) or args.noise_std < 0:
        raise UsageError(f"--noise-std must be a finite number >= 0, got {args.noise_std}")
    for name in ("total_timesteps", "batch_size", "eval_every", "checkpoint_every", "eval_episodes",
                 "final_eval_episodes", "hidden", "policy_frequency", "buffer_size"):
        if getattr(args, name) <= 0:
            raise UsageError(f"{flag(name)} must be positive, got {getattr(args, name)}")
    rf.check_seed(args.seed)
    if args.learning_starts < 0:
        raise UsageError(f"--learning-starts must be >= 0, got {args.learning_starts}")
    for name, lo, hi in (("gamma", 0.0, 1.0), ("tau", 0.0, 1.0)):
        v = getattr(args, name)
        if not (np.isfinite(v) and lo <= v <= hi) or (name == "tau" and v == 0):
            raise UsageError(f"{flag(name)} must be in {'(0, 1]' if name == 'tau' else '[0, 1]'}, "
                             f"got {v}")
    for name in ("policy_lr", "q_lr"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v > 0):
            raise UsageError(f"{flag(name)} must be a finite number > 0, got {v}")
    if not (np.isfinite(args.alpha) and args.alpha >= 0):
        raise UsageError(f"--alpha must be a finite number >= 0, got {args.alpha}")
    if args.resume and args.warm_start:
        raise UsageError("--resume continues this --run-dir, --warm-start starts a new one from "
                         "warm.pt: pass one")
    cores = os.cpu_count() or 1
    if args.threads < 0:
        raise UsageError(f"--threads must be >= 0 (0: every core), got {args.threads}")
    if args.threads > cores:
        raise UsageError(f"--threads {args.threads} exceeds the {cores} CPU cores of this machine")


def check_memory(args: Args, obs_dim: int, act_dim: int) -> None:
    need, have = memory_estimate(args, obs_dim, act_dim), available_memory()
    if have is not None and need > have:
        raise UsageError(f"--buffer-size {args.buffer_size} and --hidden {args.hidden} need about "
                         f"{need / 2**30:.1f} GiB, {have / 2**30:.1f} GiB is available; lower them")


def command_line(args: Args, with_run_dir: bool = False) -> str:
    """The command that reproduces this run: every flag that differs from its default (and
    --run-dir, which a later --warm-start names, when asked)."""
    parts = ["python", "sac_expert.py", "--env-id", args.env_id, "--noise-std",
             f"{args.noise_std:g}", "--seed", str(args.seed), "--total-timesteps",
             str(args.total_timesteps)]
    shown = {"env_id", "noise_std", "seed", "total_timesteps", "resume", "run_dir", "ship"}
    for f in dataclasses.fields(Args):
        value = getattr(args, f.name)
        if f.name in shown or value == f.default:
            continue
        if isinstance(value, bool):
            parts.append(flag(f.name) if value else "--no-" + f.name.replace("_", "-"))
        else:
            parts += [flag(f.name), f"{value:g}" if isinstance(value, float) else str(value)]
    if with_run_dir and args.run_dir:
        parts += ["--run-dir", args.run_dir]
    return shlex.join(parts)


# ----------------------------------------------------------------------------------------------
# SAC update (pure functions of their inputs, so the same code runs eagerly or compiled)
# ----------------------------------------------------------------------------------------------
def critic_loss(actor, qf1, qf2, qf1_t, qf2_t, o, a, r, o2, d, eps2, alpha, gamma: float):
    """Soft Bellman error of both critics against the clipped double-Q target."""
    with torch.no_grad():
        a2, logp2, _ = actor.sample(o2, eps2)
        q_next = torch.min(qf1_t(o2, a2), qf2_t(o2, a2)) - alpha * logp2
        target = r + (1 - d) * gamma * q_next
    return F.mse_loss(qf1(o, a), target) + F.mse_loss(qf2(o, a), target)


def actor_loss(actor, qf1, qf2, q1_params, q2_params, o, eps, alpha):
    """alpha log pi(a|s) - min Q(s, a), a ~ pi(.|s) reparameterised; the critics run on detached
    copies of their parameters (`q1_params`, `q2_params`), so no gradient of theirs is computed."""
    pi, logp, _ = actor.sample(o, eps)
    q1 = torch.func.functional_call(qf1, q1_params, (o, pi))
    q2 = torch.func.functional_call(qf2, q2_params, (o, pi))
    return (alpha * logp - torch.min(q1, q2)).mean()


def alpha_loss(actor, log_alpha, o, eps, target_entropy: float):
    """Temperature loss -alpha (log pi + target entropy), log pi from a fresh sample."""
    with torch.no_grad():
        _, logp, _ = actor.sample(o, eps)
    return (-log_alpha.exp() * (logp + target_entropy)).mean()


class SAC:
    """Actor, twin critics with targets, optimisers and the entropy temperature."""

    def __init__(self, args: Args, obs_dim: int, act_dim: int, low, high):
        self.args = args
        self.act_dim = act_dim
        self.actor = md.Actor(obs_dim, act_dim, low, high, args.hidden)
        self.qf1, self.qf2 = SoftQNetwork(obs_dim, act_dim,
                                          args.hidden), SoftQNetwork(obs_dim, act_dim, args.hidden)
        self.qf1_t, self.qf2_t = SoftQNetwork(obs_dim, act_dim, args.hidden), SoftQNetwork(
            obs_dim, act_dim, args.hidden)
        self.qf1_t.load_state_dict(self.qf1.state_dict())
        self.qf2_t.load_state_dict(self.qf2.state_dict())
        self.q_params = list(self.qf1.parameters()) + list(self.qf2.parameters())
        self.q_target_params = list(self.qf1_t.parameters()) + list(self.qf2_t.parameters())
        self.actor_params = list(self.actor.parameters())
        # eagerly, torch's unfused Adam (the recorded numbers); compiled, adam_step, equal to float
        # tolerance
        self.q_opt = make_adam(self.q_params, args.q_lr, fused=False)
        self.actor_opt = make_adam(self.actor_params, args.policy_lr, fused=False)
        self.target_entropy = -float(act_dim)
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.a_opt = make_adam([self.log_alpha], args.q_lr, fused=False)
        self.fixed_alpha = torch.tensor(args.alpha, dtype=torch.float32)
        if args.compile:
            configure_compiler()
        self.step = MaybeCompiled(self.step_fn, args.compile)  # the whole update, one graph

    def modules(self) -> dict:
        return {"actor": self.actor, "qf1": self.qf1, "qf2": self.qf2, "qf1_t": self.qf1_t,
                "qf2_t": self.qf2_t, "q_opt": self.q_opt, "actor_opt": self.actor_opt,
                "a_opt": self.a_opt}

    @staticmethod
    def detached(net: nn.Module) -> dict:
        return {k: v.detach() for k, v in net.named_parameters()}

    def alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp() if self.args.autotune else self.fixed_alpha

    def alpha_value(self) -> float:
        return self.log_alpha.exp().item() if self.args.autotune else self.args.alpha

    def noise(self, batch: int) -> torch.Tensor:
        """The standard-normal draws of one policy sample, from torch's global generator."""
        return torch.empty(batch, self.act_dim).normal_()

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.actor.sample(torch.as_tensor(obs, dtype=torch.float32)[None],
                                 self.noise(1))[0][0].numpy()

    def update(self, batch, step: int) -> None:
        """One critic step; every policy_frequency steps, policy_frequency actor (and alpha)
        steps."""
        o = batch[0]
        actor_steps = self.args.policy_frequency if step % self.args.policy_frequency == 0 else 0
        noise = [self.noise(len(o))
                 for _ in range(1 + (2 if self.args.autotune else 1) * actor_steps)]
        self.step(*batch, noise, self.alpha(), actor_steps)

    def step_fn(self, o, act, r, o2, d, noise, alpha, actor_steps: int) -> None:
        a, noise = self.args, iter(noise)
        gradient_step(self.q_opt,
                      critic_loss(self.actor, self.qf1, self.qf2, self.qf1_t, self.qf2_t, o, act, r,
                                              o2, d, next(noise), alpha, a.gamma))
        for _ in range(actor_steps):
            gradient_step(self.actor_opt,
                          actor_loss(self.actor, self.qf1, self.qf2, self.detached(self.qf1),
                                                     self.detached(self.qf2), o, next(noise),
                                     alpha))
            if a.autotune:
                gradient_step(self.a_opt, alpha_loss(self.actor, self.log_alpha, o, next(noise),
                                                     self.target_entropy))
                alpha = self.alpha()
        with torch.no_grad():
            torch._foreach_mul_(self.q_target_params, 1 - a.tau)
            torch._foreach_add_(self.q_target_params, torch._foreach_mul(self.q_params, a.tau))


# ----------------------------------------------------------------------------------------------
# Main loop
# ----------------------------------------------------------------------------------------------
def load_networks(sac: SAC, ck: dict) -> None:
    """Networks, optimisers and alpha from a checkpoint or warm.pt."""
    for k, m in sac.modules().items():
        m.load_state_dict(ck[k])
    with torch.no_grad():
        sac.log_alpha.copy_(ck["log_alpha"])


def default_run_dir(args: Args) -> Path:
    return Path(f"runs/experts/{args.env_id}__std{args.noise_std:g}__seed{args.seed}")


def load_resume(args: Args, ckpt_path: Path, how: str = "--resume") -> dict:
    """The checkpoint (or warm.pt) to continue, after checking that the new arguments do not alter
    the run."""
    ck = rf.load_checkpoint(ckpt_path)
    stored = ck.get("args", {})
    defaults = {f.name: f.default for f in dataclasses.fields(Args)}
    ignore = RESUME_FREE if how == "--resume" else WARM_FREE
    changed, note = rf.check_resume_args(stored, dataclasses.asdict(args), ignore=ignore,
                                         defaults=defaults)
    if changed:
        raise UsageError(
            f"{how} with different {rf.flag_names(changed)} than {ckpt_path} was written with "
            f"({', '.join(f'{k}={stored.get(k, defaults.get(k))!r}' for k in changed)}); "
            "drop them or start a new --run-dir")
    if how == "--warm-start" and args.total_timesteps <= ck["step"]:
        raise UsageError(f"--total-timesteps {args.total_timesteps} is not beyond the {ck['step']} "
                         f"steps {ckpt_path} has trained")
    if note:
        print(note)
    return ck


@dataclasses.dataclass
class Progress:
    """What the loop carries from step to step, and what a checkpoint restores besides weights."""
    obs: np.ndarray
    update_from: int  # the first step that updates: after the buffer holds learning_starts rows
    commands: list  # what trained the networks, a warm start's sources first
    step: int = 0
    episodes: int = 0
    best_return: float = -np.inf
    ep_ret: float = 0.0


def check_run_dir(args: Args) -> tuple[Path, Path]:
    """The run folder and its checkpoint path, refused before anything is computed when a fresh
    run would overwrite a checkpoint, a resume has none, or the warm start is missing."""
    run_dir = rf.check_writable_dir(Path(args.run_dir) if args.run_dir else default_run_dir(args))
    if args.ship:
        rf.check_writable_dir(md.EXPERT_DIR, "experts dir")
    ckpt_path = run_dir / "checkpoint.pt"
    has_ckpt = ckpt_path.exists() or rf.previous_path(ckpt_path).exists()
    if has_ckpt and not args.resume:
        raise UsageError(f"{ckpt_path} exists: pass --resume to continue it or choose another "
                         "--run-dir")
    if not args.resume and run_dir.is_dir() and any(run_dir.iterdir()):
        raise UsageError(f"{run_dir} already holds another run's files; choose another --run-dir")
    if args.resume and not has_ckpt:
        raise UsageError(f"--resume given but {ckpt_path} does not exist")
    if args.warm_start and not Path(args.warm_start).is_file():
        raise UsageError(f"--warm-start {args.warm_start} is not a file")
    return run_dir, ckpt_path


def start(args: Args, sac, rb, env, rng, run_dir: Path, ck, warm) -> Progress:
    """A fresh run's first episode, a warm start's networks (its buffer refilled by the policy), or
    a resumed run's whole state, the episode in progress included."""
    env.action_space.seed(args.seed)
    obs, _ = env.reset(seed=args.seed)
    p = Progress(obs, args.learning_starts, [command_line(args, with_run_dir=True)])
    if warm is not None:
        load_networks(sac, warm)
        p.step, p.episodes, p.best_return = warm["step"], warm["episodes"], warm["best_return"]
        p.update_from, p.commands = p.step + args.learning_starts, warm["commands"] + p.commands
        source_best = Path(args.warm_start).parent / "best_actor.pt"
        if source_best.exists() and not (run_dir / "best_actor.pt").exists():
            shutil.copy2(source_best, run_dir / "best_actor.pt")  # --ship compares the whole chain
        env.action_space.seed(args.seed + p.episodes)
        p.obs, _ = env.reset(seed=args.seed + p.episodes)
        print(f"warm start from {args.warm_start} at step {p.step}: refilling the buffer for "
              f"{args.learning_starts} policy steps")
    if ck is not None:
        for stale in rf.remove_stale_tmp(run_dir):
            print(f"removed {stale.name}, left by an interrupted write")
        load_networks(sac, ck)
        rb.load(ck["buffer"])
        p.step, p.episodes, p.best_return = ck["step"], ck["episodes"], ck["best_return"]
        p.update_from, p.commands = ck["update_from"], ck["commands"]
        set_rng_states(rng, ck)
        p.obs, p.ep_ret = ck["episode"]["obs"], ck["episode"]["return"]
        set_env_state(env, ck["episode"]["env"])
        rf.truncate_csv(run_dir / "progress.csv", p.step)
        print(f"resumed {run_dir / 'checkpoint.pt'} at step {p.step}")
    return p


def save_checkpoint(args: Args, sac, rb, env, rng, p: Progress, step: int, run_dir: Path,
                    learned=None) -> None:
    """checkpoint.pt (everything --resume needs) and warm.pt (the networks, for --warm-start)."""
    weights = {**{k: m.state_dict() for k, m in sac.modules().items()},
               "log_alpha": sac.log_alpha.detach().clone(), "step": step, "episodes": p.episodes,
               "best_return": p.best_return, "commands": p.commands,
               "args": dataclasses.asdict(args)}
    rf.atomic_save({**weights, "buffer": rb.state(), "update_from": p.update_from,
                    "episode": {"obs": p.obs.copy(), "return": p.ep_ret, "env": env_state(env)},
                    **rng_states(rng),
                    **({} if learned is None else {"reward_rng": learned.rng_state})},
                   run_dir / "checkpoint.pt")
    rf.atomic_save(weights, run_dir / "warm.pt")


def periodic_evaluation(args: Args, sac, p: Progress, step: int, run_dir: Path, log, sps) -> None:
    """The deterministic policy on fresh episodes; the best actor so far kept as best_actor.pt."""
    rets = md.evaluate_actor(sac.actor, args.env_id, args.noise_std, args.eval_episodes,
                             seed=PERIODIC_EVAL_SEED + step, noise_mode=args.noise_mode)
    if rets.mean() > p.best_return:
        p.best_return = float(rets.mean())
        md.save_actor(sac.actor, run_dir / "best_actor.pt",
                      {"step": step, "eval10": p.best_return, "env_id": args.env_id,
                       "noise_std": args.noise_std})
    alpha = sac.alpha_value()
    log.writerow([step, "eval", rets.mean(), rets.std(), alpha, f"{sps:.1f}"])
    eta = (args.total_timesteps - step) / max(sps, 1e-9)
    print(f"{args.env_id} std {args.noise_std:g} step {step}/{args.total_timesteps}: eval "
          f"{rets.mean():.1f} +- {rets.std():.1f} (best {p.best_return:.1f}) alpha {alpha:.3f} "
          f"SPS {sps:.0f} ETA {eta / 60:.0f} min", flush=True)


def main(args: Args, learned=None) -> int:
    """SAC on the env reward, or on `learned` (learned_reward.py: a frozen reward called on each
    transition, its own RNG state kept in the checkpoint), the env's reward then only logged."""
    validate(args)
    run_dir, ckpt_path = check_run_dir(args)
    env = md.make_env(args.env_id, args.noise_std, args.noise_mode)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    check_memory(args, obs_dim, act_dim)
    ck = load_resume(args, ckpt_path) if args.resume else None
    warm = load_resume(args, Path(args.warm_start), "--warm-start") if args.warm_start else None
    run_dir.mkdir(parents=True, exist_ok=True)
    rf.lock_run_dir(run_dir)
    args_file = run_dir / "args.json"
    if not args_file.exists():  # the record of what the run was started with is never rewritten
        args_file.write_text(json.dumps(dataclasses.asdict(args), indent=2) + "\n")
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    sac = SAC(args, obs_dim, act_dim, env.action_space.low, env.action_space.high)
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim)
    p = start(args, sac, rb, env, rng, run_dir, ck, warm)
    if ck is not None and learned is not None:
        learned.rng_state = ck["reward_rng"]
    log_file = open(run_dir / "progress.csv", "a", newline="")
    log = csv.writer(log_file)
    if log_file.tell() == 0:
        log.writerow(["step", "kind", "return_mean", "return_std", "alpha", "sps"])
    t0, t0_step = time.time(), p.step
    learn_time, learn_steps = 0.0, 0  # the learning phase's steps and time (bench_speed.py)
    for global_step in range(p.step, args.total_timesteps):
        t_iter = time.perf_counter()
        # ---- act: uniform random warm-up (a warm start's policy acts from its first step), then a
        # sample from the squashed Gaussian ----
        action = env.action_space.sample() if global_step < args.learning_starts else sac.act(p.obs)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        # a truncated episode's next_obs is its real final observation: bootstrap from it
        # with a learned reward, SAC sees it alone: the env's reward is only logged
        r = reward if learned is None else learned(p.obs, action, next_obs, terminated)
        rb.add(p.obs, action, r, next_obs, float(terminated))
        p.ep_ret += reward
        if terminated or truncated:
            p.episodes += 1
            log.writerow([global_step + 1, "train", p.ep_ret, 0.0, sac.alpha_value(), ""])
            p.obs, _ = env.reset(seed=args.seed + p.episodes)
            p.ep_ret = 0.0
        else:
            p.obs = next_obs
        # ---- learn ----
        if global_step >= p.update_from:
            sac.update(rb.sample(args.batch_size, rng), global_step)
            learn_time, learn_steps = learn_time + time.perf_counter() - t_iter, learn_steps + 1
        step = global_step + 1
        if step % args.eval_every == 0:
            periodic_evaluation(args, sac, p, step, run_dir, log,
                                (step - t0_step) / (time.time() - t0))
            log_file.flush()
        if step % args.checkpoint_every == 0:
            log_file.flush()
            save_checkpoint(args, sac, rb, env, rng, p, step, run_dir, learned)
    log_file.close()
    final_step = max(p.step, args.total_timesteps)
    save_checkpoint(args, sac, rb, env, rng, p, final_step, run_dir, learned)
    timing = {"learning_steps": learn_steps, "learning_seconds": learn_time,
              "learning_sps": learn_steps / max(learn_time, 1e-9)}
    (run_dir / "timing.json").write_text(json.dumps(timing) + "\n")
    if args.ship:
        ship(args, run_dir, final_step, p.commands[:-1])
    return 0


def ship(args: Args, run_dir: Path, step: int, sources: list[str] = ()) -> bool:
    """Publish the best actor in experts/ if it beats the shipped one on the same fresh episodes;
    `sources` are the commands of the runs a warm start continued, named first in the entry's
    train_command."""
    best = run_dir / "best_actor.pt"
    if not best.exists():
        raise UsageError(f"no evaluated actor in {run_dir}: train past --eval-every first")
    name = md.expert_filename(args.env_id, args.noise_std)
    kind = md.read_manifest().get(name, {}).get("noise_mode", args.noise_mode)
    if (md.EXPERT_DIR / name).exists() and kind != args.noise_mode:
        raise UsageError(f"experts/{name} is a --noise-mode {kind} expert, and the runs that read "
                         f"it imitate that kind; a --noise-mode {args.noise_mode} expert is not "
                         "shipped over it (experts/ is unchanged)")
    actor, meta = md.load_actor(best)
    episodes = args.final_eval_episodes
    protocol = f"{episodes} episodes, seeds {FINAL_EVAL_SEED}..{FINAL_EVAL_SEED + episodes - 1}"
    rets = md.evaluate_actor(actor, args.env_id, args.noise_std, episodes, seed=FINAL_EVAL_SEED,
                             noise_mode=args.noise_mode)
    shipped = md.EXPERT_DIR / name
    if shipped.exists():
        old, _ = md.load_actor(shipped)
        old_rets = md.evaluate_actor(old, args.env_id, args.noise_std, episodes,
                                     seed=FINAL_EVAL_SEED, noise_mode=args.noise_mode)
        if rets.mean() <= old_rets.mean():
            print(f"not shipped: the new actor's return {rets.mean():.1f} does not beat the "
                  f"shipped experts/{name}'s {old_rets.mean():.1f} ({protocol}); experts/ is "
                  "unchanged")
            return False
    entry = {
        "env_id": args.env_id, "noise_std": args.noise_std, "noise_mode": args.noise_mode,
        "seed": args.seed, "trained_steps": step, "selected_at_step": meta["step"],
        "eval_episodes": len(rets),
        "eval_seeds": f"{FINAL_EVAL_SEED}..{FINAL_EVAL_SEED + len(rets) - 1}",
        "eval_return_mean": round(float(rets.mean()), 2),
        "eval_return_std": round(float(rets.std()), 2),
        "train_command": " && ".join(
            [*sources, command_line(dataclasses.replace(args, total_timesteps=step))]),
        "eval_command": f"python mujoco_demos.py evaluate --env-id {args.env_id} --noise-std "
                        f"{args.noise_std:g} --episodes {len(rets)}",
    }
    md.save_actor(actor, shipped, entry)
    md.update_manifest(name, entry)
    print(f"shipped experts/{name}: return {rets.mean():.1f} +- {rets.std():.1f} ({protocol})")
    return True


if __name__ == "__main__":
    sys.exit(run_cli(main, Args))
