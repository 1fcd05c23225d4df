"""Model-Enhanced IRL (ME-IRL) for continuous control, CleanRL-style; read it beside Algorithm 1:

    python meirl_mujoco.py --env-id Hopper-v4            # ME-IRL on stochastic Hopper
    python meirl_mujoco.py --env-id Hopper-v4 --resume   # continue an interrupted run

Per environment step t (Algorithm 1):
  interact with pi (Section 4.2 mixes in actions taken on model-predicted states) -> D_env;
  t < STARTING_STEP: pre-train the transition model T_hat by maximum likelihood on D_env;
  otherwise  Step 1: one MLE step of T_hat on D_env, H-step model rollouts -> D_gen;
             Step 2: one discriminator step on f = R + gamma E_T[phi(s')] - phi(s) (Eq. 1),
                     expert rows against policy rows, cross-entropy with a gradient penalty;
             Step 3: one SAC step on a D_env + D_gen batch under the learned reward -log(1 - D).

Baselines and ablations live in variants/mujoco_variants.py, which imports this file; decisions
where the paper is silent are in docs/meirl_mujoco.md.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
import os
import sys
import time
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from gradient_steps import compiled_steps, gradient_step, make_adam, run_device
from mujoco_demos import (check_env_id, env_state, finish_run, load_expert, mean_length,
                          policy_episodes, set_env_state, terminal_fn, training_episode_seed)
from mujoco_demos import make_env as make_noisy_env
from mujoco_nets import (SAC, Actor, GaussianEnsemble, Normaliser, ReplayBuffer, actor_loss,
                         critic_loss, make_sac, mlp, real_split, refresh_model)
from runfiles import (EvalLog, Timer, UsageError, atomic_save, check_positive, check_range,
                      check_same_data, check_seed, hours_minutes, open_run,
                      restore_state, run_cli, save_state, start_run)

PENDULUMS = ("InvertedPendulum-v4", "InvertedDoublePendulum-v4")


@dataclasses.dataclass
class Args:
    """ME-IRL (Algorithm 1) on stochastic MuJoCo; progress lines print an ETA."""

    # ---- task and data ----
    env_id: str = "Hopper-v4"  # one of the five MuJoCo v4 tasks
    noise_std: float = 0.5  # std of the agent-unknown Gaussian noise on every action (0: none)
    num_expert_trajs: int = 10  # number of expert trajectories in D_exp
    demo_path: str | None = None  # demonstrations .npz (default: the shipped expert's, in demos/)
    seed: int = 0  # seed of torch, numpy and the env (the paper uses 0, 5, 10)
    total_timesteps: int | None = None  # env steps N (default: 100k pendulums, 1M others)
    starting_step: int | None = None  # STARTING_STEP (default: 1,000 pendulums, 10,000 others)
    # ---- SAC and discriminator ----
    gamma: float = 0.99  # discount factor
    batch_size: int = 128  # minibatch size of SAC and of each side of the discriminator
    policy_lr: float = 3e-4  # actor learning rate
    q_lr: float = 3e-4  # critic learning rate
    disc_lr: float = 3e-4  # learning rate of R and phi
    grad_penalty: float = 10.0  # gradient penalty on expert/policy interpolates (paper: 0)
    num_next_state_samples: int = 1  # K: E_T[phi(s')] averages phi over K model samples
    # ---- transition model and synthetic data ----
    ensemble_size: int = 7  # members of the Gaussian ensemble
    num_elites: int = 5  # members used for prediction: the lowest held-out error
    horizon: int = 4  # H: length of synthetic model rollouts
    rollout_batch_size: int = 32  # model rollouts started from D_env states per step
    max_synthetic_ratio: float | None = None  # final D_gen share (0.25 InvertedPendulum, else 0.5)
    model_action_ratio: float = 0.1  # Section 4.2: share of actions taken on predicted states
    # ---- evaluation, checkpoints, machine ----
    eval_every: int | None = None  # steps between evaluations (1,000 pendulums, 10,000 others)
    eval_episodes: int = 10  # deterministic-policy episodes per evaluation
    final_eval_episodes: int = 50  # the final policy's episodes, on fresh seeds (0: none)
    checkpoint_every: int = 10_000  # steps between full checkpoints (also written at the end)
    run_dir: str | None = None  # output folder (default: runs/meirl/<env>__...__seed<seed>)
    resume: bool = False  # continue from run_dir/checkpoint.pt
    threads: int = 1  # torch CPU threads (0: every core)
    device: Literal["auto", "cpu", "cuda"] = "cpu"  # where networks live (auto: cuda if any)
    compile: bool = False  # each rollout, discriminator and SAC step as one compiled graph
    track: bool = False  # also log to Weights & Biases (pip install wandb; docs/logging.md)


# The rest of the hyper-parameter table (variants/mujoco_variants.py makes each one a flag)
NOISE_MODE, DEMO_SEED = "action", 0
TAU, ALPHA_LR, INITIAL_ALPHA, MAX_GRAD_NORM = 0.005, 3e-4, 1.0, 10.0
POLICY_HIDDEN, CRITIC_HIDDEN, DISC_HIDDEN, ABSORBING_LR = 64, 128, 100, 3e-2
MODEL_HIDDEN, MODEL_LR, MODEL_BATCH_SIZE, HOLDOUT_EVERY, ELITE_EVERY = 256, 3e-4, 128, 10, 1000
BUFFER_SIZE, GEN_BUFFER_SIZE, LOG_EVERY = 1_000_000, 1_000_000, 2000
EVAL_SEED_BASE = 10_000_000  # evaluation episodes: never a demonstration's (seeds 0..N-1)
FINAL_EVAL_SEED_BASE = 20_000_000  # the final policy's episodes: no periodic evaluation uses them
RESUME_IGNORES = ("resume", "checkpoint_every", "run_dir", "final_eval_episodes", "log_every")


def resolve_defaults(args: Args, name: str = "transition-aware") -> Args:
    """Fill the paper's per-task defaults (Implementation Details, hyper-parameter table)."""
    check_env_id(args.env_id)
    per_task = (100_000, 1_000, 1_000) if args.env_id in PENDULUMS else (1_000_000, 10_000, 10_000)
    fill = {k: v for k, v in zip(("total_timesteps", "starting_step", "eval_every"), per_task)
            if getattr(args, k) is None}
    if args.max_synthetic_ratio is None:  # studies/mujoco/hopper_estimators, hypothesis 16
        fill["max_synthetic_ratio"] = 0.25 if args.env_id == "InvertedPendulum-v4" else 0.5
    if args.run_dir is None:
        fill["run_dir"] = (f"runs/meirl/{args.env_id}__{name}__std{args.noise_std:g}"
                           f"__n{args.num_expert_trajs}__seed{args.seed}")
    return dataclasses.replace(args, **fill)


