"""PPO expert for the sticky-action Atari tasks, and its 10 demonstration trajectories.

    python scripts/atari_expert.py --game SpaceInvaders --cpu-budget-s 1200
    python scripts/atari_expert.py --game SpaceInvaders --cpu-budget-s 1800 --resume

The paper's expert is Dreamer-v2 trained for 400k frames (Supplementary "Atari Experiment
Details"). Dreamer-v2 at the paper's sizes does not train on two shared CPU cores in the time this
project has, so the project's expert is a small PPO (CleanRL `ppo_atari.py` hyper-parameters, a
Nature-style CNN on 4 stacked 64x64 grayscale frames). It differs from the paper's expert; its
return is recorded honestly in experts/atari/manifest.json next to the paper's.

Design notes:
- the envs are plain `ALE/<Game>-v5` (frameskip 4, sticky actions 0.25) stepped by hand: one list
  of single envs, reset by hand after `terminated or truncated`, so gymnasium 1.x autoreset
  semantics never matter.
- observations are preprocessed exactly as meirl_atari.py does (ALE grayscale, area-resized to
  64x64 uint8); the demonstrations store those single frames, so the IRL agent sees what the
  expert saw (the expert additionally stacks the last 4).
- training rewards are sign-clipped (as in CleanRL); reported returns are the raw game scores.
- training stops at --total-timesteps agent steps or when this process has used --cpu-budget-s
  seconds of CPU time, whichever first; the steps reached go into the manifest.
- checkpoints (network, optimiser, counters, RNG states, CPU time used) are written atomically;
  --resume continues from one, starting fresh episodes.
- at the end the stochastic policy plays --num-trajectories episodes; these are both the
  evaluation (mean/std in the manifest) and the shipped demonstrations (experts/atari/<Game>-v5/
  traj_XX.npz, one compressed file per trajectory, each well under 5 MB) with the policy's weights
  (ppo_agent.pt).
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

import ale_py
import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import tyro

gym.register_envs(ale_py)

ROOT = Path(__file__).resolve().parents[1]
PAPER_EXPERT_RETURN = {"SpaceInvaders": (445.5, 129.0), "BattleZone": (22300.0, 3662.0)}


@dataclasses.dataclass
class Args:
    game: str = "SpaceInvaders"
    """Atari game, SpaceInvaders or BattleZone; the env is ALE/<game>-v5 (frameskip 4, sticky 0.25)"""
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
    """Adam learning rate (annealed linearly to 0 over total_timesteps)"""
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
    checkpoint_every: int = 20
    """full checkpoint every this many updates"""
    num_trajectories: int = 10
    """episodes played at the end: evaluation and shipped demonstrations"""
    max_trajectory_steps: int = 10_000
    """cap on a demonstration's length (agent steps); a capped episode is marked truncated"""
    run_dir: str | None = None
    """checkpoints and logs (default runs/atari_expert/<game>__seed<seed>)"""
    out_dir: str = "experts/atari"
    """where trajectories and manifest.json go"""
    resume: bool = False
    """continue from run_dir/checkpoint.pt"""
    force: bool = False
    """overwrite existing shipped trajectories of this game"""
    threads: int = 1
    """torch CPU threads"""


# ---------------------------------------------------------------- env
# the env and the frame preprocessing are meirl_atari.py's own, so the shipped demonstrations are
# exactly what the IRL agent sees
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from meirl_atari import make_env, preprocess  # noqa: E402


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

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(obs.float() / 255.0)
        return self.actor(h), self.critic(h).squeeze(-1)


