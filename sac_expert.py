"""SAC expert for the (stochastic) MuJoCo tasks, CleanRL-style, correct on gymnasium 1.x.

    python sac_expert.py --env-id Hopper-v4 --noise-std 0.5 --total-timesteps 300000
    python sac_expert.py --env-id Hopper-v4 --noise-std 0.5 --total-timesteps 500000 --resume

Differences from cleanrl/sac_continuous_action.py that matter on gymnasium 1.x:
- one env, stepped by hand: a time-limit truncation stores the true final observation as s' and
  keeps bootstrapping (only `terminated` stops it); the env is reset after either.
- the dynamics noise (mujoco_demos.GaussianDynamicsNoise) is hidden from the agent: the buffer
  holds the action the actor chose.
- a full checkpoint (networks, optimisers, alpha, replay buffer, RNG states, counters) every
  --checkpoint-every steps, written atomically; --resume continues from it (a resumed run starts
  a fresh episode, so it is reproducible but not bit-identical to an uninterrupted one).
- the best actor by periodic evaluation is kept and, at the end, evaluated on 50 fresh episodes
  and shipped to experts/ with a manifest entry.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

import mujoco_demos as md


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
    """episodes for the final evaluation written to the manifest"""
    checkpoint_every: int = 10_000
    """full checkpoint every this many steps"""
    run_dir: str | None = None
    """where checkpoints and logs go (default runs/experts/<env>__std<s>__seed<seed>)"""
    resume: bool = False
    """continue from run_dir/checkpoint.pt"""
    ship: bool = True
    """copy the best actor to experts/ and update experts/manifest.json at the end"""
    threads: int = 1
    """torch CPU threads (1 lets two trainings share two cores)"""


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
        self.obs[i], self.actions[i], self.rewards[i], self.next_obs[i], self.dones[i] = o, a, r, o2, d
        self.pos = (self.pos + 1) % self.capacity
        self.full = self.full or self.pos == 0

    def sample(self, n, rng):
        idx = rng.integers(0, len(self), n)
        return [torch.from_numpy(x[idx]) for x in (self.obs, self.actions, self.rewards, self.next_obs, self.dones)]

    def state(self):
        n = len(self)
        return {"pos": self.pos, "full": self.full, **{k: getattr(self, k)[:n].copy() for k in
                ("obs", "next_obs", "actions", "rewards", "dones")}}

    def load(self, s):
        n = len(s["obs"])
        if n > self.capacity:
            raise ValueError(f"checkpoint buffer holds {n} transitions, more than --buffer-size {self.capacity}")
        for k in ("obs", "next_obs", "actions", "rewards", "dones"):
            getattr(self, k)[:n] = s[k]
        # a buffer saved exactly full continues in a larger one by appending, not by overwriting
        self.pos, self.full = (s["pos"], True) if n == self.capacity else (n, False)


def validate(args: Args) -> None:
    md.check_env_id(args.env_id)
    if args.noise_std < 0 or not np.isfinite(args.noise_std):
        raise md.DemoError(f"--noise-std must be >= 0, got {args.noise_std}")
    for name in ("total_timesteps", "batch_size", "eval_every", "checkpoint_every", "eval_episodes",
                 "final_eval_episodes", "hidden", "policy_frequency", "buffer_size", "threads"):
        if getattr(args, name) <= 0:
            raise md.DemoError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")


def main(args: Args) -> int:
    validate(args)
    run_dir = Path(args.run_dir or f"runs/experts/{args.env_id}__std{args.noise_std:g}__seed{args.seed}")
    ckpt_path = run_dir / "checkpoint.pt"
    if ckpt_path.exists() and not args.resume:
        raise md.DemoError(f"{ckpt_path} exists: pass --resume to continue it or choose another --run-dir")
    if args.resume and not ckpt_path.exists():
        raise md.DemoError(f"--resume given but {ckpt_path} does not exist")
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    env = md.make_env(args.env_id, args.noise_std, args.noise_mode)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    actor = md.Actor(obs_dim, act_dim, low, high, args.hidden)
    qf1, qf2 = SoftQNetwork(obs_dim, act_dim, args.hidden), SoftQNetwork(obs_dim, act_dim, args.hidden)
    qf1_t, qf2_t = SoftQNetwork(obs_dim, act_dim, args.hidden), SoftQNetwork(obs_dim, act_dim, args.hidden)
    qf1_t.load_state_dict(qf1.state_dict())
    qf2_t.load_state_dict(qf2.state_dict())
    q_opt = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.policy_lr)
    target_entropy = -float(act_dim)
    log_alpha = torch.zeros(1, requires_grad=True)
    a_opt = torch.optim.Adam([log_alpha], lr=args.q_lr)
    alpha = log_alpha.exp().item() if args.autotune else args.alpha
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim)

    start_step, episodes, best_return = 0, 0, -np.inf
    nets = {"actor": actor, "qf1": qf1, "qf2": qf2, "qf1_t": qf1_t, "qf2_t": qf2_t,
            "q_opt": q_opt, "actor_opt": actor_opt, "a_opt": a_opt}
    if args.resume:
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        for k, m in nets.items():
            m.load_state_dict(ck[k])
        with torch.no_grad():
            log_alpha.copy_(ck["log_alpha"])
        alpha = log_alpha.exp().item() if args.autotune else args.alpha
        rb.load(ck["buffer"])
        start_step, episodes, best_return = ck["step"], ck["episodes"], ck["best_return"]
        rng.bit_generator.state = ck["np_rng"]
        torch.set_rng_state(ck["torch_rng"])
        print(f"resumed {ckpt_path} at step {start_step}")

    def checkpoint(step):
        md.atomic_torch_save({**{k: m.state_dict() for k, m in nets.items()}, "log_alpha": log_alpha.detach(),
                              "buffer": rb.state(), "step": step, "episodes": episodes,
                              "best_return": best_return, "np_rng": rng.bit_generator.state,
                              "torch_rng": torch.get_rng_state(), "args": dataclasses.asdict(args)}, ckpt_path)

    log_file = open(run_dir / "progress.csv", "a", newline="")
    log = csv.writer(log_file)
    if log_file.tell() == 0:
        log.writerow(["step", "kind", "return_mean", "return_std", "alpha", "sps"])
    env.action_space.seed(args.seed + episodes)
    obs, _ = env.reset(seed=args.seed + episodes)
    ep_ret, t0, t0_step = 0.0, time.time(), start_step
    learn_time, learn_steps = 0.0, 0  # env steps of the learning phase and their time, for scripts/bench_speed.py
    for global_step in range(start_step, args.total_timesteps):
        t_iter = time.perf_counter()
        # ---- act: uniform random warm-up, then a sample from the squashed Gaussian ----
        if global_step < args.learning_starts:
            action = env.action_space.sample()
        else:
            with torch.no_grad():
                action = actor.get_action(torch.as_tensor(obs, dtype=torch.float32)[None])[0][0].numpy()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        # a truncated episode's next_obs is its real final observation: bootstrap from it
        rb.add(obs, action, reward, next_obs, float(terminated))
        ep_ret += reward
        if terminated or truncated:
            episodes += 1
            log.writerow([global_step + 1, "train", ep_ret, 0.0, alpha, ""])
            obs, _ = env.reset(seed=args.seed + episodes)
            ep_ret = 0.0
        else:
            obs = next_obs

        # ---- learn ----
        if global_step >= args.learning_starts:
            o, a, r, o2, d = rb.sample(args.batch_size, rng)
            with torch.no_grad():
                a2, logp2, _ = actor.get_action(o2)
                q_next = torch.min(qf1_t(o2, a2), qf2_t(o2, a2)) - alpha * logp2
                target = r + (1 - d) * args.gamma * q_next
            q_loss = F.mse_loss(qf1(o, a), target) + F.mse_loss(qf2(o, a), target)
            q_opt.zero_grad()
            q_loss.backward()
            q_opt.step()
            if global_step % args.policy_frequency == 0:
                for _ in range(args.policy_frequency):
                    pi, logp, _ = actor.get_action(o)
                    actor_loss = (alpha * logp - torch.min(qf1(o, pi), qf2(o, pi))).mean()
                    actor_opt.zero_grad()
                    actor_loss.backward()
                    actor_opt.step()
                    if args.autotune:
                        with torch.no_grad():
                            _, logp, _ = actor.get_action(o)
                        a_loss = (-log_alpha.exp() * (logp + target_entropy)).mean()
                        a_opt.zero_grad()
                        a_loss.backward()
                        a_opt.step()
                        alpha = log_alpha.exp().item()
            with torch.no_grad():
                for p, pt in zip(list(qf1.parameters()) + list(qf2.parameters()),
                                 list(qf1_t.parameters()) + list(qf2_t.parameters())):
                    pt.mul_(1 - args.tau).add_(args.tau * p)

        if global_step >= args.learning_starts:
            learn_time, learn_steps = learn_time + time.perf_counter() - t_iter, learn_steps + 1
        step = global_step + 1
        if step % args.eval_every == 0:
            rets = md.evaluate_actor(actor, args.env_id, args.noise_std, args.eval_episodes,
                                     seed=10_000_000 + step, noise_mode=args.noise_mode)
            sps = (step - t0_step) / (time.time() - t0)
            if rets.mean() > best_return:
                best_return = float(rets.mean())
                md.save_actor(actor, run_dir / "best_actor.pt", {"step": step, "eval10": best_return})
            log.writerow([step, "eval", rets.mean(), rets.std(), alpha, f"{sps:.1f}"])
            log_file.flush()
            print(f"{args.env_id} std {args.noise_std:g} step {step}: eval {rets.mean():.1f} +- {rets.std():.1f}"
                  f" (best {best_return:.1f}) alpha {alpha:.3f} SPS {sps:.0f}", flush=True)
        if step % args.checkpoint_every == 0:
            checkpoint(step)
    final_step = max(start_step, args.total_timesteps)
    checkpoint(final_step)
    (run_dir / "timing.json").write_text(json.dumps({"learning_steps": learn_steps, "learning_seconds": learn_time,
                                                     "learning_sps": learn_steps / max(learn_time, 1e-9)}) + "\n")
    log_file.close()
    if args.ship:
        ship(args, run_dir, final_step)
    return 0


def ship(args: Args, run_dir: Path, step: int) -> None:
    """Evaluate the best actor on fresh episodes and publish it in experts/ with a manifest entry."""
    best = run_dir / "best_actor.pt"
    if not best.exists():
        raise md.DemoError(f"no evaluated actor in {run_dir}: train past --eval-every first")
    actor, meta = md.load_actor(best)
    rets = md.evaluate_actor(actor, args.env_id, args.noise_std, args.final_eval_episodes,
                             seed=100_000, noise_mode=args.noise_mode)
    name = md.expert_filename(args.env_id, args.noise_std)
    entry = {
        "env_id": args.env_id, "noise_std": args.noise_std, "noise_mode": args.noise_mode,
        "seed": args.seed, "trained_steps": step, "selected_at_step": meta["step"],
        "eval_episodes": len(rets), "eval_seeds": f"100000..{100000 + len(rets) - 1}",
        "eval_return_mean": round(float(rets.mean()), 2), "eval_return_std": round(float(rets.std()), 2),
        "train_command": f"python sac_expert.py --env-id {args.env_id} --noise-std {args.noise_std:g} "
                         f"--seed {args.seed} --total-timesteps {step}",
        "eval_command": f"python mujoco_demos.py evaluate --env-id {args.env_id} --noise-std {args.noise_std:g} "
                        f"--episodes {len(rets)}",
    }
    md.save_actor(actor, md.EXPERT_DIR / name, entry)
    md.update_manifest(name, entry)
    print(f"shipped experts/{name}: return {rets.mean():.1f} +- {rets.std():.1f} over {len(rets)} episodes")


if __name__ == "__main__":
    try:
        sys.exit(main(tyro.cli(Args)))
    except md.DemoError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