def validate(args: Args) -> None:
    """One clear line for every impossible argument, before anything is written."""
    check_env_id(args.env_id)
    check_positive(args, ("num_expert_trajs", "total_timesteps", "batch_size", "eval_every",
                          "num_next_state_samples", "ensemble_size", "num_elites", "horizon",
                          "rollout_batch_size", "eval_episodes", "checkpoint_every", "policy_lr",
                          "q_lr", "disc_lr"))
    check_seed(args.seed)
    check_range(args, "noise_std", 0.0, math.inf)
    check_range(args, "starting_step", 0, args.total_timesteps - 1)
    check_range(args, "num_elites", 1, args.ensemble_size)
    check_range(args, "max_synthetic_ratio", 0.0, 1.0)
    check_range(args, "model_action_ratio", 0.0, 1.0)
    check_range(args, "gamma", 1e-9, 1.0)
    for name in ("grad_penalty", "threads", "final_eval_episodes"):
        check_range(args, name, 0, math.inf)
    run_device(args)


# ----------------------------------------------------------------------------------------------
# The paper's maths as small pure functions
# ----------------------------------------------------------------------------------------------
def shaping_term(phi_s, next_phi, gamma):
    """gamma E_T[phi(s')] - phi(s) of eq. (def::transition_reward); next_phi is 0 at terminal s'."""
    return gamma * next_phi - phi_s


def shaped_reward(R_sa, phi_s, next_phi, gamma):
    """f(s,a,T) = R(s,a) + gamma E_T[phi(s')] - phi(s), eq. (equation::discriminator)."""
    return R_sa + shaping_term(phi_s, next_phi, gamma)


def expected_next_potential(phi_next, terminal):
    """E_T[phi(s')] from K samples [K, B, 1]: a terminal s' is absorbing with potential 0."""
    return torch.where(terminal.unsqueeze(-1), torch.zeros_like(phi_next), phi_next).mean(0)


def disc_loss_absorbing(logit_expert, logit_policy, logit_abs, done_expert, done_policy):
    """Eq. (disc_loss), -E_exp[log D] - E_pi[log(1 - D)] from logits; each terminated row (done_*
    is 1) also visits DAC's absorbing state, counted so that no shape depends on how many did."""
    n_e, n_p = done_expert.sum(), done_policy.sum()
    expert = F.logsigmoid(logit_expert).sum() + n_e * F.logsigmoid(logit_abs).sum()
    policy = F.logsigmoid(-logit_policy).sum() + n_p * F.logsigmoid(-logit_abs).sum()
    return -expert / (len(logit_expert) + n_e) - policy / (len(logit_policy) + n_p)