class StackedEnv:
    """One env plus its last `k` preprocessed frames; resets by hand, keeps the episode record."""

    def __init__(self, game: str, seed: int, k: int):
        self.env, self.k, self.seed = make_env(game, seed), k, seed
        self.n_resets = 0

    def reset(self) -> np.ndarray:
        frame, _ = self.env.reset(seed=self.seed + 10_000 * self.n_resets)
        self.n_resets += 1
        f = preprocess(frame)
        self.stack = [f] * self.k
        self.frames, self.actions, self.rewards, self.ret = [f], [], [], 0.0
        return np.stack(self.stack)

    def step(self, action: int):
        frame, r, term, trunc, _ = self.env.step(action)
        f = preprocess(frame)
        self.stack = self.stack[1:] + [f]
        self.frames.append(f)
        self.actions.append(action)
        self.rewards.append(r)
        self.ret += r
        return np.stack(self.stack), float(r), bool(term), bool(trunc)


def save_atomic(obj, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    sys.exit(2)


# ---------------------------------------------------------------- demonstrations
def play_trajectories(agent: Agent, args: Args, n_actions: int) -> list[dict]:
    """Stochastic policy, fresh seeds disjoint from training; one dict per episode."""
    trajs = []
    for i in range(args.num_trajectories):
        env = StackedEnv(args.game, args.seed + 1_000_000 + i, args.frame_stack)
        obs, done, truncated = env.reset(), False, False
        while not done:
            with torch.no_grad():
                logits, _ = agent(torch.as_tensor(obs)[None])
            a = int(torch.distributions.Categorical(logits=logits).sample())
            obs, _, term, trunc = env.step(a)
            truncated = trunc or len(env.actions) >= args.max_trajectory_steps
            done = term or truncated
        trajs.append(dict(
            frames=np.stack(env.frames).astype(np.uint8),
            actions=np.asarray(env.actions, np.int64),
            rewards=np.asarray(env.rewards, np.float32),
            terminated=np.bool_(not truncated),
            ret=env.ret,
        ))
        print(f"trajectory {i}: return {env.ret:.1f}, {len(env.actions)} steps", flush=True)
    return trajs


def ship(trajs: list[dict], args: Args, n_actions: int, steps: int, cpu_s: float, cmd: str, agent: Agent) -> None:
    out = ROOT / args.out_dir  # an absolute out_dir replaces ROOT
    gdir = out / f"{args.game}-v5"
    gdir.mkdir(parents=True, exist_ok=True)
    for i, t in enumerate(trajs):
        path = gdir / f"traj_{i:02d}.npz"
        tmp = gdir / f"traj_{i:02d}.tmp.npz"
        np.savez_compressed(
            tmp, frames=t["frames"], actions=t["actions"], rewards=t["rewards"],
            terminated=t["terminated"], game=np.str_(args.game), n_actions=np.int64(n_actions),
        )
        os.replace(tmp, path)
    torch.save(agent.state_dict(), gdir / "ppo_agent.pt")  # the policy that played them (about 1.4 MB)
    rets = np.array([t["ret"] for t in trajs])
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    manifest[args.game] = {
        "env_id": f"ALE/{args.game}-v5",
        "algorithm": "PPO (CleanRL ppo_atari hyper-parameters, Nature-CNN on 4x64x64 grayscale)",
        "agent_steps": steps,
        "frames": steps * 4,
        "train_cpu_seconds": round(cpu_s, 1),
        "seed": args.seed,
        "num_trajectories": len(trajs),
        "trajectory_lengths": [int(len(t["actions"])) for t in trajs],
        "return_mean": float(rets.mean()),
        "return_std": float(rets.std()),
        "returns": rets.tolist(),
        "paper_expert_return": list(PAPER_EXPERT_RETURN[args.game]),
        "paper_expert_algorithm": "Dreamer-v2, 400k frames",
        "observation": "64x64 grayscale uint8 (ALE grayscale, area resize), one frame per step; "
        "frames[t] is the observation before actions[t], frames has len(actions)+1 rows",
        "command": cmd,
    }
    tmp = manifest_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, manifest_path)
    print(f"shipped {len(trajs)} trajectories to {gdir}: return {rets.mean():.1f} +- {rets.std():.1f}")


