"""Model-Enhanced IRL (ME-IRL) for continuous control, CleanRL-style, one file.

Reads top to bottom next to Algorithm 1 of the paper ("Enhancing Inverse Reinforcement Learning
through Encoding Dynamic Information in Reward Shaping", appendix "Algorithmic Framework"):

    python meirl_mujoco.py --env-id Hopper-v4                      # the paper's method and settings
    python meirl_mujoco.py --env-id InvertedPendulum-v4 --reward-shaping none --no-model-rollouts \
        --model-action-ratio 0                                     # the DAC baseline
    python meirl_mujoco.py --env-id Hopper-v4 --resume             # continue runs/meirl/<name>/

Per environment step t (Algorithm 1):
  interact with pi (Section 4.2 mixes in actions taken from model-predicted states) -> D_env;
  t < STARTING_STEP: pre-train the transition model T_hat by maximum likelihood on D_env;
  otherwise  Step 1: one MLE step of T_hat on D_env, H-step model rollouts -> D_gen;
             Step 2: one discriminator step, expert batch vs D_env batch, BCE of eq. (disc_loss);
             Step 3: one SAC step on a D_env + D_gen batch, reward log D - log(1 - D).

Decisions where the paper is silent are documented in docs/meirl_mujoco.md and next to the code.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from mujoco_demos import DemoError, check_env_id, get_demonstrations
from mujoco_demos import make_env as make_noisy_env

PENDULUMS = ("InvertedPendulum-v4", "InvertedDoublePendulum-v4")
Shaping = Literal["transition-aware", "none", "state-only", "sampled-next-state"]


@dataclasses.dataclass
class Args:
    # ---- task and data ----
    env_id: str = "Hopper-v4"
    """one of the five MuJoCo v4 tasks"""
    noise_std: float = 0.5
    """std of the agent-unknown Gaussian dynamics noise (0 = deterministic env)"""
    noise_mode: Literal["action", "state"] = "action"
    """where the noise enters (see mujoco_demos.GaussianDynamicsNoise)"""
    num_expert_trajs: int = 10
    """number of expert trajectories in D_exp"""
    demo_path: str | None = None
    """demonstration .npz to use (default: rollouts of the shipped expert, cached in demos/)"""
    demo_seed: int = 0
    """seed of the first expert episode when demonstrations are collected"""
    seed: int = 0
    """seed of torch, numpy and the env (the paper uses 0, 5, 10)"""
    total_timesteps: int | None = None
    """environment steps N (default: the paper's 100k for the pendulums, 1M otherwise)"""
    starting_step: int | None = None
    """STARTING_STEP: model-only pre-training steps (default: 1,000 pendulums, 10,000 others)"""
    # ---- method and ablations ----
    reward_shaping: Shaping = "transition-aware"
    """f(s,a): transition-aware R + g E_T[phi(s')] - phi (paper), none = R(s,a) (DAC),
    state-only = R(s) (AIRL state-only row of the paper's Table 1), sampled-next-state = R + g phi(s') - phi"""
    model_rollouts: bool = True
    """H-step synthetic rollouts into D_gen for SAC (--no-model-rollouts: the paper's mbirl_sac)"""
    terminal_handling: Literal["absorbing", "mask"] = "absorbing"
    """after a termination: absorbing = DAC's absorbing state, whose reward (a learned discriminator logit)
    the critic bootstraps as r_abs / (1 - gamma); mask = no bootstrap, zero reward (survival bias, NOTES.md)"""
    absorbing_lr: float = 3e-2
    """learning rate of the absorbing state's logit (one scalar, so Adam moves it about this much per step; at 3e-4
    it stayed above the policy's per-step logits and dying paid, see docs/meirl_mujoco.md)"""
    disc_negatives: Literal["policy-actions", "replay"] = "policy-actions"
    """the discriminator's policy samples: D_env states with actions drawn from the current pi (policy-actions),
    or the stored D_env actions of older policies (replay; the literal reading of Algorithm 1, which makes the
    optimal f depend on pi / pi_old and blow up, see docs/meirl_mujoco.md). sampled-next-state always uses replay"""
    policy_reward: Literal["logit", "soft-logit", "f"] = "soft-logit"
    """SAC reward: logit = log D - log(1-D) = f - log pi(a|s) per stored (s, a) (paper, Section 4.1); soft-logit =
    the same objective with its -log pi taken as one more unit of SAC temperature (reward f, temperature alpha + 1);
    f = f alone, temperature alpha (the entropy counted once, NOTES.md)"""
    plain_sac: bool = False
    """train SAC on the true env reward: no discriminator, no model (speed baseline, oracle)"""
    # ---- SAC (hyper-parameter table) ----
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """target-critic smoothing coefficient (CleanRL default; not in the table)"""
    batch_size: int = 128
    """minibatch size of SAC, the discriminator (per side) and the model (per member)"""
    buffer_size: int = 1_000_000
    """capacity of D_env"""
    policy_lr: float = 3e-4
    """actor learning rate"""
    q_lr: float = 3e-4
    """critic learning rate"""
    alpha_lr: float = 3e-4
    """entropy-coefficient learning rate (target entropy -|A|)"""
    max_grad_norm: float = 10.0
    """gradient-norm clip for actor, critics, discriminator and model"""
    policy_hidden: int = 64
    """policy width ([64, 64], tanh)"""
    critic_hidden: int = 128
    """critic width ([128, 128], ReLU)"""
    # ---- discriminator ----
    disc_lr: float = 3e-4
    """learning rate of R and phi"""
    disc_hidden: int = 100
    """width of R and phi ([100, 100], ReLU)"""
    num_next_state_samples: int = 1
    """K: E_T[phi(s')] is the mean of phi over K samples s' per (s,a), each drawn from a random elite"""
    grad_penalty: float = 0.0
    """coefficient of a DAC-style penalty (|grad (R - phi)| - 1)^2 on expert/policy interpolates (0 = off, paper)"""
    # ---- transition model ----
    ensemble_size: int = 7
    """members of the Gaussian ensemble"""
    num_elites: int = 5
    """members used for prediction, lowest held-out error"""
    model_hidden: int = 256
    """model width ([256, 256]; the paper's model-capacity ablation varies it from 8 to 256)"""
    model_lr: float = 3e-4
    """model learning rate"""
    model_batch_size: int = 128
    """transitions per member in each model step (bootstrapped per member)"""
    model_train_every: int = 1
    """one model MLE step every this many env steps (1 = the paper's table; larger trades accuracy for speed)"""
    holdout_every: int = 10
    """every this-many-th real transition is held out from model training, for elite selection"""
    elite_every: int = 1000
    """steps between refreshing the model's input normaliser and re-selecting elites"""
    # ---- synthetic data and distribution shift ----
    horizon: int = 4
    """H: length of synthetic model rollouts"""
    rollout_batch_size: int = 32
    """model rollouts started from D_env states per step (the paper gives no number)"""
    rollout_every: int = 1
    """start rollout_every * rollout_batch_size rollouts every rollout_every steps (same data rate, fewer calls)"""
    rollout_sampling: Literal["sample", "mean"] = "sample"
    """synthetic s': a sample of a random elite's Gaussian (MBPO), or that elite's mean (no sampled noise)"""
    max_synthetic_ratio: float = 0.5
    """final share of D_gen data in SAC batches (grows linearly from 0 after STARTING_STEP)"""
    gen_buffer_size: int = 1_000_000
    """final capacity of D_gen (grows linearly from 0 after STARTING_STEP)"""
    model_action_ratio: float = 0.1
    """Section 4.2: share of env steps whose action comes from the model-predicted state (0 = off)"""
    # ---- evaluation, logging, checkpoints ----
    eval_every: int | None = None
    """steps between evaluations (default: 1,000 pendulums, 10,000 others, as in the paper)"""
    eval_episodes: int = 10
    """deterministic-policy episodes per evaluation"""
    log_every: int = 2000
    """steps between progress lines"""
    checkpoint_every: int = 10_000
    """steps between full checkpoints (also written at the end)"""
    run_dir: str | None = None
    """output folder (default: runs/meirl/<env>__<method>__std<s>__n<N>__seed<seed>)"""
    resume: bool = False
    """continue from run_dir/checkpoint.pt"""
    threads: int = 1
    """torch CPU threads"""


def resolve_defaults(args: Args) -> Args:
    """Fill the paper's per-task defaults (Implementation Details, hyper-parameter table)."""
    check_env_id(args.env_id)
    small = args.env_id in PENDULUMS
    fill = {}
    if args.total_timesteps is None:
        fill["total_timesteps"] = 100_000 if small else 1_000_000
    if args.starting_step is None:
        fill["starting_step"] = 1_000 if small else 10_000
    if args.eval_every is None:
        fill["eval_every"] = 1_000 if small else 10_000
    if args.run_dir is None:
        method = "sac" if args.plain_sac else args.reward_shaping + ("" if args.model_rollouts else "__norollouts")
        fill["run_dir"] = (f"runs/meirl/{args.env_id}__{method}__std{args.noise_std:g}__n{args.num_expert_trajs}"
                           f"__seed{args.seed}")
    return dataclasses.replace(args, **fill)


def validate(args: Args) -> None:
    """One clear line for every impossible argument, before anything is written."""
    check_env_id(args.env_id)
    if not math.isfinite(args.noise_std) or args.noise_std < 0:
        raise DemoError(f"--noise-std must be a finite number >= 0, got {args.noise_std}")
    positive = ("num_expert_trajs", "total_timesteps", "batch_size", "buffer_size", "policy_hidden", "critic_hidden",
                "disc_hidden", "num_next_state_samples", "ensemble_size", "num_elites", "model_hidden",
                "holdout_every", "elite_every", "model_batch_size", "model_train_every", "horizon",
                "rollout_batch_size", "rollout_every", "gen_buffer_size", "eval_every",
                "eval_episodes", "log_every", "checkpoint_every", "threads")
    for name in positive:
        if getattr(args, name) <= 0:
            raise DemoError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if not 0 <= args.starting_step < args.total_timesteps:
        raise DemoError(f"--starting-step must be in [0, total-timesteps), got {args.starting_step}")
    if args.holdout_every < 2:
        raise DemoError(f"--holdout-every must be >= 2 (1 would hold out every transition), got {args.holdout_every}")
    if args.num_elites > args.ensemble_size:
        raise DemoError(f"--num-elites ({args.num_elites}) cannot exceed --ensemble-size ({args.ensemble_size})")
    for name in ("max_synthetic_ratio", "model_action_ratio"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise DemoError(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(args, name)}")
    for name in ("gamma", "tau"):
        if not 0.0 < getattr(args, name) <= 1.0:
            raise DemoError(f"--{name} must be in (0, 1], got {getattr(args, name)}")
    for name in ("policy_lr", "q_lr", "alpha_lr", "disc_lr", "absorbing_lr", "model_lr", "max_grad_norm"):
        if not getattr(args, name) > 0:
            raise DemoError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.grad_penalty < 0:
        raise DemoError(f"--grad-penalty must be >= 0, got {args.grad_penalty}")


def make_env(args: Args):
    """The paper's stochastic task: gymnasium v4 env (TimeLimit 1000) + agent-unknown noise."""
    return make_noisy_env(args.env_id, args.noise_std, args.noise_mode)


# ----------------------------------------------------------------------------------------------
# Termination: what the model's synthetic next states mean for the episode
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
        healthy = ((o[..., 1:].abs() < 100).all(-1) & (o[..., 0] > 0.7) & (o[..., 1].abs() < 0.2))
        return ~torch.isfinite(o).all(-1) | ~healthy

    def walker(o):
        healthy = (o[..., 0] > 0.8) & (o[..., 0] < 2.0) & (o[..., 1] > -1.0) & (o[..., 1] < 1.0)
        return ~torch.isfinite(o).all(-1) | ~healthy

    def never(o):
        return ~torch.isfinite(o).all(-1)

    return {"InvertedPendulum-v4": inverted_pendulum, "InvertedDoublePendulum-v4": inverted_double_pendulum,
            "Hopper-v4": hopper, "Walker2d-v4": walker, "HalfCheetah-v4": never}[env_id]


# ----------------------------------------------------------------------------------------------
# The paper's maths as small pure functions
# ----------------------------------------------------------------------------------------------
def shaping_term(phi_s, next_phi, gamma):
    """gamma E_T[phi(s')] - phi(s) of eq. (def::transition_reward); next_phi is 0 at terminal s'."""
    return gamma * next_phi - phi_s


def shaped_reward(R_sa, phi_s, next_phi, gamma):
    """f_theta(s,a,T) = R_theta(s,a) + gamma E_T[phi_theta(s')] - phi_theta(s), eq. (equation::discriminator)."""
    return R_sa + shaping_term(phi_s, next_phi, gamma)


def discriminator_logit(f, log_pi):
    """D = exp(f) / (exp(f) + pi(a|s)) = sigmoid(f - log pi): the logit, kept in log space for stability."""
    return f - log_pi


def disc_loss(logit_expert, logit_policy):
    """Eq. (disc_loss): -E_exp[log D] - E_pi[log(1 - D)], computed from logits."""
    return -F.logsigmoid(logit_expert).mean() - F.logsigmoid(-logit_policy).mean()


def negative_samples(actor, mean, log_std, stored_actions, kind: str):
    """Actions and log pi(a|s) of the discriminator's policy side on D_env states. AIRL's D = exp(f) / (exp(f) +
    pi) is optimal at f* = log rho_E(s,a) / rho(s) only if its negatives come from this pi; with stored actions of
    older policies pi_old, f* = log rho_E(s,a) + log pi(a|s) - log rho(s) pi_old(a|s), which diverges as pi
    sharpens (docs/meirl_mujoco.md: the InvertedPendulum collapse)."""
    if kind == "policy-actions":
        return actor.sample(mean, log_std)
    return stored_actions, actor.log_prob(mean, log_std, stored_actions)


def policy_reward_from_logit(logit, f, kind: str):
    """Section 4.1: log D - log(1 - D) = logit = f - log pi; 'soft-logit' moves the -log pi into SAC's temperature
    (see extra_temperature) and 'f' drops it (NOTES.md: entropy counted twice), so both pay f per step."""
    return logit if kind == "logit" else f


def extra_temperature(kind: str) -> float:
    """Temperature added to SAC's alpha. With reward f - log pi(a|s) for the current pi, the soft Bellman backup
    of SAC at temperature alpha equals that of reward f at temperature alpha + 1 (Q' = Q + log pi), so
    'soft-logit' optimises the paper's objective without evaluating log pi at stale replay actions, where
    -log pi is huge and biases the critic towards actions pi has abandoned."""
    return 1.0 if kind == "soft-logit" else 0.0


def absorbing_value(r_abs, gamma):
    """Soft value of DAC's absorbing state: reward r_abs forever, no action choice, so no entropy term."""
    return r_abs / (1.0 - gamma)


def critic_target(reward, q_next, terminal, gamma, terminal_value):
    """r + gamma V(s'): V(s') = soft Q of the next action, or the absorbing value at a termination
    (0 with --terminal-handling mask); truncated transitions are not terminal, so they bootstrap."""
    return reward + gamma * torch.where(terminal, terminal_value, q_next)


def expected_next_potential(phi_next, terminal):
    """E_T[phi(s')] from K samples [K, B, 1]: a terminal s' is absorbing with potential 0."""
    return torch.where(terminal.unsqueeze(-1), torch.zeros_like(phi_next), phi_next).mean(0)


def squashed_gaussian_log_prob(x, mean, log_std, action_scale):
    """log pi(a|s) for a = scale * tanh(x) + bias, x ~ N(mean, std); log(1 - tanh(x)^2) written as
    2 (log 2 - x - softplus(-2x)), which stays finite for large |x|."""
    normal = -0.5 * ((x - mean) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - x - F.softplus(-2.0 * x)) + torch.log(action_scale)
    return (normal - log_det).sum(-1, keepdim=True)


def action_to_pre_tanh(action, action_scale, action_bias, eps=1e-6):
    """atanh of the action in [-1, 1], clipped inside the bounds first so that expert actions at
    +-1 get a finite log-probability (NOTES.md; imitation PR #444)."""
    y = ((action - action_bias) / action_scale).clamp(-1.0 + eps, 1.0 - eps)
    return torch.atanh(y)


def soft_bound_log_var(raw, max_log_var, min_log_var):
    """mbrl-lib's soft clamp: max - softplus(max - lv), then min + softplus(lv - min)."""
    lv = max_log_var - F.softplus(max_log_var - raw)
    return min_log_var + F.softplus(lv - min_log_var)


def gaussian_nll(mean, log_var, target):
    """Per-member Gaussian NLL (constants dropped), averaged over batch and dims: [E]."""
    return (((mean - target) ** 2) * torch.exp(-log_var) + log_var).mean((1, 2))


def select_elites(heldout_error, num_elites):
    """The num_elites members with the lowest held-out one-step error (MBPO/mbrl-lib)."""
    return torch.argsort(heldout_error)[:num_elites]


def linear_schedule(step, start, ramp_steps):
    """Fraction in [0, 1] growing linearly from STARTING_STEP (Implementation Details: D_gen share and size)."""
    return min(1.0, max(0.0, (step - start + 1) / ramp_steps))


def pearson(x, y):
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 2 or x.std() == 0 or y.std() == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


# ----------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------
def mlp(inp, hidden, out, act=nn.ReLU):
    return nn.Sequential(nn.Linear(inp, hidden), act(), nn.Linear(hidden, hidden), act(), nn.Linear(hidden, out))


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy, [64, 64] tanh (hyper-parameter table)."""

    def __init__(self, obs_dim, act_dim, low, high, hidden):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh())
        self.mean = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        self.register_buffer("action_scale", torch.as_tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.as_tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, obs):
        h = self.trunk(obs)
        log_std = torch.tanh(self.log_std(h))
        return self.mean(h), LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)

    def sample(self, mean, log_std):
        """Reparameterised action and its log-probability."""
        x = mean + log_std.exp() * torch.randn_like(mean)
        action = torch.tanh(x) * self.action_scale + self.action_bias
        return action, squashed_gaussian_log_prob(x, mean, log_std, self.action_scale)

    def log_prob(self, mean, log_std, action):
        """log pi(a|s) of given (e.g. expert) actions, finite at the bounds."""
        x = action_to_pre_tanh(action, self.action_scale, self.action_bias)
        return squashed_gaussian_log_prob(x, mean, log_std, self.action_scale)

    def deterministic(self, mean):
        return torch.tanh(mean) * self.action_scale + self.action_bias


class SoftQNetwork(nn.Module):
    """Critic, [128, 128] ReLU."""

    def __init__(self, obs_dim, act_dim, hidden):
        super().__init__()
        self.net = mlp(obs_dim + act_dim, hidden, 1)

    def forward(self, obs, act):
        return self.net(torch.cat([obs, act], -1))


class Normaliser(nn.Module):
    """Fixed per-dimension affine map; the same one is applied to s and s' (NOTES.md: otherwise
    gamma phi(s') - phi(s) stops telescoping)."""

    def __init__(self, dim):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def set(self, data):
        self.mean.copy_(data.mean(0))
        self.std.copy_(data.std(0).clamp_min(1e-3))

    def forward(self, x):
        return (x - self.mean) / self.std


class GaussianEnsemble(nn.Module):
    """E Gaussian MLPs [in, 256, 256, 2 * obs] predicting the state change s' - s with a soft-bounded,
    learned log-variance (mbrl-lib GaussianMLP). Weights are [E, in, out] so every member runs in one
    batched matmul; `params` runs a chosen subset of members instead (the elites)."""

    def __init__(self, ensemble_size, obs_dim, act_dim, hidden, num_elites):
        super().__init__()
        self.obs_dim = obs_dim
        dims = [obs_dim + act_dim, hidden, hidden, 2 * obs_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            bound = 1.0 / math.sqrt(d_in)  # nn.Linear's default initialisation, per member
            self.weights.append(nn.Parameter(torch.empty(ensemble_size, d_in, d_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(ensemble_size, 1, d_out).uniform_(-bound, bound)))
        self.max_log_var = nn.Parameter(torch.full((obs_dim,), 0.5))
        self.min_log_var = nn.Parameter(torch.full((obs_dim,), -10.0))
        self.input_norm = Normaliser(obs_dim + act_dim)
        self.register_buffer("elites", torch.arange(num_elites))

    def forward(self, obs, act, params=None):
        """obs, act: [G, B, *]; G == E, or G == len(params[0][0]) for a chosen subset of members
        (params: [(weight, bias)] per layer). Returns mean and log-variance of s' - s."""
        x = self.input_norm(torch.cat([obs, act], -1))
        params = params if params is not None else list(zip(self.weights, self.biases))
        for i, (w, b) in enumerate(params):
            x = torch.baddbmm(b, x, w)
            if i < len(params) - 1:
                x = F.relu(x)
        mean, raw = x.split(self.obs_dim, -1)
        return mean, soft_bound_log_var(raw, self.max_log_var, self.min_log_var)

    def elite_params(self):
        """The elites' weights, gathered once per model update (fused Adam does not bump tensor version
        counters, so the owner calls weights_changed() after every step, elite change or load)."""
        if getattr(self, "_elite_cache", None) is None:
            with torch.no_grad():
                self._elite_cache = [(w.index_select(0, self.elites), b.index_select(0, self.elites))
                                     for w, b in zip(self.weights, self.biases)]
        return self._elite_cache

    def weights_changed(self):
        self._elite_cache = None

    def loss(self, obs, act, next_obs):
        """Maximum likelihood (Algorithm 1, Step 1): NLL summed over members + 0.01 (sum max - sum min)."""
        mean, log_var = self(obs, act)
        nll = gaussian_nll(mean, log_var, next_obs - obs).sum()
        return nll + 0.01 * (self.max_log_var.sum() - self.min_log_var.sum())

    @torch.no_grad()
    def heldout_mse(self, obs, act, next_obs):
        """Per-member one-step error of the mean prediction on held-out transitions: [E]."""
        e = self.weights[0].shape[0]
        mean, _ = self(obs.expand(e, -1, -1), act.expand(e, -1, -1))
        return ((obs + mean - next_obs) ** 2).mean((1, 2))

    @torch.no_grad()
    def sample_next(self, obs, act, num_samples=1, noise=True):
        """s' ~ T_hat(.|s,a) from the elite mixture: [K, B, obs]. The K*B rows are shuffled and split into
        equal groups, one per elite, so each row gets a uniformly random elite and the whole batch costs
        one member-forward per row, in one batched matmul per layer (no loop over members)."""
        k, b = num_samples, obs.shape[0]
        n = k * b
        obs_k, act_k = (obs.repeat(k, 1), act.repeat(k, 1)) if k > 1 else (obs, act)
        params = self.elite_params()
        g = len(self.elites)
        if n < g:  # fewer rows than elites: n distinct random elites
            pick = torch.randperm(g)[:n]
            params, g = [(w.index_select(0, pick), bb.index_select(0, pick)) for w, bb in params], n
        perm = torch.randperm(n)
        per = -(-n // g)
        pad = g * per - n
        idx = torch.cat([perm, perm[:pad]]) if pad else perm
        o, a = obs_k[idx].view(g, per, -1), act_k[idx].view(g, per, -1)
        mean, log_var = self(o, a, params)
        s2 = o + mean + (0.5 * log_var).exp() * torch.randn_like(mean) if noise else o + mean
        s2 = s2.reshape(g * per, -1)[:n]
        out = torch.empty_like(obs_k)
        out[perm] = s2  # row j of s2 was computed for input row perm[j]
        return out.view(k, b, -1)


# ----------------------------------------------------------------------------------------------
# Buffers
# ----------------------------------------------------------------------------------------------
class ReplayBuffer:
    """Flat numpy ring buffer of (s, a, s', r_env, terminated); truncation is not stored as done."""

    KEYS = ("obs", "actions", "next_obs", "rewards", "terminated")

    def __init__(self, capacity, obs_dim, act_dim):
        self.capacity, self.pos, self.size = capacity, 0, 0
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, act_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.rewards = np.zeros((capacity, 1), np.float32)
        self.terminated = np.zeros((capacity, 1), bool)

    def add_batch(self, obs, actions, next_obs, rewards, terminated):
        n = len(obs)
        idx = (self.pos + np.arange(n)) % self.capacity
        for k, v in zip(self.KEYS, (obs, actions, next_obs, rewards, terminated)):
            getattr(self, k)[idx] = np.asarray(v).reshape(n, -1)
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)
        return idx

    def get(self, idx):
        return [torch.from_numpy(getattr(self, k)[idx]) for k in self.KEYS]

    def recent_indices(self, window, n, rng):
        """n indices among the `window` most recent items: D_gen's growing capacity (older items fall out)."""
        window = max(1, min(window, self.size))
        return (self.pos - 1 - rng.integers(0, window, n)) % self.capacity

    def state(self):
        """Contents oldest first, so a resumed run may use a larger capacity."""
        order = (self.pos - self.size + np.arange(self.size)) % self.capacity
        return {"size": self.size, **{k: getattr(self, k)[order] for k in self.KEYS}}

    def load(self, s):
        if s["size"] > self.capacity:
            raise DemoError(f"checkpoint buffer holds {s['size']} items, more than the capacity {self.capacity}")
        for k in self.KEYS:
            getattr(self, k)[: s["size"]] = s[k]
        self.size, self.pos = s["size"], s["size"] % self.capacity


def load_expert(args: Args, obs_dim: int, act_dim: int) -> dict:
    """D_exp: the first num_expert_trajs episodes of the demonstrations, as tensors."""
    demos = get_demonstrations(args.env_id, args.noise_std, args.num_expert_trajs, args.demo_seed, args.noise_mode,
                               args.demo_path)
    starts = demos["episode_starts"]
    if len(starts) < args.num_expert_trajs:
        raise DemoError(f"demonstrations hold {len(starts)} trajectories, --num-expert-trajs asks for "
                        f"{args.num_expert_trajs}")
    end = starts[args.num_expert_trajs] if len(starts) > args.num_expert_trajs else len(demos["observations"])
    return {"obs": torch.as_tensor(demos["observations"][:end], dtype=torch.float32),
            "actions": torch.as_tensor(demos["actions"][:end], dtype=torch.float32),
            "next_obs": torch.as_tensor(demos["next_observations"][:end], dtype=torch.float32),
            "terminated": torch.as_tensor(demos["terminated"][:end], dtype=torch.bool).view(-1, 1),
            "return_mean": float(np.mean(demos["episode_returns"][: args.num_expert_trajs]))}


# ----------------------------------------------------------------------------------------------
# Files: atomic writes, run directory
# ----------------------------------------------------------------------------------------------
def atomic_save(obj, path: Path) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    os.close(fd)
    torch.save(obj, tmp)
    os.replace(tmp, path)


def truncate_csv(path: Path, max_step: int) -> None:
    """On resume, drop log rows written after the checkpoint, so the CSV has each step once."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    keep = rows[:1] + [r for r in rows[1:] if int(r[0]) <= max_step]
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w", newline="") as f:
        csv.writer(f).writerows(keep)
    os.replace(tmp, path)


RESUME_MUST_MATCH = ("env_id", "noise_std", "noise_mode", "seed", "reward_shaping", "model_rollouts",
                     "policy_reward", "plain_sac", "num_expert_trajs", "ensemble_size", "model_hidden",
                     "terminal_handling")
EVAL_FIELDS = ["step", "return_mean", "return_std", "best_return", "reward_corr", "R_corr", "model_error",
               "disc_loss", "expert_D", "policy_D", "absorbing_logit", "alpha", "synthetic_ratio", "entropy_real", "entropy_gen", "sps", "wall_s"]


# ----------------------------------------------------------------------------------------------
# Main loop
# ----------------------------------------------------------------------------------------------
def main(args: Args) -> dict:
    args = resolve_defaults(args)
    validate(args)
    run_dir = Path(args.run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    if args.resume and not ckpt_path.is_file():
        raise DemoError(f"--resume given but {ckpt_path} does not exist")
    if not args.resume and run_dir.exists() and any(run_dir.iterdir()):
        raise DemoError(f"{run_dir} already holds a run: pass --resume to continue it or choose another --run-dir")
    ck = torch.load(ckpt_path, map_location="cpu", weights_only=False) if args.resume else None
    if ck is not None:
        old = ck["args"]
        diff = [k for k in RESUME_MUST_MATCH if old[k] != getattr(args, k)]
        if diff:
            raise DemoError(f"--resume with different {', '.join(diff)} than {ckpt_path} was written with")
    torch.set_num_threads(args.threads)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    env = make_env(args)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    expert = None if args.plain_sac else load_expert(args, obs_dim, act_dim)  # validated before run_dir exists
    # seeded again: collecting uncached demonstrations draws from the global RNGs, and the same seed must give
    # the same networks whether or not demos/ already held them
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    is_terminal = terminal_fn(args.env_id)
    run_dir.mkdir(parents=True, exist_ok=True)

    # ---- networks (hyper-parameter table) ----
    actor = Actor(obs_dim, act_dim, low, high, args.policy_hidden)
    qf1, qf2 = SoftQNetwork(obs_dim, act_dim, args.critic_hidden), SoftQNetwork(obs_dim, act_dim, args.critic_hidden)
    qf1_t = SoftQNetwork(obs_dim, act_dim, args.critic_hidden)
    qf2_t = SoftQNetwork(obs_dim, act_dim, args.critic_hidden)
    qf1_t.load_state_dict(qf1.state_dict())
    qf2_t.load_state_dict(qf2.state_dict())
    q_params = list(qf1.parameters()) + list(qf2.parameters())
    q_target_params = list(qf1_t.parameters()) + list(qf2_t.parameters())
    # fused Adam: one kernel per step instead of a dozen per tensor (it was a third of the model step's time)
    q_opt = torch.optim.Adam(q_params, lr=args.q_lr, fused=True)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.policy_lr, fused=True)
    target_entropy = -float(act_dim)
    log_alpha = torch.zeros(1, requires_grad=True)
    alpha_opt = torch.optim.Adam([log_alpha], lr=args.alpha_lr, fused=True)

    use_disc = not args.plain_sac
    use_phi = use_disc and args.reward_shaping in ("transition-aware", "sampled-next-state")
    use_model = use_disc and (args.reward_shaping == "transition-aware" or args.model_rollouts
                              or args.model_action_ratio > 0)
    r_in = obs_dim if args.reward_shaping == "state-only" else obs_dim + act_dim
    reward_net = mlp(r_in, args.disc_hidden, 1)
    potential_net = mlp(obs_dim, args.disc_hidden, 1)
    # the discriminator's logit at the absorbing state (DAC): one learned scalar, actions do not matter there
    absorbing = nn.Module()
    absorbing.logit = nn.Parameter(torch.zeros(1))
    use_absorbing = use_disc and args.terminal_handling == "absorbing"
    resample_negatives = (use_disc and args.disc_negatives == "policy-actions"
                          and args.reward_shaping != "sampled-next-state")
    disc_params = (list(reward_net.parameters()) + (list(potential_net.parameters()) if use_phi else [])
                   + ([absorbing.logit] if use_absorbing else []))
    # the absorbing logit is one scalar, so Adam moves it by about its learning rate per step: its own
    # param group lets that rate be raised without touching R and phi
    disc_groups = [{"params": [p for p in disc_params if p is not absorbing.logit]}]
    if use_absorbing:
        disc_groups.append({"params": [absorbing.logit], "lr": args.absorbing_lr})
    disc_opt = torch.optim.Adam(disc_groups, lr=args.disc_lr, fused=True)
    # R and phi see states normalised by the expert data's statistics: fixed for the whole run
    disc_norm = Normaliser(obs_dim)
    if expert is not None:
        disc_norm.set(expert["obs"])
    model = GaussianEnsemble(args.ensemble_size, obs_dim, act_dim, args.model_hidden, args.num_elites)
    model_opt = torch.optim.Adam(model.parameters(), lr=args.model_lr, fused=True)

    # ---- buffers: D_env (with a held-out split for the model), D_gen ----
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim)
    gen_total = args.horizon * args.rollout_batch_size * (args.total_timesteps - args.starting_step)
    gen = ReplayBuffer(max(1, min(args.gen_buffer_size, gen_total)) if use_model and args.model_rollouts else 1,
                       obs_dim, act_dim)
    ramp = max(1, args.total_timesteps - args.starting_step)

    modules = {"actor": actor, "qf1": qf1, "qf2": qf2, "qf1_t": qf1_t, "qf2_t": qf2_t, "reward_net": reward_net,
               "potential_net": potential_net, "absorbing": absorbing, "disc_norm": disc_norm, "model": model,
               "q_opt": q_opt,
               "actor_opt": actor_opt, "alpha_opt": alpha_opt, "disc_opt": disc_opt, "model_opt": model_opt}
    start_step, episodes, best_return = 0, 0, -math.inf
    if ck is not None:
        for k, m in modules.items():
            m.load_state_dict(ck[k])
        model.weights_changed()
        with torch.no_grad():
            log_alpha.copy_(ck["log_alpha"])
        rb.load(ck["rb"])
        gen.load(ck["gen"])
        start_step, episodes, best_return = ck["step"], ck["episodes"], ck["best_return"]
        rng.bit_generator.state = ck["np_rng"]
        torch.set_rng_state(ck["torch_rng"])
        truncate_csv(run_dir / "eval.csv", start_step)
        print(f"resumed {ckpt_path} at step {start_step}", flush=True)
    else:
        (run_dir / "args.json").write_text(json.dumps(dataclasses.asdict(args), indent=2) + "\n")

    def checkpoint(step):
        atomic_save({**{k: m.state_dict() for k, m in modules.items()}, "log_alpha": log_alpha.detach().clone(),
                     "rb": rb.state(), "gen": gen.state(), "step": step, "episodes": episodes,
                     "best_return": best_return, "np_rng": rng.bit_generator.state,
                     "torch_rng": torch.get_rng_state(), "args": dataclasses.asdict(args)}, ckpt_path)

    def real_split(n):
        """Indices 0..n-1 of D_env split into model-training and held-out transitions (fixed by position)."""
        ids = np.arange(n)
        held = ids % args.holdout_every == args.holdout_every - 1
        return ids[~held], ids[held]

    def refresh_model(step):
        """Refresh T_hat's input normaliser from D_env and pick the elites by held-out error."""
        train_ids, held_ids = real_split(rb.size)
        o, a, o2, _, _ = rb.get(train_ids)
        model.input_norm.set(torch.cat([o, a], -1))
        if len(held_ids) == 0:
            return float("nan")
        o, a, o2, _, _ = rb.get(held_ids[-5000:])
        err = model.heldout_mse(o[None], a[None], o2[None])
        model.elites.copy_(select_elites(err, args.num_elites))
        model.weights_changed()
        return float(err[model.elites].mean())

    def reward_input(obs, act):
        """R's input: normalised state (and action scaled to [-1, 1] unless state-only)."""
        if args.reward_shaping == "state-only":
            return disc_norm(obs)
        return torch.cat([disc_norm(obs), (act - actor.action_bias) / actor.action_scale], -1)

    def next_potential(next_obs, terminal):
        """E_T[phi(s')] for transition-aware (next_obs [K, B, obs] model samples), phi(s') of the observed
        s' for sampled-next-state ([1, B, obs]); zero at terminal s' either way."""
        return expected_next_potential(potential_net(disc_norm(next_obs)), terminal)

    def shaped_f(obs, act, next_obs, terminal):
        """f_theta(s, a, T) of the chosen --reward-shaping."""
        R = reward_net(reward_input(obs, act))
        if not use_phi:
            return R
        return shaped_reward(R, potential_net(disc_norm(obs)), next_potential(next_obs, terminal), args.gamma)

    def next_states_for_f(obs, act, real_next, real_term):
        """What E_T averages over: K samples of the elite mixture (transition-aware), else the observed s'."""
        if args.reward_shaping == "transition-aware":
            s2 = model.sample_next(obs, act, args.num_next_state_samples)
            term = is_terminal(s2)  # a non-finite prediction counts as terminal, then is zeroed for phi
            return torch.nan_to_num(s2, nan=0.0, posinf=0.0, neginf=0.0), term
        return real_next[None], real_term.view(1, -1)

    def gradient_penalty(obs, act, n_expert):
        """DAC-style (|grad_x g(x)| - 1)^2 on expert/policy interpolates, g = R - phi (the part of f that
        depends on (s, a) directly; the model term is left out to keep it cheap)."""
        eps = torch.rand(n_expert, 1)
        x_r = reward_input(obs, act)
        x_r = (eps * x_r[:n_expert] + (1 - eps) * x_r[n_expert:]).requires_grad_(True)
        g = reward_net(x_r).sum()
        inputs = [x_r]
        if use_phi:
            x_p = disc_norm(obs)
            x_p = (eps * x_p[:n_expert] + (1 - eps) * x_p[n_expert:]).requires_grad_(True)
            g = g - potential_net(x_p).sum()
            inputs.append(x_p)
        grads = torch.autograd.grad(g, inputs, create_graph=True)
        norm = torch.cat(grads, -1).norm(dim=-1)
        return ((norm - 1.0) ** 2).mean()

    # ---- logging ----
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(run_dir / "tb"))
    eval_file = open(run_dir / "eval.csv", "a", newline="")
    eval_log = csv.writer(eval_file)
    if eval_file.tell() == 0:
        eval_log.writerow(EVAL_FIELDS)
    eval_env = make_env(args)
    last = {"disc_loss": torch.tensor(float("nan")), "expert_D": torch.tensor(float("nan")),
            "policy_D": torch.tensor(float("nan")), "model_loss": torch.tensor(float("nan")),
            "q_loss": torch.tensor(float("nan")), "return": float("nan"), "model_error": float("nan"),
            "entropy_real": torch.tensor(float("nan")), "entropy_gen": torch.tensor(float("nan"))}

    def evaluate(step):
        """Deterministic policy on the true (noisy) env; learned-vs-true reward correlation on these rollouts."""
        rets, traj = [], {k: [] for k in ("obs", "act", "next_obs", "term", "rew")}
        for i in range(args.eval_episodes):
            o, _ = eval_env.reset(seed=10_000_000 + i)  # the same episodes at every evaluation
            done, ret = False, 0.0
            while not done:
                with torch.no_grad():
                    a = actor.deterministic(actor(torch.as_tensor(o, dtype=torch.float32)[None])[0])[0].numpy()
                o2, r, term, trunc, _ = eval_env.step(a)
                for k, v in zip(traj, (o, a, o2, term, r)):
                    traj[k].append(v)
                ret += r
                o, done = o2, term or trunc
            rets.append(ret)
        corr, r_corr = float("nan"), float("nan")
        if use_disc:
            o, a, o2 = (torch.as_tensor(np.asarray(traj[k]), dtype=torch.float32) for k in ("obs", "act", "next_obs"))
            d = torch.as_tensor(np.asarray(traj["term"]), dtype=torch.bool).view(-1, 1)
            with torch.no_grad():
                f = shaped_f(o, a, *next_states_for_f(o, a, o2, d))
                learned = policy_reward_from_logit(discriminator_logit(f, actor.log_prob(*actor(o), a)), f,
                                                   args.policy_reward)
                corr = pearson(learned.squeeze(-1).numpy(), traj["rew"])
                r_corr = pearson(reward_net(reward_input(o, a)).squeeze(-1).numpy(), traj["rew"])
        return np.asarray(rets), corr, r_corr

    # ---- Algorithm 1 ----
    env_step_time, t0_step, t_start = 0.0, start_step, time.time()
    train_time, train_steps = 0.0, 0  # the STARTING_STEP phase excluded, for the speed benchmark
    obs, _ = env.reset(seed=args.seed + episodes)
    ep_ret, predicted_obs = 0.0, None
    model_error = float("nan")
    for global_step in range(start_step, args.total_timesteps):
        t_iter = time.perf_counter()
        training = global_step >= args.starting_step
        # ---- interact (line 5); Section 4.2: sometimes act on the model-predicted state s_hat_t ----
        with torch.no_grad():
            actor_in = predicted_obs if predicted_obs is not None else torch.as_tensor(obs, dtype=torch.float32)[None]
            action = actor.sample(*actor(actor_in))[0][0].numpy()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        # line 6: D_env gets (s_t, a_t, s_{t+1}); a truncated episode keeps its real final s' and bootstraps
        rb.add_batch(obs[None], action[None], next_obs[None], [reward], [terminated])
        ep_ret += reward
        predicted_obs = None
        if terminated or truncated:
            episodes += 1
            last["train_return"] = ep_ret
            obs, _ = env.reset(seed=args.seed + episodes)
            ep_ret = 0.0
        else:
            if use_model and training and args.model_action_ratio > 0 and rng.random() < args.model_action_ratio:
                predicted_obs = model.sample_next(torch.as_tensor(obs, dtype=torch.float32)[None],
                                                  torch.as_tensor(action)[None])[0]
            obs = next_obs

        # ---- transition model: pre-training (t < STARTING_STEP) and Step 1, one MLE step on real data ----
        step = global_step + 1
        if use_model and (step in (args.starting_step, min(args.model_batch_size, args.starting_step))
                          or step % args.elite_every == 0):
            model_error = refresh_model(step)
        if use_model and step % args.model_train_every == 0:
            train_ids, _ = real_split(rb.size)
            # bootstrap: every member draws its own batch
            ids = train_ids[rng.integers(0, len(train_ids), (args.ensemble_size, args.model_batch_size))]
            o, a, o2, _, _ = rb.get(ids)
            model_loss = model.loss(o, a, o2)
            model_opt.zero_grad(set_to_none=True)
            model_loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), args.max_grad_norm, foreach=True)
            model_opt.step()
            model.weights_changed()
            last["model_loss"] = model_loss.detach()

        if training:
            frac = linear_schedule(global_step, args.starting_step, ramp)
            # ---- Step 1 (cont.): H-step synthetic rollouts from D_env states into D_gen ----
            if args.model_rollouts and use_model and global_step % args.rollout_every == 0:
                with torch.no_grad():
                    s = rb.get(rng.integers(0, rb.size, args.rollout_batch_size * args.rollout_every))[0]
                    synthetic = []
                    for _ in range(args.horizon):
                        a = actor.sample(*actor(s))[0]
                        s2 = model.sample_next(s, a, noise=args.rollout_sampling == "sample")[0]
                        term = is_terminal(s2)
                        ok = torch.isfinite(s2).all(-1)  # a diverged prediction is dropped, never stored
                        synthetic.append((s[ok], a[ok], s2[ok], term[ok]))
                        s = s2[~term]
                        if len(s) == 0:
                            break
                    o, a, o2, d = (torch.cat(x).numpy() for x in zip(*synthetic))
                    gen.add_batch(o, a, o2, np.zeros(len(o)), d)
            n_gen = int(round(args.max_synthetic_ratio * frac * args.batch_size)) if gen.size else 0
            n_real = args.batch_size - n_gen

            # one D_env batch serves the discriminator and the real part of the SAC batch (tensors reused)
            B = args.batch_size
            env_o, env_a, env_o2, env_r, env_d = rb.get(rng.integers(0, rb.size, B))
            gen_o, gen_a, gen_o2, _, gen_d = gen.get(gen.recent_indices(int(args.gen_buffer_size * frac), n_gen, rng))
            sac_o, sac_a = torch.cat([env_o[:n_real], gen_o]), torch.cat([env_a[:n_real], gen_a])
            sac_o2, sac_d = torch.cat([env_o2[:n_real], gen_o2]), torch.cat([env_d[:n_real], gen_d])
            if use_disc:
                e_idx = torch.from_numpy(rng.integers(0, len(expert["obs"]), B))
                # rows of this step: [expert B | env B | gen n_gen]; disc = first 2B, SAC = env[:n_real] + gen
                all_o = torch.cat([expert["obs"][e_idx], env_o, gen_o])
                all_a = torch.cat([expert["actions"][e_idx], env_a, gen_a])
                all_o2 = torch.cat([expert["next_obs"][e_idx], env_o2, gen_o2])
                all_d = torch.cat([expert["terminated"][e_idx], env_d, gen_d])
                sac_rows = torch.cat([torch.arange(B, B + n_real), torch.arange(2 * B, 2 * B + n_gen)])
            else:
                all_o, sac_rows = sac_o, torch.arange(B)
            # one actor forward for every state of the step: log pi(a|s) of the stored actions (the
            # discriminator's pi term) and the reparameterised actions of the SAC actor loss
            mean, log_std = actor(all_o)
            sac_mean, sac_log_std = mean[sac_rows], log_std[sac_rows]
            if use_disc:
                with torch.no_grad():
                    log_pi = actor.log_prob(mean, log_std, all_a)
                    f_o, f_a, f_o2, f_d = all_o, all_a, all_o2, all_d
                    disc_rows = torch.arange(2 * B)
                    if resample_negatives:
                        # D = exp(f) / (exp(f) + pi): its negatives must be drawn from this pi, or the optimal f
                        # absorbs log pi / pi_old of stale replay actions; appended as rows [.. | env B fresh]
                        a_neg, log_pi_neg = negative_samples(actor, mean[B:2 * B], log_std[B:2 * B], env_a,
                                                             args.disc_negatives)
                        f_o, f_a = torch.cat([all_o, env_o]), torch.cat([all_a, a_neg])
                        f_o2, f_d = torch.cat([all_o2, env_o2]), torch.cat([all_d, env_d])
                        log_pi = torch.cat([log_pi, log_pi_neg])
                        disc_rows = torch.cat([torch.arange(B), torch.arange(len(all_o), len(all_o) + B)])
                    # E_T samples for every (s, a) that needs f this step, in one model forward
                    next_s, next_term = next_states_for_f(f_o, f_a, f_o2, f_d)

                # ---- Step 2: discriminator, eq. (disc_loss), expert vs D_env ----
                f = shaped_f(f_o[disc_rows], f_a[disc_rows], next_s[:, disc_rows], next_term[:, disc_rows])
                logit = discriminator_logit(f, log_pi[disc_rows])
                if use_absorbing:
                    # each terminated transition also visits the absorbing state, with the same label
                    l_abs = absorbing.logit.expand(2 * B)[f_d[disc_rows].squeeze(-1)]
                    is_exp = torch.arange(2 * B)[f_d[disc_rows].squeeze(-1)] < B
                    d_loss = disc_loss(torch.cat([logit[:B].squeeze(-1), l_abs[is_exp]]),
                                       torch.cat([logit[B:].squeeze(-1), l_abs[~is_exp]]))
                else:
                    d_loss = disc_loss(logit[:B], logit[B:])
                if args.grad_penalty > 0:
                    d_loss = d_loss + args.grad_penalty * gradient_penalty(f_o[disc_rows], f_a[disc_rows], B)
                disc_opt.zero_grad(set_to_none=True)
                d_loss.backward()
                nn.utils.clip_grad_norm_(disc_params, args.max_grad_norm, foreach=True)
                disc_opt.step()
                last["disc_loss"] = d_loss.detach()
                last["expert_D"] = torch.sigmoid(logit[:B].detach()).mean()
                last["policy_D"] = torch.sigmoid(logit[B:].detach()).mean()

                # ---- Step 3: reward of the mixed batch from the updated discriminator ----
                with torch.no_grad():
                    f_sac = shaped_f(sac_o, sac_a, next_s[:, sac_rows], next_term[:, sac_rows])
                    sac_r = policy_reward_from_logit(discriminator_logit(f_sac, log_pi[sac_rows]), f_sac,
                                                     args.policy_reward)
            else:
                sac_r = env_r

            # ---- Step 3 (cont.): SAC on the mixed batch; terminated s' do not bootstrap ----
            alpha = log_alpha.detach().exp() + (extra_temperature(args.policy_reward) if use_disc else 0.0)
            with torch.no_grad():
                a2, log_pi2 = actor.sample(*actor(sac_o2))
                q_next = torch.min(qf1_t(sac_o2, a2), qf2_t(sac_o2, a2)) - alpha * log_pi2
                v_abs = absorbing_value(absorbing.logit.detach(), args.gamma) if use_absorbing else torch.zeros(1)
                target = critic_target(sac_r, q_next, sac_d, args.gamma, v_abs)
            q_loss = F.mse_loss(qf1(sac_o, sac_a), target) + F.mse_loss(qf2(sac_o, sac_a), target)
            q_opt.zero_grad(set_to_none=True)
            q_loss.backward()
            nn.utils.clip_grad_norm_(q_params, args.max_grad_norm, foreach=True)
            q_opt.step()
            pi, log_pi = actor.sample(sac_mean, sac_log_std)
            actor_loss = (alpha * log_pi - torch.min(qf1(sac_o, pi), qf2(sac_o, pi))).mean()
            actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            nn.utils.clip_grad_norm_(actor.parameters(), args.max_grad_norm, foreach=True)
            actor_opt.step()
            alpha_loss = -(log_alpha * (log_pi.detach() + target_entropy)).mean()
            alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            alpha_opt.step()
            with torch.no_grad():
                torch._foreach_lerp_(q_target_params, q_params, args.tau)
                # entropy estimates on real and on synthetic states (diagnostic: is the temperature driven by D_gen?)
                last["entropy_real"] = -log_pi[:n_real].detach().mean()
                last["entropy_gen"] = -log_pi[n_real:].detach().mean() if n_gen else torch.tensor(float("nan"))
            last["q_loss"] = q_loss.detach()
        dt = time.perf_counter() - t_iter
        env_step_time += dt
        if training:
            train_time, train_steps = train_time + dt, train_steps + 1

        # ---- evaluation, progress, checkpoints ----
        if step % args.eval_every == 0 or step == args.total_timesteps:
            rets, corr, r_corr = evaluate(step)
            if rets.mean() > best_return:
                best_return = float(rets.mean())
            sps = (step - t0_step) / max(env_step_time, 1e-9)
            ratio = args.max_synthetic_ratio * linear_schedule(global_step, args.starting_step, ramp) \
                if (args.model_rollouts and use_model and training) else 0.0
            row = {"step": step, "return_mean": float(rets.mean()), "return_std": float(rets.std()),
                   "best_return": best_return, "reward_corr": corr, "R_corr": r_corr, "model_error": model_error,
                   "disc_loss": float(last["disc_loss"]), "expert_D": float(last["expert_D"]),
                   "policy_D": float(last["policy_D"]),
                   "absorbing_logit": float(absorbing.logit.detach()) if use_absorbing else float("nan"),
                   "alpha": float(log_alpha.detach().exp()), "synthetic_ratio": ratio,
                   "entropy_real": float(last["entropy_real"]), "entropy_gen": float(last["entropy_gen"]),
                   "sps": sps, "wall_s": time.time() - t_start}
            eval_log.writerow([f"{row[k]:.6g}" if isinstance(row[k], float) else row[k] for k in EVAL_FIELDS])
            eval_file.flush()
            for k, v in row.items():
                if k != "step":
                    writer.add_scalar(f"eval/{k}", v, step)
            writer.add_scalar("losses/model_loss", float(last["model_loss"]), step)
            writer.add_scalar("losses/q_loss", float(last["q_loss"]), step)
            last["return"] = row["return_mean"]
        if step % args.log_every == 0:
            sps = (step - t0_step) / max(env_step_time, 1e-9)
            print(f"{args.env_id} {Path(args.run_dir).name} step {step}: return {last['return']:.1f} "
                  f"(best {best_return:.1f}) disc_loss {float(last['disc_loss']):.3f} model_err {model_error:.4f} "
                  f"SPS {sps:.0f}", flush=True)
            writer.add_scalar("charts/SPS", sps, step)
        if step % args.checkpoint_every == 0 or step == args.total_timesteps:
            checkpoint(step)
    eval_file.close()
    writer.close()
    env.close()
    eval_env.close()
    steps_done = args.total_timesteps - t0_step
    return {"run_dir": str(run_dir), "best_return": best_return, "steps": steps_done,
            "sps": steps_done / max(env_step_time, 1e-9), "last_return": last["return"],
            "train_steps": train_steps, "train_sps": train_steps / max(train_time, 1e-9)}


if __name__ == "__main__":
    import tyro

    try:
        main(tyro.cli(Args))
    except DemoError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