def gail_reward(logit):
    """Step 3's reward -log(1 - D) = softplus(logit), D = sigmoid(f): positive, so it favours
    survival (docs/meirl_mujoco.md compares it with the paper's log D - log(1 - D))."""
    return F.softplus(logit)


def absorbing_value(r_abs, gamma):
    """Soft value of DAC's absorbing state: reward r_abs forever, no action, so no entropy term."""
    return r_abs / (1.0 - gamma)


def critic_target(reward, q_next, terminal, gamma, terminal_value):
    """r + gamma V(s'), V = the absorbing value at a termination (a truncation bootstraps)."""
    return reward + gamma * torch.where(terminal, terminal_value, q_next)


def linear_schedule(step, start, ramp_steps):
    """Fraction in [0, 1] growing linearly from STARTING_STEP (D_gen's share and size)."""
    return min(1.0, max(0.0, (step - start + 1) / ramp_steps))


def masked_mean(x, mask):
    """Mean of x over the rows where mask is true (nan where none is), at a fixed shape."""
    nan = torch.full_like(x.sum(), math.nan)
    return torch.where(mask.any(), (x * mask).sum() / mask.sum().clamp(min=1), nan)


def pearson(x, y):
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 2 or x.std() == 0 or y.std() == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


# ----------------------------------------------------------------------------------------------
# The learned reward f of eq. (equation::discriminator) (imitation's ShapedRewardNet shape)
# ----------------------------------------------------------------------------------------------
class ShapedReward(nn.Module):
    """f(s, a, T) = R(s, a) + gamma E_T[phi(s')] - phi(s): R, phi, their fixed input normaliser
    (the same for s and s', or the shaping stops telescoping) and the logit of DAC's absorbing
    state. phi is zero at a terminal s'."""

    def __init__(self, obs_dim, act_dim, hidden, gamma: float, action_scale, action_bias):
        super().__init__()
        self.gamma = gamma
        self.reward_net = mlp(self.reward_dim(obs_dim, act_dim), hidden, 1)
        self.potential_net = mlp(obs_dim, hidden, 1)
        self.absorbing = nn.Module()  # DAC's absorbing state: one learned logit, no action
        self.absorbing.logit = nn.Parameter(torch.zeros(1))
        self.norm = Normaliser(obs_dim)
        self.register_buffer("action_scale", action_scale.clone())
        self.register_buffer("action_bias", action_bias.clone())

    def reward_dim(self, obs_dim, act_dim):
        return obs_dim + act_dim

    def reward_input(self, obs, act):
        """R's input: the normalised state and the action scaled to [-1, 1]."""
        return torch.cat([self.norm(obs), (act - self.action_bias) / self.action_scale], -1)

    def R(self, obs, act):
        return self.reward_net(self.reward_input(obs, act))

    def phi(self, obs):
        return self.potential_net(self.norm(obs))

    def forward(self, obs, act, next_obs, next_terminal):
        """f for [B] rows; next_obs [K, B, obs] are the K samples E_T averages over, next_terminal
        [K, B] marks the absorbing ones."""
        R, phi = self.R(obs, act), self.phi(obs)
        next_phi = expected_next_potential(self.phi(next_obs), next_terminal)
        return shaped_reward(R, phi, next_phi, self.gamma)

    def parts(self) -> dict:
        """The submodules under the names the checkpoint stores them by."""
        return {"reward_net": self.reward_net, "potential_net": self.potential_net,
                "absorbing": self.absorbing, "disc_norm": self.norm}

    def trained_parameters(self) -> list:
        """What the discriminator's optimiser moves besides the absorbing logit: R and phi."""
        return [*self.reward_net.parameters(), *self.potential_net.parameters()]


def model_next_states(model, is_terminal, obs, act, num_samples):
    """E_T's K samples s' of the elite mixture per row, and whether each is terminal."""
    s2 = model.sample_next(obs, act, num_samples)
    term = is_terminal(s2)  # a non-finite prediction counts as terminal, then is zeroed for phi
    return torch.nan_to_num(s2, nan=0.0, posinf=0.0, neginf=0.0), term