# ---------------------------------------------------------------- main
def main(args: Args) -> None:
    if args.game not in PAPER_EXPERT_RETURN:
        fail(f"unknown game {args.game!r}; choose one of {', '.join(PAPER_EXPERT_RETURN)}")
    if args.num_envs < 1 or args.num_steps < 1 or args.num_trajectories < 1:
        fail("--num-envs, --num-steps and --num-trajectories must be >= 1")
    torch.set_num_threads(args.threads)
    run_dir = Path(args.run_dir or ROOT / "runs" / "atari_expert" / f"{args.game}__seed{args.seed}")
    ckpt_path = run_dir / "checkpoint.pt"
    gdir = ROOT / args.out_dir / f"{args.game}-v5"
    if (gdir / "traj_00.npz").exists() and not args.force:
        fail(f"{gdir} already holds trajectories; pass --force to replace them")
    if args.resume and not ckpt_path.exists():
        fail(f"--resume given but {ckpt_path} does not exist")
    if not args.resume and ckpt_path.exists():
        fail(f"{ckpt_path} exists; pass --resume to continue it or choose another --run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    envs = [StackedEnv(args.game, args.seed + i, args.frame_stack) for i in range(args.num_envs)]
    n_actions = int(envs[0].env.action_space.n)
    agent = Agent(n_actions, args.frame_stack)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    batch_size = args.num_envs * args.num_steps
    minibatch = max(1, batch_size // args.num_minibatches)
    num_updates = args.total_timesteps // batch_size
    global_step, update, cpu_used = 0, 0, 0.0
    if args.resume:
        ck = torch.load(ckpt_path, weights_only=False)
        agent.load_state_dict(ck["agent"])
        optimizer.load_state_dict(ck["optimizer"])
        global_step, update, cpu_used = ck["global_step"], ck["update"], ck["cpu_used"]
        random.setstate(ck["py_rng"])
        np.random.set_state(ck["np_rng"])
        torch.set_rng_state(ck["torch_rng"])
        for e in envs:
            e.n_resets = ck["n_resets"]
        print(f"resumed at step {global_step} (update {update}, {cpu_used:.0f} CPU s used)")
    cpu_start = time.process_time() - cpu_used
    csv_path = run_dir / "progress.csv"
    new_csv = not csv_path.exists()
    csv_file = open(csv_path, "a", newline="")
    writer = csv.writer(csv_file)
    if new_csv:
        writer.writerow(["global_step", "cpu_s", "episode_return", "episode_length"])

    # rollout storage
    obs_buf = torch.zeros((args.num_steps, args.num_envs, args.frame_stack, 64, 64), dtype=torch.uint8)
    act_buf = torch.zeros((args.num_steps, args.num_envs), dtype=torch.long)
    logp_buf = torch.zeros((args.num_steps, args.num_envs))
    rew_buf = torch.zeros((args.num_steps, args.num_envs))
    done_buf = torch.zeros((args.num_steps, args.num_envs))
    val_buf = torch.zeros((args.num_steps, args.num_envs))
    next_obs = torch.as_tensor(np.stack([e.reset() for e in envs]))
    next_done = torch.zeros(args.num_envs)
    recent: list[float] = []
    t0, step0 = time.time(), global_step

    while update < num_updates and time.process_time() - cpu_start < args.cpu_budget_s:
        update += 1
        lr_now = args.learning_rate * (1.0 - (update - 1.0) / num_updates)
        optimizer.param_groups[0]["lr"] = lr_now
        # ---- rollout
        for step in range(args.num_steps):
            global_step += args.num_envs
            obs_buf[step], done_buf[step] = next_obs, next_done
            with torch.no_grad():
                logits, value = agent(next_obs)
            dist = torch.distributions.Categorical(logits=logits)
            action = dist.sample()
            act_buf[step], logp_buf[step], val_buf[step] = action, dist.log_prob(action), value
            obs_list, dones = [], []
            for i, e in enumerate(envs):
                o, r, term, trunc = e.step(int(action[i]))
                rew_buf[step, i] = float(np.sign(r))
                if term or trunc:
                    writer.writerow([global_step, round(time.process_time() - cpu_start, 1), e.ret, len(e.actions)])
                    recent = (recent + [e.ret])[-20:]
                    o = e.reset()
                # a truncation is treated as a termination here (rare: 27k-step cap)
                dones.append(float(term or trunc))
                obs_list.append(o)
            next_obs, next_done = torch.as_tensor(np.stack(obs_list)), torch.tensor(dones)
        # ---- GAE
        with torch.no_grad():
            _, next_value = agent(next_obs)
            adv = torch.zeros_like(rew_buf)
            last = torch.zeros(args.num_envs)
            for t in reversed(range(args.num_steps)):
                nonterminal = 1.0 - (next_done if t == args.num_steps - 1 else done_buf[t + 1])
                nv = next_value if t == args.num_steps - 1 else val_buf[t + 1]
                delta = rew_buf[t] + args.gamma * nv * nonterminal - val_buf[t]
                last = delta + args.gamma * args.gae_lambda * nonterminal * last
                adv[t] = last
            ret = adv + val_buf
        b_obs = obs_buf.reshape(-1, args.frame_stack, 64, 64)
        b_act, b_logp, b_adv, b_ret = act_buf.reshape(-1), logp_buf.reshape(-1), adv.reshape(-1), ret.reshape(-1)
        # ---- PPO update
        for _ in range(args.update_epochs):
            perm = torch.randperm(batch_size)
            for s in range(0, batch_size, minibatch):
                idx = perm[s : s + minibatch]
                logits, v = agent(b_obs[idx])
                dist = torch.distributions.Categorical(logits=logits)
                ratio = (dist.log_prob(b_act[idx]) - b_logp[idx]).exp()
                a = b_adv[idx]
                a = (a - a.mean()) / (a.std() + 1e-8)
                pg = torch.max(-a * ratio, -a * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
                vloss = 0.5 * ((v - b_ret[idx]) ** 2).mean()
                loss = pg + args.vf_coef * vloss - args.ent_coef * dist.entropy().mean()
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
        csv_file.flush()
        cpu_now = time.process_time() - cpu_start
        sps = (global_step - step0) / max(time.time() - t0, 1e-9)
        mean_ret = np.mean(recent) if recent else float("nan")
        print(f"step {global_step} upd {update} cpu {cpu_now:.0f}s SPS {sps:.0f} "
              f"return(last20) {mean_ret:.1f}", flush=True)
        if update % args.checkpoint_every == 0:
            save_atomic(dict(agent=agent.state_dict(), optimizer=optimizer.state_dict(),
                             global_step=global_step, update=update, cpu_used=cpu_now,
                             py_rng=random.getstate(), np_rng=np.random.get_state(),
                             torch_rng=torch.get_rng_state(), n_resets=max(e.n_resets for e in envs)),
                        ckpt_path)
    cpu_total = time.process_time() - cpu_start
    save_atomic(dict(agent=agent.state_dict(), optimizer=optimizer.state_dict(), global_step=global_step,
                     update=update, cpu_used=cpu_total, py_rng=random.getstate(),
                     np_rng=np.random.get_state(), torch_rng=torch.get_rng_state(),
                     n_resets=max(e.n_resets for e in envs)), ckpt_path)
    torch.save(agent.state_dict(), run_dir / "agent.pt")
    csv_file.close()
    print(f"training stopped at {global_step} agent steps, {cpu_total:.0f} CPU s")

    trajs = play_trajectories(agent, args, n_actions)
    cmd = "python scripts/atari_expert.py " + " ".join(sys.argv[1:])
    ship(trajs, args, n_actions, global_step, cpu_total, cmd, agent)


if __name__ == "__main__":
    main(tyro.cli(Args))