def gradient_penalty(shaped: ShapedReward, obs, act, n_expert):
    """DAC-style (|grad_x g(x)| - 1)^2 on expert/policy interpolates, g = R - phi (the part of f
    that depends on (s, a) directly; the model term is left out to keep it cheap)."""
    eps = torch.rand(n_expert, 1, device=obs.device)
    x_r = shaped.reward_input(obs, act)
    x_r = (eps * x_r[:n_expert] + (1 - eps) * x_r[n_expert:]).requires_grad_(True)
    g = shaped.reward_net(x_r).sum()
    x_p = shaped.norm(obs)
    x_p = (eps * x_p[:n_expert] + (1 - eps) * x_p[n_expert:]).requires_grad_(True)
    g = g - shaped.potential_net(x_p).sum()
    grads = torch.autograd.grad(g, [x_r, x_p], create_graph=True)
    return ((torch.cat(grads, -1).norm(dim=-1) - 1.0) ** 2).mean()


def make_disc_opt(shaped: ShapedReward, lr: float, absorbing_lr: float | None = ABSORBING_LR):
    """Adam over R and phi, and the absorbing logit in its own group: one scalar, which Adam moves
    by about its learning rate per step, so its rate is raised without touching R and phi."""
    groups = [{"params": shaped.trained_parameters()}]
    if absorbing_lr is not None:
        groups.append({"params": [shaped.absorbing.logit], "lr": absorbing_lr})
    return make_adam(groups, lr)


@dataclasses.dataclass
class Episode:
    """The training episode in progress."""
    obs: np.ndarray
    ret: float = 0.0
    count: int = 0
    last_return: float = float("nan")
    predicted_obs: torch.Tensor | None = None


@dataclasses.dataclass
class Batch:
    """One step's rows [expert B | D_env B | D_gen G]; SAC's B rows sac_rows are indices into
    them, so a growing synthetic share never changes a shape."""
    obs: torch.Tensor
    actions: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    env_reward: torch.Tensor
    n_expert: int
    sac_rows: torch.Tensor


# ----------------------------------------------------------------------------------------------
# Algorithm 1, one function per step
# ----------------------------------------------------------------------------------------------
def interact(env, actor: Actor, model, ep: Episode, rb, rng, seed: int, mix_ratio: float) -> None:
    """Lines 5-6: act with pi, store (s_t, a_t, s_{t+1}) in D_env; Section 4.2: with probability
    mix_ratio the next action is taken on the model-predicted state."""
    device = actor.action_scale.device
    with torch.no_grad():
        actor_in = (ep.predicted_obs.to(device) if ep.predicted_obs is not None
                    else torch.as_tensor(ep.obs, dtype=torch.float32, device=device)[None])
        action = actor.sample(*actor(actor_in))[0][0].cpu().numpy()
    next_obs, reward, terminated, truncated, _ = env.step(action)
    rb.add_batch(ep.obs[None], action[None], next_obs[None], [reward], [terminated])
    ep.ret += reward
    ep.predicted_obs = None
    if terminated or truncated:  # a truncated episode keeps its real final s' and bootstraps
        ep.count += 1
        ep.last_return, ep.ret = ep.ret, 0.0
        ep.obs, _ = env.reset(seed=training_episode_seed(seed, ep.count))
        return
    if mix_ratio > 0 and rng.random() < mix_ratio:
        s = torch.as_tensor(ep.obs, dtype=torch.float32, device=device)[None]
        ep.predicted_obs = model.sample_next(s, torch.as_tensor(action, device=device)[None])[0]
    ep.obs = next_obs


def update_model(model: GaussianEnsemble, model_opt, rb, rng):
    """Step 1 (and lines 7-8): one MLE step of T_hat on D_env, a bootstrapped batch per member."""
    train_ids, _ = real_split(rb.size)
    ids = train_ids[rng.integers(0, len(train_ids), (len(model.weights[0]), MODEL_BATCH_SIZE))]
    o, a, o2, _, _ = rb.get(ids)
    loss = model.loss(o, a, o2)
    gradient_step(model_opt, loss, MAX_GRAD_NORM)
    return loss.detach()


def rollout_steps(actor: Actor, model: GaussianEnsemble, is_terminal, s, horizon: int, noise=True):
    """Line 12: H steps of pi in T_hat from the states s [N, obs], every row at every step (a fixed
    shape): a terminated row stays put, no longer kept. Returns [H, N, *] s, a, s', terminal and
    keep (alive, and a finite prediction)."""
    with torch.no_grad():
        alive = torch.ones(s.shape[0], dtype=torch.bool, device=s.device)
        steps = []
        for _ in range(horizon):
            a = actor.sample(*actor(s))[0]
            s2 = model.sample_next(s, a, noise=noise)[0]
            term = is_terminal(s2)  # a non-finite prediction counts as terminal
            steps.append((s, a, s2, term, alive & torch.isfinite(s2).all(-1)))
            alive = alive & ~term
            s = torch.where(alive.unsqueeze(-1), s2, s)
        return [torch.stack(x) for x in zip(*steps)]


def synthetic_rollouts(rollout, rb, gen, rng, num_rollouts: int) -> None:
    """H-step rollouts from D_env states into D_gen; a diverged prediction is never stored."""
    start = torch.from_numpy(rb.obs[rng.integers(0, rb.size, num_rollouts)]).to(rb.device)
    s, a, s2, term, keep = rollout(start)
    keep = keep.cpu().numpy()
    o, a, o2, d = (x.cpu().numpy()[keep] for x in (s, a, s2, term))
    gen.add_batch(o, a, o2, np.zeros(len(o)), d)


def sample_batches(rb, gen, expert, rng, frac: float, G: int, args: Args, gen_size=GEN_BUFFER_SIZE):
    """Lines 13-17: B expert rows (none if expert is None), B D_env rows and G D_gen rows, of which
    SAC uses the first n_gen, a share growing linearly to --max-synthetic-ratio."""
    B = args.batch_size
    n_gen = int(round(args.max_synthetic_ratio * frac * B)) if gen.size else 0
    env_o, env_a, env_o2, env_r, env_d = rb.get(rng.integers(0, rb.size, B))
    gen_o, gen_a, gen_o2, _, gen_d = gen.get(gen.recent_indices(int(gen_size * frac), G, rng))
    head = 0 if expert is None else B
    sac_rows = torch.arange(head, head + B + n_gen, device=rb.device)
    sac_rows = torch.cat([sac_rows[:B - n_gen], sac_rows[B:]])
    parts = [(env_o, env_a, env_o2, env_d), (gen_o, gen_a, gen_o2, gen_d)]
    if expert is not None:
        e = torch.from_numpy(rng.integers(0, len(expert["obs"]), B)).to(rb.device)
        parts.insert(0, tuple(expert[k][e] for k in ("obs", "actions", "next_obs", "terminated")))
    return Batch(*(torch.cat(x) for x in zip(*parts)), env_r, head, sac_rows)


def discriminator_inputs(actor: Actor, model, is_terminal, batch: Batch, num_samples: int):
    """Step 2's rows: B expert rows against B D_env states with actions of the current pi (the
    negatives D's optimum assumes), and E_T's samples of s' for every row of the batch.
    Returns (obs, actions, next samples, their terminal flags, terminated, disc_rows)."""
    B = batch.n_expert
    with torch.no_grad():
        neg = torch.arange(B, 2 * B, device=batch.obs.device)
        a_neg = actor.sample(*actor(batch.obs[neg]))[0]
        obs = torch.cat([batch.obs, batch.obs[neg]])
        act = torch.cat([batch.actions, a_neg])
        term = torch.cat([batch.terminated, batch.terminated[neg]])
        n = len(batch.obs)
        rows = torch.cat([torch.arange(B), torch.arange(n, n + B)]).to(obs.device)
        next_s, next_term = model_next_states(model, is_terminal, obs, act, num_samples)
        return obs, act, next_s, next_term, term, rows


def update_discriminator(shaped: ShapedReward, disc_opt, inputs, grad_penalty: float):
    """Step 2: one step on eq. (disc_loss), D = sigmoid(f), expert rows against the policy side;
    each terminated row also visits the absorbing state with its label."""
    obs, act, next_s, next_term, term, rows = inputs
    B = len(rows) // 2
    logit = shaped(obs[rows], act[rows], next_s[:, rows], next_term[:, rows])
    done = term[rows].squeeze(-1).float()
    loss = disc_loss_absorbing(logit[:B], logit[B:], shaped.absorbing.logit, done[:B], done[B:])
    if grad_penalty > 0:
        loss = loss + grad_penalty * gradient_penalty(shaped, obs[rows], act[rows], B)
    gradient_step(disc_opt, loss, MAX_GRAD_NORM)
    logit = logit.detach()
    return {"disc_loss": loss.detach(), "expert_D": torch.sigmoid(logit[:B]).mean(),
            "policy_D": torch.sigmoid(logit[B:]).mean()}


def learned_reward(shaped: ShapedReward, inputs, sac_rows):
    """Step 3's reward of SAC's rows from the updated discriminator: -log(1 - D)."""
    obs, act, next_s, next_term = inputs[:4]
    with torch.no_grad():
        return gail_reward(shaped(obs[sac_rows], act[sac_rows], next_s[:, sac_rows],
                                  next_term[:, sac_rows]))


def update_sac(sac: SAC, obs, act, next_obs, term, real, reward, v_abs, gamma: float) -> dict:
    """Step 3: one SAC step on the mixed D_env + D_gen rows (real marks the D_env ones); a
    terminated s' bootstraps from the absorbing state's value v_abs."""
    alpha = sac.log_alpha.detach().exp()
    with torch.no_grad():
        a2, log_pi2 = sac.actor.sample(*sac.actor(next_obs))
        q_next = torch.min(sac.qf1_t(next_obs, a2), sac.qf2_t(next_obs, a2)) - alpha * log_pi2
        target = critic_target(reward, q_next, term, gamma, v_abs)
    q_loss = critic_loss(sac.qf1, sac.qf2, obs, act, target)
    gradient_step(sac.q_opt, q_loss, MAX_GRAD_NORM)
    pi, log_pi = sac.actor.sample(*sac.actor(obs))
    loss = actor_loss(sac.qf1, sac.qf2, obs, pi, log_pi, alpha)
    gradient_step(sac.actor_opt, loss, MAX_GRAD_NORM)
    gradient_step(sac.alpha_opt, -(sac.log_alpha * (log_pi.detach() + sac.target_entropy)).mean())
    with torch.no_grad():
        torch._foreach_lerp_([*sac.qf1_t.parameters(), *sac.qf2_t.parameters()],
                             [*sac.qf1.parameters(), *sac.qf2.parameters()], TAU)
        neg_log_pi = -log_pi.detach().squeeze(-1)  # is the temperature driven by D_gen's states?
        return {"q_loss": q_loss.detach(), "actor_loss": loss.detach(), "alpha": alpha,
                "entropy_real": masked_mean(neg_log_pi, real),
                "entropy_gen": masked_mean(neg_log_pi, ~real)}


# ----------------------------------------------------------------------------------------------
# Main: setup, then Algorithm 1
# ----------------------------------------------------------------------------------------------
def main(args: Args) -> dict:
    args = resolve_defaults(args)
    validate(args)
    run_dir, ckpt_path, ck = open_run(args, RESUME_IGNORES)
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    env, eval_env = (make_noisy_env(args.env_id, args.noise_std, NOISE_MODE) for _ in range(2))
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    device, is_terminal = run_device(args), terminal_fn(args.env_id)
    expert = load_expert(args.env_id, args.noise_std, args.num_expert_trajs, args.demo_path,
                         device=device)
    np.random.seed(args.seed)  # collecting uncached demonstrations draws from the global RNGs
    torch.manual_seed(args.seed)
    net = make_learners(args, env, expert, device)
    actor, shaped, model = net.sac.actor, net.shaped, net.model
    steps = compiled_steps(args.compile, rollout=rollout_steps, disc_inputs=discriminator_inputs,
                           discriminator=update_discriminator, reward=learned_reward,
                           sac=update_sac)
    rollout = functools.partial(steps.rollout, actor, model, is_terminal, horizon=args.horizon)
    rb = ReplayBuffer(min(BUFFER_SIZE, args.total_timesteps), obs_dim, act_dim, device)
    G = int(round(args.max_synthetic_ratio * args.batch_size))  # D_gen rows drawn at every step
    gen_total = args.horizon * args.rollout_batch_size * (args.total_timesteps - args.starting_step)
    gen = ReplayBuffer(max(1, min(GEN_BUFFER_SIZE, gen_total)), obs_dim, act_dim, device)
    ramp = max(1, args.total_timesteps - args.starting_step)
    state = start_or_resume(ck, args, net, rb, gen, env, rng, run_dir, expert)
    log = EvalLog(run_dir, EVAL_FIELDS, state.step, ck is not None, args)  # and TensorBoard
    timer = Timer(state.step)

    # ---- Algorithm 1 ----
    for global_step in range(state.step, args.total_timesteps):
        timer.start()
        training = global_step >= args.starting_step
        interact(env, actor, model, state.ep, rb, rng, args.seed,
                 args.model_action_ratio if training else 0.0)  # lines 5-6
        step = global_step + 1
        if step in (args.starting_step, min(MODEL_BATCH_SIZE, args.starting_step)) \
                or step % ELITE_EVERY == 0:
            state.model_error = refresh_model(model, rb, args.num_elites)
        state.last["model_loss"] = update_model(model, net.model_opt, rb, rng)  # Step 1
        if training:
            frac = linear_schedule(global_step, args.starting_step, ramp)
            synthetic_rollouts(rollout, rb, gen, rng, args.rollout_batch_size)  # Step 1: D_gen
            batch = sample_batches(rb, gen, expert, rng, frac, G, args)  # line 7
            K = args.num_next_state_samples
            inputs = steps.disc_inputs(actor, model, is_terminal, batch, K)
            state.last.update(steps.discriminator(shaped, net.disc_opt, inputs, args.grad_penalty))
            reward = steps.reward(shaped, inputs, batch.sac_rows)  # Step 2's f, for Step 3
            v_abs = absorbing_value(gail_reward(shaped.absorbing.logit.detach()), args.gamma)
            rows = batch.sac_rows
            state.last.update(steps.sac(net.sac, batch.obs[rows], batch.actions[rows],
                                        batch.next_obs[rows], batch.terminated[rows],
                                        rows < 2 * args.batch_size, reward, v_abs, args.gamma))
        timer.stop(training)

        # ---- logs, evaluation, progress, checkpoints ----
        log.train(step, state.last, timer.sps(step), env.pop_finished())  # finished episodes too
        if step % args.eval_every == 0 or step == args.total_timesteps:
            ratio = args.max_synthetic_ratio * frac if training else 0.0
            log.write(evaluation_row(eval_env, net, is_terminal, state, step, ratio, timer, args))
        if step % LOG_EVERY == 0:
            print(progress_line(args, step, state, timer), flush=True)
        if step % args.checkpoint_every == 0 or step == args.total_timesteps:
            atomic_save(checkpoint_state(net, rb, gen, env, state, step, rng, args), ckpt_path)
    log.close()
    return finish_run(env, eval_env, actor.act, run_dir, args, state, timer, FINAL_EVAL_SEED_BASE)


@dataclasses.dataclass
class Learners:
    """The networks and optimisers of one run, under the names its checkpoint stores them by."""
    sac: SAC
    shaped: ShapedReward
    disc_opt: torch.optim.Optimizer
    model: GaussianEnsemble
    model_opt: torch.optim.Optimizer

    def modules(self) -> dict:
        s = self.sac
        return {"actor": s.actor, "qf1": s.qf1, "qf2": s.qf2, "qf1_t": s.qf1_t, "qf2_t": s.qf2_t,
                **self.shaped.parts(), "model": self.model, "q_opt": s.q_opt,
                "actor_opt": s.actor_opt, "alpha_opt": s.alpha_opt, "disc_opt": self.disc_opt,
                "model_opt": self.model_opt}


def make_learners(args: Args, env, expert, device) -> Learners:
    """SAC, the shaped reward (R and phi see states normalised by D_exp) and the ensemble T_hat."""
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    sac = make_sac(obs_dim, act_dim, low, high, (POLICY_HIDDEN, CRITIC_HIDDEN),
                   (args.policy_lr, args.q_lr, ALPHA_LR), INITIAL_ALPHA, device)
    shaped = ShapedReward(obs_dim, act_dim, DISC_HIDDEN, args.gamma, sac.actor.action_scale,
                          sac.actor.action_bias).to(device)
    disc_opt = make_disc_opt(shaped, args.disc_lr)
    shaped.norm.set(expert["obs"])
    model = GaussianEnsemble(args.ensemble_size, obs_dim, act_dim, MODEL_HIDDEN, args.num_elites)
    model = model.to(device)
    return Learners(sac, shaped, disc_opt, model, make_adam(model.parameters(), MODEL_LR))


@dataclasses.dataclass
class RunState:
    """What the loop carries from step to step besides networks and buffers."""
    step: int
    ep: Episode
    best_return: float = -math.inf
    model_error: float = float("nan")
    last: dict = dataclasses.field(default_factory=dict)
    demo_sha256: str | None = None  # of D_exp, which a resumed run must imitate too


def start_or_resume(ck, args: Args, net: Learners, rb, gen, env, rng, run_dir, expert):
    """A fresh run writes args.json and run_info.json; a resumed one, on the same demonstrations,
    restores every module, buffer, RNG and the episode in progress (its MuJoCo state included), so
    it continues exactly."""
    nan = torch.tensor(float("nan"))
    last = {k: nan for k in ("disc_loss", "expert_D", "policy_D", "model_loss", "q_loss",
                             "entropy_real", "entropy_gen")} | {"return": float("nan")}
    if ck is None:
        start_run(run_dir, args, expert["return_mean"])
        obs, _ = env.reset(seed=training_episode_seed(args.seed, 0))
        return RunState(0, Episode(obs), last=last, demo_sha256=expert["sha256"])
    check_same_data(ck, "demo_sha256", expert["sha256"], "demonstrations")
    env.reset(seed=training_episode_seed(args.seed, 0))  # gymnasium steps only after a reset
    restore_state(ck, net.modules(), {"rb": rb, "gen": gen}, rng)
    with torch.no_grad():
        net.sac.log_alpha.copy_(ck["log_alpha"])
    saved = dict(ck["episode"])
    set_env_state(env, saved.pop("env"))
    print(f"resumed {run_dir / 'checkpoint.pt'} at step {ck['step']}", flush=True)
    return RunState(ck["step"], Episode(**saved), ck["best_return"], ck["model_error"],
                    last | ck["last"], expert["sha256"])


def checkpoint_state(net: Learners, rb, gen, env, state: RunState, step, rng, args) -> dict:
    """Everything start_or_resume needs to continue exactly as if the run had not stopped."""
    episode = {**dataclasses.asdict(state.ep), "env": env_state(env)}
    return save_state(net.modules(), {"rb": rb, "gen": gen}, rng, args, step=step,
                      log_alpha=net.sac.log_alpha.detach().clone(), best_return=state.best_return,
                      episode=episode, model_error=state.model_error, last=dict(state.last),
                      demo_sha256=state.demo_sha256)


# ----------------------------------------------------------------------------------------------
# Evaluation and progress
# ----------------------------------------------------------------------------------------------
EVAL_FIELDS = ["step", "return_mean", "return_std", "best_return", "reward_corr", "R_corr",
               "model_error", "disc_loss", "expert_D", "policy_D", "absorbing_logit", "alpha",
               "synthetic_ratio", "entropy_real", "entropy_gen", "sps", "wall_s"]


def reward_correlations(episodes, actor: Actor, shaped: ShapedReward, model, is_terminal, k):
    """Pearson correlation of the learned SAC reward, and of R alone, with the true reward."""
    traj = {key: np.concatenate([e[key] for e in episodes]) for key in ("obs", "act", "rew")}
    device = actor.action_scale.device
    o, a = (torch.as_tensor(traj[k], dtype=torch.float32, device=device) for k in ("obs", "act"))
    with torch.no_grad():
        learned = gail_reward(shaped(o, a, *model_next_states(model, is_terminal, o, a, k)))
        return (pearson(learned.squeeze(-1).cpu().numpy(), traj["rew"]),
                pearson(shaped.R(o, a).squeeze(-1).cpu().numpy(), traj["rew"]))


def evaluation_row(eval_env, net: Learners, is_terminal, state: RunState, step, ratio, timer,
                   args: Args) -> dict:
    """The deterministic policy on the true (noisy) env, the same episodes every time, and the
    learned-vs-true reward correlation on them; the latest losses beside it."""
    episodes = policy_episodes(eval_env, net.sac.actor.act, args.eval_episodes, EVAL_SEED_BASE)
    rets = np.asarray([e["return"] for e in episodes])
    corr, r_corr = reward_correlations(episodes, net.sac.actor, net.shaped, net.model, is_terminal,
                                       args.num_next_state_samples)
    state.best_return = max(state.best_return, float(rets.mean()))
    state.last["return"] = float(rets.mean())
    last = {k: float(state.last[k]) for k in ("disc_loss", "expert_D", "policy_D", "entropy_real",
                                              "entropy_gen")}
    return {"step": step, "return_mean": float(rets.mean()), "return_std": float(rets.std()),
            "best_return": state.best_return, "reward_corr": corr, "R_corr": r_corr,
            "model_error": state.model_error, "length": mean_length(episodes), **last,
            "absorbing_logit": float(net.shaped.absorbing.logit.detach()),
            "alpha": float(net.sac.log_alpha.detach().exp()), "synthetic_ratio": ratio,
            "sps": timer.sps(step), "wall_s": time.time() - timer.wall0}


def progress_line(args: Args, step: int, state: RunState, timer: Timer) -> str:
    """One line per LOG_EVERY steps: the phase, the latest evaluation, speed and the time left at
    the learning phase's own rate (pre-training runs several times faster)."""
    head = f"{args.env_id} {Path(args.run_dir).name} step {step}/{args.total_timesteps}:"
    sps, err = timer.sps(step), f"model_err {state.model_error:.4f}"
    if step <= args.starting_step:
        left = hours_minutes((args.starting_step - step) / max(sps, 1e-9))
        return (f"{head} pre-training the model (STARTING_STEP {args.starting_step}) {err} "
                f"SPS {sps:.0f}, learning starts in {left}")
    body = (f"return {state.last['return']:.1f} (best {state.best_return:.1f})"
            if math.isfinite(state.best_return) else "no evaluation yet")
    rate = timer.train_sps() if math.isfinite(timer.train_sps()) else sps
    eta = hours_minutes((args.total_timesteps - step) / max(rate, 1e-9))
    return (f"{head} {body} disc_loss {float(state.last['disc_loss']):.3f} {err} SPS {rate:.0f} "
            f"ETA {eta}")


if __name__ == "__main__":
    sys.exit(run_cli(main, Args))
