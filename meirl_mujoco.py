"""Model-Enhanced IRL (ME-IRL) for continuous control, CleanRL-style, one file.

Reads top to bottom next to Algorithm 1 of the paper ("Enhancing Inverse Reinforcement Learning
through Encoding Dynamic Information in Reward Shaping", appendix "Algorithmic Framework"):

    python meirl_mujoco.py --env-id Hopper-v4                      # ME-IRL at the project's defaults
    python meirl_mujoco.py --env-id Hopper-v4 --method meirl-paper # the paper's estimator read literally
    python meirl_mujoco.py --env-id Hopper-v4 --method dac         # the DAC baseline (Kostrikov et al., on SAC)
    python meirl_mujoco.py --env-id Hopper-v4 --resume             # continue runs/meirl/<name>/

Per environment step t (Algorithm 1):
  interact with pi (Section 4.2 mixes in actions taken from model-predicted states) -> D_env;
  t < STARTING_STEP: pre-train the transition model T_hat by maximum likelihood on D_env;
  otherwise  Step 1: one MLE step of T_hat on D_env, H-step model rollouts -> D_gen;
             Step 2: one discriminator step on f = R + gamma E_T[phi(s')] - phi(s) (Eq. 1), expert batch
                     vs policy batch, cross-entropy (with a gradient penalty by default);
             Step 3: one SAC step on a D_env + D_gen batch under the learned reward (by default
                     GAIL's -log(1 - D); the paper's log D - log(1 - D) with --method meirl-paper).

Decisions where the paper is silent are documented in docs/meirl_mujoco.md and next to the code.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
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

from mujoco_demos import check_env_id, env_state, get_demonstrations, set_env_state
from mujoco_demos import make_env as make_noisy_env
from runfiles import (UsageError, atomic_save, check_resume_args, check_seed, check_writable_dir, flag_names,
                      load_checkpoint, remove_stale_tmp, rng_states, run_cli, run_info, set_rng_states,
                      truncate_csv)
from gradient_steps import MaybeCompiled, configure_compiler, gradient_step, make_adam

PENDULUMS = ("InvertedPendulum-v4", "InvertedDoublePendulum-v4")
Shaping = Literal["transition-aware", "none", "state-only", "sampled-next-state"]


@dataclasses.dataclass
class Args:
    """ME-IRL (Algorithm 1) on stochastic MuJoCo. The default budget takes about 40 min (the pendulums' 100k
    steps) to 6 h (1M steps) of one core of an AVX-512 CPU, about twice that on AVX2; progress prints an ETA."""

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
    """f(s,a): transition-aware R + g E_T[phi(s')] - phi (paper); none R(s,a); state-only R(s); sampled-next-state"""
    model_rollouts: bool = True
    """H-step model rollouts into D_gen for SAC (off: the paper's mbirl_sac)"""
    terminal_handling: Literal["absorbing", "mask"] = "absorbing"
    """after a termination: DAC's absorbing state with a learned logit, or mask (no bootstrap, zero reward)"""
    absorbing_lr: float = 3e-2
    """learning rate of the absorbing state's logit"""
    disc_negatives: Literal["policy-actions", "replay"] = "policy-actions"
    """discriminator negatives: D_env states with actions of the current pi, or the stored replay actions"""
    disc_synthetic: bool = False
    """the discriminator's policy side is SAC's batch, D_gen rows included (Section 3); off: D_env rows only"""
    method: Literal["meirl", "meirl-paper", "dac"] = "meirl"
    """meirl: the flags below; meirl-paper: the paper's literal estimator; dac: faithful DAC on SAC"""
    disc_form: Literal["airl", "gail"] = "gail"
    """discriminator: airl exp f / (exp f + pi(a|s)) (paper); gail sigmoid(f)"""
    policy_reward: Literal["logit", "soft-logit", "f", "gail"] = "gail"
    """SAC reward: logit log D - log(1-D) (paper); soft-logit f at temperature alpha + 1; f; gail -log(1 - D)"""
    plain_sac: bool = False
    """SAC on the true env reward, no discriminator or model (oracle and speed baseline)"""
    # ---- SAC (hyper-parameter table) ----
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """target-critic smoothing coefficient"""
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
    autotune: bool = True
    """tune the entropy coefficient alpha to the target entropy; off: alpha stays at --alpha"""
    alpha: float = 1.0
    """initial entropy coefficient (the fixed one with --no-autotune)"""
    entropy_bonus: Literal["sac", "target-centred", "none"] = "sac"
    """critic target's entropy term: sac -alpha log pi; target-centred -alpha (log pi + H_target); none"""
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
    grad_penalty: float = 10.0
    """coefficient of the gradient penalty (|grad (R - phi)| - 1)^2 on expert/policy interpolates (paper: 0)"""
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
    max_synthetic_ratio: float | None = None
    """final share of D_gen rows in SAC batches, grown from 0 after STARTING_STEP (0.25 InvertedPendulum, else 0.5)"""
    gen_buffer_size: int = 1_000_000
    """final capacity of D_gen (grows linearly from 0 after STARTING_STEP)"""
    model_action_ratio: float = 0.1
    """Section 4.2: share of env steps whose action comes from the model-predicted state (0 = off)"""
    # ---- evaluation, logging, checkpoints ----
    eval_every: int | None = None
    """steps between evaluations (default: 1,000 pendulums, 10,000 others, as in the paper)"""
    eval_episodes: int = 10
    """deterministic-policy episodes per evaluation"""
    final_eval_episodes: int = 50
    """episodes of the final policy at the end of the run, on seeds no periodic evaluation uses (0: none)"""
    log_every: int = 2000
    """steps between progress lines"""
    checkpoint_every: int = 10_000
    """steps between full checkpoints (also written at the end)"""
    run_dir: str | None = None
    """output folder (default: runs/meirl/<env>__<method>__std<s>__n<N>__seed<seed>)"""
    resume: bool = False
    """continue from run_dir/checkpoint.pt"""
    threads: int = 1
    """torch CPU threads (0: every core)"""
    device: Literal["auto", "cpu", "cuda"] = "cpu"
    """where the networks and batches live (auto: cuda when one is available)"""
    compile: bool = False
    """run the rollouts, discriminator and SAC steps through torch.compile (eager after a warning if it fails)"""
    model_bf16: bool = False
    """bfloat16 autocast for the model's maximum-likelihood step (fast only with AMX; changes the numbers)"""


# --method presets: the fields each one sets (a flag given with another value is refused)
PRESETS = {
    # Kostrikov et al. 2019: D = sigmoid(g(s, a)), no policy term, gradient penalty 10, absorbing states,
    # negatives from the replay buffer, reward log D - log(1 - D); SAC as the policy learner
    "dac": dict(disc_form="gail", reward_shaping="none", model_rollouts=False, model_action_ratio=0.0,
                disc_negatives="replay", grad_penalty=10.0, terminal_handling="absorbing", policy_reward="logit"),
    # the paper read literally: D = exp f / (exp f + pi), reward log D - log(1 - D), no regularisation
    "meirl-paper": dict(disc_form="airl", policy_reward="logit", grad_penalty=0.0),
}


def apply_preset(args: Args) -> dict:
    """The fields --method sets; refuses a flag that was given another value than the preset's."""
    preset = PRESETS.get(args.method, {})
    defaults = {f.name: f.default for f in dataclasses.fields(Args)}
    clash = [k for k, v in preset.items() if getattr(args, k) != v and getattr(args, k) != defaults[k]]
    if clash:
        given = ", ".join(f"--{k.replace('_', '-')} {preset[k]}" for k in clash)
        raise UsageError(f"--method {args.method} sets {given}; drop those flags or use --method meirl")
    return dict(preset)


def stored_args(run_dir: Path) -> Args:
    """The Args of a finished or interrupted run, from its args.json: keys a later version dropped are ignored,
    fields the run predates take today's defaults."""
    stored = json.loads((Path(run_dir) / "args.json").read_text())
    known = {f.name for f in dataclasses.fields(Args)}
    return resolve_defaults(Args(**{k: v for k, v in stored.items() if k in known} | {"resume": False}))


def resolve_defaults(args: Args) -> Args:
    """Fill the paper's per-task defaults (Implementation Details, hyper-parameter table)."""
    check_env_id(args.env_id)
    small = args.env_id in PENDULUMS
    fill = apply_preset(args)
    if args.total_timesteps is None:
        fill["total_timesteps"] = 100_000 if small else 1_000_000
    if args.starting_step is None:
        fill["starting_step"] = 1_000 if small else 10_000
    if args.eval_every is None:
        fill["eval_every"] = 1_000 if small else 10_000
    if args.max_synthetic_ratio is None:  # docs/mujoco_learning.md, hypothesis 16
        fill["max_synthetic_ratio"] = 0.25 if args.env_id == "InvertedPendulum-v4" else 0.5
    if args.run_dir is None:
        method = ("sac" if args.plain_sac else args.method if args.method != "meirl"
                  else args.reward_shaping + ("" if args.model_rollouts else "__norollouts"))
        fill["run_dir"] = (f"runs/meirl/{args.env_id}__{method}__std{args.noise_std:g}__n{args.num_expert_trajs}"
                           f"__seed{args.seed}")
    return dataclasses.replace(args, **fill)


def validate(args: Args) -> None:
    """One clear line for every impossible argument, before anything is written."""
    check_env_id(args.env_id)
    if not math.isfinite(args.noise_std) or args.noise_std < 0:
        raise UsageError(f"--noise-std must be a finite number >= 0, got {args.noise_std}")
    positive = ("num_expert_trajs", "total_timesteps", "batch_size", "buffer_size", "policy_hidden", "critic_hidden",
                "disc_hidden", "num_next_state_samples", "ensemble_size", "num_elites", "model_hidden",
                "holdout_every", "elite_every", "model_batch_size", "model_train_every", "horizon",
                "rollout_batch_size", "rollout_every", "gen_buffer_size", "eval_every",
                "eval_episodes", "log_every", "checkpoint_every")
    if args.final_eval_episodes < 0:
        raise UsageError(f"--final-eval-episodes must be >= 0, got {args.final_eval_episodes}")
    for name in positive:
        if getattr(args, name) <= 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("seed", "demo_seed"):
        check_seed(getattr(args, name), f"--{name.replace('_', '-')}")
    if not 0 <= args.starting_step < args.total_timesteps:
        raise UsageError(f"--starting-step must be in [0, total-timesteps), got {args.starting_step}")
    if args.holdout_every < 2:
        raise UsageError(f"--holdout-every must be >= 2 (1 would hold out every transition), got {args.holdout_every}")
    if args.num_elites > args.ensemble_size:
        raise UsageError(f"--num-elites ({args.num_elites}) cannot exceed --ensemble-size ({args.ensemble_size})")
    for name in ("max_synthetic_ratio", "model_action_ratio"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise UsageError(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(args, name)}")
    for name in ("gamma", "tau"):
        if not 0.0 < getattr(args, name) <= 1.0:
            raise UsageError(f"--{name} must be in (0, 1], got {getattr(args, name)}")
    for name in ("policy_lr", "q_lr", "alpha_lr", "alpha", "disc_lr", "absorbing_lr", "model_lr", "max_grad_norm"):
        if not getattr(args, name) > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.policy_reward == "soft-logit" and args.disc_form != "airl":
        raise UsageError("--policy-reward soft-logit folds -log pi into the temperature: it needs --disc-form airl")
    run_device(args)
    if args.threads < 0:
        raise UsageError(f"--threads must be >= 0 (0: every core), got {args.threads}")
    if args.grad_penalty < 0:
        raise UsageError(f"--grad-penalty must be >= 0, got {args.grad_penalty}")


def run_device(args: Args) -> torch.device:
    """--device as a torch.device; cuda on a machine without one is a usage error."""
    cuda = torch.cuda.is_available()
    if args.device == "cuda" and not cuda:
        raise UsageError("--device cuda but no CUDA device is available; use --device cpu or auto")
    return torch.device("cuda" if args.device == "cuda" or (args.device == "auto" and cuda) else "cpu")


def check_memory(args: Args, obs_dim: int, act_dim: int) -> None:
    """Refuse buffer sizes that cannot fit in this machine's memory, with the estimate, before allocating."""
    row = 4 * (2 * obs_dim + act_dim + 1) + 1  # float32 s, a, s', r and a bool
    real = min(args.buffer_size, args.total_timesteps)
    synthetic = min(args.gen_buffer_size, args.horizon * args.rollout_batch_size * args.total_timesteps)
    need = row * (real + synthetic)
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    if need > 0.8 * have:
        raise UsageError(f"the replay buffers need about {need / 2**30:.1f} GiB, more than this machine's "
                         f"{have / 2**30:.1f} GiB allows; lower --buffer-size or --gen-buffer-size")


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


def discriminator_logit(f, log_pi, form: str = "airl"):
    """airl: D = exp(f) / (exp(f) + pi(a|s)) = sigmoid(f - log pi); gail: D = sigmoid(f). The logit, kept in log
    space for stability."""
    return f - log_pi if form == "airl" else f


def disc_loss(logit_expert, logit_policy):
    """Eq. (disc_loss): -E_exp[log D] - E_pi[log(1 - D)], computed from logits."""
    return -F.logsigmoid(logit_expert).mean() - F.logsigmoid(-logit_policy).mean()


def disc_loss_absorbing(logit_expert, logit_policy, logit_abs, done_expert, done_policy):
    """Eq. (disc_loss) when each terminated transition also visits DAC's absorbing state with the same label:
    the mean over each side's rows and its absorbing visits, written with counts so no shape depends on how
    many rows terminated. done_*: 0/1 floats of the rows' terminations."""
    n_e, n_p = done_expert.sum(), done_policy.sum()
    expert = (F.logsigmoid(logit_expert).sum() + n_e * F.logsigmoid(logit_abs).sum()) / (len(logit_expert) + n_e)
    policy = (F.logsigmoid(-logit_policy).sum() + n_p * F.logsigmoid(-logit_abs).sum()) / (len(logit_policy) + n_p)
    return -expert - policy


def masked_mean(x, mask):
    """Mean of x over the rows where mask is true (nan where none is): a fixed-shape subset mean."""
    return torch.where(mask.any(), (x * mask).sum() / mask.sum().clamp(min=1), torch.full_like(x.sum(), math.nan))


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
    (see extra_temperature) and 'f' drops it (SAC adds its own entropy bonus, so the logit's -log pi would count
    the entropy twice); 'gail' pays GAIL's -log(1 - D) = softplus(logit), positive, so it favours survival."""
    if kind == "gail":
        return F.softplus(logit)  # -log(1 - D) = log(1 + e^logit)
    return logit if kind == "logit" else f


def sac_reward(f, log_pi, args: Args):
    """Step 3's reward of rows with shaped reward f and log pi(a|s): --disc-form's logit, then --policy-reward."""
    return policy_reward_from_logit(discriminator_logit(f, log_pi, args.disc_form), f, args.policy_reward)


def absorbing_reward(logit_abs, kind: str):
    """Reward of the absorbing state from its logit: no action is taken there, so no log pi term."""
    return F.softplus(logit_abs) if kind == "gail" else logit_abs


def extra_temperature(kind: str) -> float:
    """Temperature added to SAC's alpha. With reward f - log pi(a|s) for the current pi, the soft Bellman backup
    of SAC at temperature alpha equals that of reward f at temperature alpha + 1 (Q' = Q + log pi), so
    'soft-logit' optimises the paper's objective without evaluating log pi at stale replay actions, where
    -log pi is huge and biases the critic towards actions pi has abandoned."""
    return 1.0 if kind == "soft-logit" else 0.0


def absorbing_value(r_abs, gamma):
    """Soft value of DAC's absorbing state: reward r_abs forever, no action choice, so no entropy term."""
    return r_abs / (1.0 - gamma)


def soft_next_value(q_next, log_pi_next, alpha, entropy_ref):
    """V(s') = min_i Q_i(s', a') + alpha (-log pi(a'|s') - entropy_ref), a' ~ pi. SAC has entropy_ref 0; below
    zero entropy its bonus is negative, so every step survived costs alpha |A| at the target entropy -|A| and an
    episode that ends early pays. entropy_ref = the target entropy makes the bonus zero on average there."""
    return q_next - alpha * (log_pi_next + entropy_ref)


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
    +-1 get a finite log-probability (at |a| = 1 the atanh is infinite)."""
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
    """Fixed per-dimension affine map; the same one is applied to s and s' (otherwise
    gamma phi(s') - phi(s) stops telescoping)."""

    def __init__(self, dim):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def set(self, data):
        """A (near-)constant dimension keeps unit scale, as in mbrl-lib's Normalizer: a floor such as 1e-3 would
        turn the model's small errors there into inputs far outside the data, which compound over a rollout
        (InvertedDoublePendulum's two constraint-force coordinates are 0 in every state)."""
        std = data.std(0)
        self.mean.copy_(data.mean(0))
        self.std.copy_(torch.where(std < 1e-3, torch.ones_like(std), std))

    def forward(self, x):
        return (x - self.mean) / self.std


class GaussianEnsemble(nn.Module):
    """E Gaussian MLPs [in, 256, 256, 2 * obs] predicting the state change s' - s with a soft-bounded,
    learned log-variance (mbrl-lib GaussianMLP). Weights are [E, in, out] so every member runs in one
    batched matmul; `members` runs a chosen subset of members instead (the elites)."""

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

    def forward(self, obs, act, members=None):
        """obs, act: [G, B, *] with G == E (every member), or G == len(members) for the chosen members (an index
        tensor, e.g. the elites). Members are picked here, at forward time, so no cached copy of their weights
        can go stale after an optimiser step (mbrl-lib indexes weight[elite_models] the same way).
        Returns mean and log-variance of s' - s."""
        x = self.input_norm(torch.cat([obs, act], -1))
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if members is not None:
                w, b = w.index_select(0, members), b.index_select(0, members)
            x = torch.baddbmm(b, x, w)
            if i < n - 1:
                x = F.relu(x)
        mean, raw = x.split(self.obs_dim, -1)
        return mean, soft_bound_log_var(raw, self.max_log_var, self.min_log_var)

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
        members, g = self.elites, len(self.elites)
        if n < g:  # fewer rows than elites: n distinct random elites
            members, g = self.elites.index_select(0, torch.randperm(g, device=obs.device)[:n]), n
        perm = torch.rand(n, device=obs.device).argsort()  # a uniformly random permutation
        per = -(-n // g)
        pad = g * per - n
        idx = torch.cat([perm, perm[:pad]]) if pad else perm
        o, a = obs_k.index_select(0, idx).view(g, per, -1), act_k.index_select(0, idx).view(g, per, -1)
        mean, log_var = self(o, a, members)
        s2 = o + mean + (0.5 * log_var).exp() * torch.randn_like(mean) if noise else o + mean
        s2 = s2.reshape(g * per, -1)[:n]
        out = torch.empty_like(obs_k).index_copy(0, perm, s2)  # row j of s2 was computed for input row perm[j]
        return out.view(k, b, -1)


# ----------------------------------------------------------------------------------------------
# Buffers
# ----------------------------------------------------------------------------------------------
class ReplayBuffer:
    """Flat numpy ring buffer of (s, a, s', r_env, terminated); truncation is not stored as done. Its
    batches come as tensors on `device`."""

    KEYS = ("obs", "actions", "next_obs", "rewards", "terminated")

    def __init__(self, capacity, obs_dim, act_dim, device="cpu"):
        self.capacity, self.pos, self.size, self.device = capacity, 0, 0, torch.device(device)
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
        return [torch.from_numpy(getattr(self, k)[idx]).to(self.device) for k in self.KEYS]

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
            raise UsageError(f"checkpoint buffer holds {s['size']} items, more than the capacity {self.capacity}")
        for k in self.KEYS:
            getattr(self, k)[: s["size"]] = s[k]
        self.size, self.pos = s["size"], s["size"] % self.capacity


def load_expert(args: Args, obs_dim: int, act_dim: int) -> dict:
    """D_exp: the first num_expert_trajs episodes of the demonstrations, as tensors (and their start rows)."""
    demos = get_demonstrations(args.env_id, args.noise_std, args.num_expert_trajs, args.demo_seed, args.noise_mode,
                               args.demo_path)
    starts = demos["episode_starts"]
    if len(starts) < args.num_expert_trajs:
        raise UsageError(f"demonstrations hold {len(starts)} trajectories, --num-expert-trajs asks for "
                        f"{args.num_expert_trajs}")
    end = starts[args.num_expert_trajs] if len(starts) > args.num_expert_trajs else len(demos["observations"])
    return {"obs": torch.as_tensor(demos["observations"][:end], dtype=torch.float32),
            "actions": torch.as_tensor(demos["actions"][:end], dtype=torch.float32),
            "next_obs": torch.as_tensor(demos["next_observations"][:end], dtype=torch.float32),
            "terminated": torch.as_tensor(demos["terminated"][:end], dtype=torch.bool).view(-1, 1),
            "episode_starts": np.asarray(starts[: args.num_expert_trajs]),
            "return_mean": float(np.mean(demos["episode_returns"][: args.num_expert_trajs]))}


# fields that never change what a run computes; a longer --total-timesteps is allowed (the D_gen schedule
# then stretches to the new budget); any other change is refused on --resume
RESUME_IGNORES = ("resume", "log_every", "checkpoint_every", "run_dir", "final_eval_episodes")
# what a run whose args.json predates a flag did: it is compared with this, not with today's default
ABSENT_MEANS = {"entropy_bonus": "sac", "disc_synthetic": False}
EVAL_FIELDS = ["step", "return_mean", "return_std", "best_return", "reward_corr", "R_corr", "model_error",
               "disc_loss", "expert_D", "policy_D", "absorbing_logit", "alpha", "synthetic_ratio", "entropy_real", "entropy_gen", "sps", "wall_s"]


# ----------------------------------------------------------------------------------------------
# The learned reward f of eq. (equation::discriminator), one module (imitation's ShapedRewardNet shape)
# ----------------------------------------------------------------------------------------------
class ShapedReward(nn.Module):
    """f_theta(s, a, T) = R_theta(s, a) + gamma E_T[phi_theta(s')] - phi_theta(s): R, phi, their fixed input
    normaliser (the same for s and s', or the shaping stops telescoping) and the logit of DAC's absorbing
    state. phi is zero at a terminal s'. --reward-shaping none and state-only use R alone."""

    def __init__(self, obs_dim, act_dim, hidden, shaping: str, gamma: float, action_scale, action_bias):
        super().__init__()
        self.shaping, self.gamma = shaping, gamma
        self.use_phi = shaping in ("transition-aware", "sampled-next-state")
        self.reward_net = mlp(obs_dim if shaping == "state-only" else obs_dim + act_dim, hidden, 1)
        self.potential_net = mlp(obs_dim, hidden, 1)
        # DAC's absorbing state: one learned logit, actions do not matter there
        self.absorbing = nn.Module()
        self.absorbing.logit = nn.Parameter(torch.zeros(1))
        self.norm = Normaliser(obs_dim)
        self.register_buffer("action_scale", action_scale.clone())
        self.register_buffer("action_bias", action_bias.clone())

    def reward_input(self, obs, act):
        """R's input: normalised state, and the action scaled to [-1, 1] unless state-only."""
        if self.shaping == "state-only":
            return self.norm(obs)
        return torch.cat([self.norm(obs), (act - self.action_bias) / self.action_scale], -1)

    def R(self, obs, act):
        return self.reward_net(self.reward_input(obs, act))

    def phi(self, obs):
        return self.potential_net(self.norm(obs))

    def forward(self, obs, act, next_obs, next_terminal):
        """f for [B] rows; next_obs [K, B, obs] are the K samples E_T averages over (the observed s' for
        sampled-next-state), next_terminal [K, B] marks the absorbing ones."""
        R = self.R(obs, act)
        if not self.use_phi:
            return R
        return shaped_reward(R, self.phi(obs), expected_next_potential(self.phi(next_obs), next_terminal), self.gamma)

    def parts(self) -> dict:
        """The submodules under the names the checkpoint stores them by."""
        return {"reward_net": self.reward_net, "potential_net": self.potential_net, "absorbing": self.absorbing,
                "disc_norm": self.norm}


def next_states_for_f(shaping, model, is_terminal, obs, act, real_next, real_term, num_samples):
    """What E_T averages over: K samples of the elite mixture (transition-aware), else the observed s'."""
    if shaping == "transition-aware":
        s2 = model.sample_next(obs, act, num_samples)
        term = is_terminal(s2)  # a non-finite prediction counts as terminal, then is zeroed for phi
        return torch.nan_to_num(s2, nan=0.0, posinf=0.0, neginf=0.0), term
    return real_next[None], real_term.view(1, -1)


def gradient_penalty(shaped: ShapedReward, obs, act, n_expert):
    """DAC-style (|grad_x g(x)| - 1)^2 on expert/policy interpolates, g = R - phi (the part of f that depends
    on (s, a) directly; the model term is left out to keep it cheap)."""
    eps = torch.rand(n_expert, 1, device=obs.device)
    x_r = shaped.reward_input(obs, act)
    x_r = (eps * x_r[:n_expert] + (1 - eps) * x_r[n_expert:]).requires_grad_(True)
    g = shaped.reward_net(x_r).sum()
    inputs = [x_r]
    if shaped.use_phi:
        x_p = shaped.norm(obs)
        x_p = (eps * x_p[:n_expert] + (1 - eps) * x_p[n_expert:]).requires_grad_(True)
        g = g - shaped.potential_net(x_p).sum()
        inputs.append(x_p)
    grads = torch.autograd.grad(g, inputs, create_graph=True)
    norm = torch.cat(grads, -1).norm(dim=-1)
    return ((norm - 1.0) ** 2).mean()


# ----------------------------------------------------------------------------------------------
# The learners' state
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class SAC:
    """Actor, twin critics with targets, their optimisers and the auto-tuned entropy coefficient."""
    actor: Actor
    qf1: SoftQNetwork
    qf2: SoftQNetwork
    qf1_t: SoftQNetwork
    qf2_t: SoftQNetwork
    q_opt: torch.optim.Optimizer
    actor_opt: torch.optim.Optimizer
    log_alpha: torch.Tensor
    alpha_opt: torch.optim.Optimizer
    target_entropy: float


def make_sac(args: Args, obs_dim, act_dim, low, high, device="cpu") -> SAC:
    """SAC at the hyper-parameter table's sizes, on device."""
    actor = Actor(obs_dim, act_dim, low, high, args.policy_hidden).to(device)
    qf1, qf2, qf1_t, qf2_t = (SoftQNetwork(obs_dim, act_dim, args.critic_hidden).to(device) for _ in range(4))
    qf1_t.load_state_dict(qf1.state_dict())
    qf2_t.load_state_dict(qf2.state_dict())
    q_opt = make_adam([*qf1.parameters(), *qf2.parameters()], args.q_lr)
    log_alpha = torch.full((1,), math.log(args.alpha), device=device, requires_grad=True)
    return SAC(actor, qf1, qf2, qf1_t, qf2_t, q_opt, make_adam(actor.parameters(), args.policy_lr),
               log_alpha, make_adam([log_alpha], args.alpha_lr), -float(act_dim))


def make_disc_opt(args: Args, shaped: ShapedReward, use_absorbing: bool):
    """Adam over R, phi (where used) and the absorbing logit; the logit is one scalar, so Adam moves it by
    about its learning rate per step: its own param group lets that rate be raised without touching R, phi."""
    shaped_params = list(shaped.reward_net.parameters()) + (list(shaped.potential_net.parameters())
                                                            if shaped.use_phi else [])
    groups = [{"params": shaped_params}]
    if use_absorbing:
        groups.append({"params": [shaped.absorbing.logit], "lr": args.absorbing_lr})
    return make_adam(groups, args.disc_lr)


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
    """One step's rows, [expert B | D_env B | D_gen G] with G = synthetic_rows(args), the same shapes at every
    step (no expert rows without a discriminator); SAC trains on the B rows sac_rows: the first n_real D_env
    rows and the first n_gen D_gen rows, so a growing synthetic share moves indices, never a shape."""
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
EVAL_SEED_BASE = 10_000_000  # evaluation episodes: the same ones every time, never a demonstration's (seeds 0..N-1)
FINAL_EVAL_SEED_BASE = 20_000_000  # the final policy's episodes: seeds no periodic evaluation uses


def training_episode_seed(seed: int, episode: int) -> int:
    """Env seed of training episode `episode` of run `seed`: a 64-bit hash above 2**64, so the streams of
    different run seeds, of the demonstrations (seeds 0, 1, ...) and of evaluation (EVAL_SEED_BASE + i)
    do not overlap."""
    return (1 << 64) + int(np.random.SeedSequence([seed, episode, 0x7EA1]).generate_state(1, np.uint64)[0])


def interact(env, actor: Actor, model, ep: Episode, rb: ReplayBuffer, rng, seed: int, mix_ratio: float) -> None:
    """Lines 5-6: act with pi, store (s_t, a_t, s_{t+1}) in D_env. Section 4.2: with probability mix_ratio
    the next action is taken on the model-predicted state s_hat_{t+1} instead of the observed one."""
    with torch.no_grad():
        device = actor.action_scale.device
        actor_in = (ep.predicted_obs.to(device) if ep.predicted_obs is not None
                    else torch.as_tensor(ep.obs, dtype=torch.float32, device=device)[None])
        action = actor.sample(*actor(actor_in))[0][0].cpu().numpy()
    next_obs, reward, terminated, truncated, _ = env.step(action)
    # a truncated episode keeps its real final s' and bootstraps
    rb.add_batch(ep.obs[None], action[None], next_obs[None], [reward], [terminated])
    ep.ret += reward
    ep.predicted_obs = None
    if terminated or truncated:
        ep.count += 1
        ep.last_return, ep.ret = ep.ret, 0.0
        ep.obs, _ = env.reset(seed=training_episode_seed(seed, ep.count))
        return
    if mix_ratio > 0 and rng.random() < mix_ratio:
        ep.predicted_obs = model.sample_next(torch.as_tensor(ep.obs, dtype=torch.float32, device=device)[None],
                                             torch.as_tensor(action, device=device)[None])[0]
    ep.obs = next_obs


def real_split(n, holdout_every):
    """Indices 0..n-1 of D_env split into model-training and held-out transitions (fixed by position)."""
    ids = np.arange(n)
    held = ids % holdout_every == holdout_every - 1
    return ids[~held], ids[held]


ELITE_SCORING_ROWS = 5000  # the newest held-out transitions the elites are scored on


def refresh_model(model: GaussianEnsemble, rb: ReplayBuffer, args: Args) -> float:
    """Refresh T_hat's input normaliser from D_env and pick the elites by held-out error."""
    train_ids, held_ids = real_split(rb.size, args.holdout_every)
    o, a, _, _, _ = rb.get(train_ids)
    model.input_norm.set(torch.cat([o, a], -1))
    if len(held_ids) == 0:
        return float("nan")
    o, a, o2, _, _ = rb.get(held_ids[-ELITE_SCORING_ROWS:])
    err = model.heldout_mse(o[None], a[None], o2[None])
    model.elites.copy_(select_elites(err, args.num_elites))
    return float(err[model.elites].mean())


def update_model(model: GaussianEnsemble, model_opt, rb: ReplayBuffer, rng, args: Args):
    """Step 1 (and the STARTING_STEP pre-training): one maximum-likelihood step of T_hat on D_env, every
    member on its own bootstrapped batch (in bfloat16 matmuls with --model-bf16)."""
    train_ids, _ = real_split(rb.size, args.holdout_every)
    ids = train_ids[rng.integers(0, len(train_ids), (args.ensemble_size, args.model_batch_size))]
    o, a, o2, _, _ = rb.get(ids)
    with torch.autocast(o.device.type, dtype=torch.bfloat16, enabled=args.model_bf16):
        loss = model.loss(o, a, o2)
    gradient_step(model_opt, loss, args.max_grad_norm)
    return loss.detach()


def rollout_steps(actor: Actor, model: GaussianEnsemble, is_terminal, s, horizon: int, noise: bool):
    """Step 1 (cont.): H steps of pi in T_hat from the states s [N, obs]. Every row takes every step, so the
    shapes never change: a row that terminated stays put and is no longer kept. Returns [H, N, *] states,
    actions, next states, terminal flags and keep (alive before the step and a finite prediction)."""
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


def synthetic_rollouts(rollout, rb: ReplayBuffer, gen: ReplayBuffer, rng, num_rollouts: int) -> None:
    """H-step rollouts from D_env states into D_gen; a rollout stops at a predicted termination, and a
    diverged prediction is dropped, never stored."""
    s, a, s2, term, keep = rollout(torch.from_numpy(rb.obs[rng.integers(0, rb.size, num_rollouts)]).to(rb.device))
    keep = keep.cpu().numpy()
    o, a, o2, d = (x.cpu().numpy()[keep] for x in (s, a, s2, term))
    gen.add_batch(o, a, o2, np.zeros(len(o)), d)


def synthetic_rows(args: Args) -> int:
    """G: D_gen rows drawn at every step, the most SAC's batch ever uses (its final synthetic share)."""
    return int(round(args.max_synthetic_ratio * args.batch_size)) if uses_model(args) and args.model_rollouts \
        else 0


def sample_batches(rb: ReplayBuffer, gen: ReplayBuffer, expert, rng, frac: float, args: Args) -> Batch:
    """Line 7's minibatches: B expert rows, B D_env rows (the discriminator's policy side and the real part of
    SAC's batch) and G D_gen rows, of which SAC uses the first n_gen: a share that grows linearly to
    --max-synthetic-ratio."""
    B, G = args.batch_size, synthetic_rows(args)
    n_gen = int(round(args.max_synthetic_ratio * frac * B)) if gen.size else 0
    n_real = B - n_gen
    env_o, env_a, env_o2, env_r, env_d = rb.get(rng.integers(0, rb.size, B))
    gen_o, gen_a, gen_o2, _, gen_d = gen.get(gen.recent_indices(int(args.gen_buffer_size * frac), G, rng))
    head = 0 if expert is None else B
    sac_rows = torch.arange(head, head + B + n_gen, device=rb.device)
    sac_rows = torch.cat([sac_rows[:n_real], sac_rows[B:]])  # the first n_real D_env rows, the first n_gen D_gen
    if expert is None:
        return Batch(torch.cat([env_o, gen_o]), torch.cat([env_a, gen_a]), torch.cat([env_o2, gen_o2]),
                     torch.cat([env_d, gen_d]), env_r, 0, sac_rows)
    e = torch.from_numpy(rng.integers(0, len(expert["obs"]), B)).to(rb.device)
    return Batch(torch.cat([expert["obs"][e], env_o, gen_o]), torch.cat([expert["actions"][e], env_a, gen_a]),
                 torch.cat([expert["next_obs"][e], env_o2, gen_o2]),
                 torch.cat([expert["terminated"][e], env_d, gen_d]), env_r, B, sac_rows)


def discriminator_inputs(shaped: ShapedReward, actor: Actor, model, is_terminal, obs, act, next_obs, term,
                         sac_rows, B: int, args: Args, resample_negatives: bool):
    """Rows f is needed for this step, with log pi(a|s) and the E_T samples: the batch's rows, plus (policy-
    actions) the D_env states with actions drawn from the current pi appended as the policy side, since
    D = exp f / (exp f + pi) is optimal at f* = log rho_E / rho only if its negatives come from this pi.
    With --disc-synthetic the policy side is SAC's rows, so R and phi are trained on the D_gen states whose
    reward SAC bootstraps from. Returns (obs, actions, next samples, their terminal flags, terminated, log_pi,
    disc_rows). B: the expert rows at the batch's head."""
    with torch.no_grad():
        mean, log_std = actor(obs)
        log_pi = actor.log_prob(mean, log_std, act)
        neg = sac_rows if args.disc_synthetic else torch.arange(B, 2 * B, device=obs.device)
        disc_rows = torch.cat([torch.arange(B, device=obs.device), neg])
        if resample_negatives:
            a_neg, log_pi_neg = negative_samples(actor, mean[neg], log_std[neg], act[neg], args.disc_negatives)
            n = len(obs)
            obs, act = torch.cat([obs, obs[neg]]), torch.cat([act, a_neg])
            next_obs, term = torch.cat([next_obs, next_obs[neg]]), torch.cat([term, term[neg]])
            log_pi = torch.cat([log_pi, log_pi_neg])
            disc_rows = torch.cat([torch.arange(B, device=obs.device), torch.arange(n, n + B, device=obs.device)])
        next_s, next_term = next_states_for_f(args.reward_shaping, model, is_terminal, obs, act, next_obs, term,
                                              args.num_next_state_samples)
        return obs, act, next_s, next_term, term, log_pi, disc_rows


def update_discriminator(shaped: ShapedReward, disc_opt, inputs, use_absorbing: bool, args: Args):
    """Step 2: one step on eq. (disc_loss), expert rows against the policy side; each terminated transition
    also visits the absorbing state, with the same label."""
    obs, act, next_s, next_term, term, log_pi, rows = inputs
    B = len(rows) // 2
    f = shaped(obs[rows], act[rows], next_s[:, rows], next_term[:, rows])
    logit = discriminator_logit(f, log_pi[rows], args.disc_form)
    if use_absorbing:
        done = term[rows].squeeze(-1).float()
        loss = disc_loss_absorbing(logit[:B], logit[B:], shaped.absorbing.logit, done[:B], done[B:])
    else:
        loss = disc_loss(logit[:B], logit[B:])
    if args.grad_penalty > 0:
        loss = loss + args.grad_penalty * gradient_penalty(shaped, obs[rows], act[rows], B)
    gradient_step(disc_opt, loss, args.max_grad_norm)
    logit = logit.detach()
    return {"disc_loss": loss.detach(), "expert_D": torch.sigmoid(logit[:B]).mean(),
            "policy_D": torch.sigmoid(logit[B:]).mean()}


def learned_reward(shaped: ShapedReward, inputs, sac_rows, args: Args):
    """Step 3's reward of SAC's rows from the updated discriminator (Section 4.1 and --policy-reward)."""
    obs, act, next_s, next_term, _, log_pi, _ = inputs
    with torch.no_grad():
        f = shaped(obs[sac_rows], act[sac_rows], next_s[:, sac_rows], next_term[:, sac_rows])
        return sac_reward(f, log_pi[sac_rows], args)


def critic_loss(qf1, qf2, obs, act, target):
    """SAC's twin-critic regression to the soft Bellman target."""
    return F.mse_loss(qf1(obs, act), target) + F.mse_loss(qf2(obs, act), target)


def actor_loss(qf1, qf2, obs, pi, log_pi, alpha):
    """SAC's policy loss E[alpha log pi(a|s) - min_i Q_i(s, a)], a reparameterised."""
    return (alpha * log_pi - torch.min(qf1(obs, pi), qf2(obs, pi))).mean()


@dataclasses.dataclass
class Steps:
    """Algorithm 1's tensor work per step, eager or, with --compile, each step compiled whole (forward,
    gradients, clipping and Adam in one graph) except the model's, which is matmul-bound and measured no
    faster compiled (docs/speed.md). Every shape is the same at every step, so nothing recompiles."""
    rollout: object
    disc_inputs: object
    discriminator: object
    reward: object
    sac: object


def make_steps(enabled: bool) -> Steps:
    if enabled:
        configure_compiler()
    return Steps(*(MaybeCompiled(fn, enabled) for fn in (rollout_steps, discriminator_inputs,
                                                         update_discriminator, learned_reward, update_sac)))


def update_sac(sac: SAC, obs, act, next_obs, term, real, reward, extra_alpha: float, v_abs, args: Args) -> dict:
    """Step 3: one SAC step on the mixed D_env + D_gen rows (real marks the D_env ones); a terminated s'
    bootstraps from the absorbing value (0 with --terminal-handling mask)."""
    alpha = sac.log_alpha.detach().exp() + extra_alpha
    with torch.no_grad():
        a2, log_pi2 = sac.actor.sample(*sac.actor(next_obs))
        entropy_ref = sac.target_entropy if args.entropy_bonus == "target-centred" else 0.0
        q_next = soft_next_value(torch.min(sac.qf1_t(next_obs, a2), sac.qf2_t(next_obs, a2)), log_pi2,
                                 0.0 if args.entropy_bonus == "none" else alpha, entropy_ref)
        target = critic_target(reward, q_next, term, args.gamma, v_abs)
    q_loss = critic_loss(sac.qf1, sac.qf2, obs, act, target)
    gradient_step(sac.q_opt, q_loss, args.max_grad_norm)
    pi, log_pi = sac.actor.sample(*sac.actor(obs))
    loss = actor_loss(sac.qf1, sac.qf2, obs, pi, log_pi, alpha)
    gradient_step(sac.actor_opt, loss, args.max_grad_norm)
    if args.autotune:
        alpha_loss = -(sac.log_alpha * (log_pi.detach() + sac.target_entropy)).mean()
        gradient_step(sac.alpha_opt, alpha_loss)
    with torch.no_grad():
        torch._foreach_lerp_([*sac.qf1_t.parameters(), *sac.qf2_t.parameters()],
                             [*sac.qf1.parameters(), *sac.qf2.parameters()], args.tau)
        # entropy on real and on synthetic states (diagnostic: is the temperature driven by D_gen?)
        neg_log_pi = -log_pi.detach().squeeze(-1)
        return {"q_loss": q_loss.detach(), "entropy_real": masked_mean(neg_log_pi, real),
                "entropy_gen": masked_mean(neg_log_pi, ~real)}


# ----------------------------------------------------------------------------------------------
# Evaluation, logging, checkpoints
# ----------------------------------------------------------------------------------------------
def deterministic_episodes(env, actor: Actor, episodes: int, seed_base: int = EVAL_SEED_BASE) -> list[dict]:
    """The deterministic policy on the true (noisy) env, on the evaluation's episode seeds (the same episodes every
    time): per episode, arrays obs, act, next_obs, term, rew, its return and x_distance, how far the root joint
    moved along x (qpos[0], which the locomotion tasks' observations leave out)."""
    out = []
    for i in range(episodes):
        o, _ = env.reset(seed=seed_base + i)
        x0 = float(env.unwrapped.data.qpos[0])
        ep, done, ret = {k: [] for k in ("obs", "act", "next_obs", "term", "rew")}, False, 0.0
        while not done:
            with torch.no_grad():
                x = torch.as_tensor(o, dtype=torch.float32, device=actor.action_scale.device)[None]
                a = actor.deterministic(actor(x)[0])[0].cpu().numpy()
            o2, r, term, trunc, _ = env.step(a)
            for k, v in zip(ep, (o, a, o2, term, r)):
                ep[k].append(v)
            ret += r
            o, done = o2, term or trunc
        out.append({**{k: np.asarray(v) for k, v in ep.items()}, "return": ret,
                    "x_distance": float(env.unwrapped.data.qpos[0]) - x0})
    return out


def evaluate(eval_env, actor: Actor, shaped: ShapedReward | None, model, is_terminal, args: Args):
    """Deterministic policy on the true (noisy) env, the same episodes every time; with a discriminator, the
    learned-vs-true reward correlation on these rollouts (of the SAC reward, and of R alone)."""
    episodes = deterministic_episodes(eval_env, actor, args.eval_episodes)
    rets = np.asarray([e["return"] for e in episodes])
    corr, r_corr = float("nan"), float("nan")
    if shaped is not None:
        traj = {k: np.concatenate([e[k] for e in episodes]) for k in ("obs", "act", "next_obs", "term", "rew")}
        device = actor.action_scale.device
        o, a, o2 = (torch.as_tensor(traj[k], dtype=torch.float32, device=device) for k in ("obs", "act", "next_obs"))
        d = torch.as_tensor(traj["term"], dtype=torch.bool, device=device).view(-1, 1)
        with torch.no_grad():
            f = shaped(o, a, *next_states_for_f(args.reward_shaping, model, is_terminal, o, a, o2, d,
                                                args.num_next_state_samples))
            learned = sac_reward(f, actor.log_prob(*actor(o), a), args)
            corr = pearson(learned.squeeze(-1).cpu().numpy(), traj["rew"])
            r_corr = pearson(shaped.R(o, a).squeeze(-1).cpu().numpy(), traj["rew"])
    return rets, corr, r_corr


def final_evaluation(eval_env, actor: Actor, run_dir: Path, args: Args) -> float:
    """The final policy on --final-eval-episodes fresh episodes (seeds FINAL_EVAL_SEED_BASE + i), written to
    final.json once per budget (a resumed finished run keeps it); its mean return, nan with 0 episodes."""
    path = run_dir / "final.json"
    done = json.loads(path.read_text()) if path.exists() else {}
    if done.get("step") == args.total_timesteps:
        return done["return_mean"]
    if args.final_eval_episodes == 0:
        return float("nan")
    rets = [e["return"] for e in deterministic_episodes(eval_env, actor, args.final_eval_episodes,
                                                         FINAL_EVAL_SEED_BASE)]
    out = {"step": args.total_timesteps, "episodes": len(rets), "seeds_from": FINAL_EVAL_SEED_BASE,
           "return_mean": float(np.mean(rets)), "return_std": float(np.std(rets)),
           "returns": [float(r) for r in rets]}
    path.write_text(json.dumps(out, indent=1) + "\n")
    return out["return_mean"]


def eval_row(step, rets, corr, r_corr, best_return, model_error, last, absorbing_logit, alpha, ratio, sps,
             wall_s) -> dict:
    return {"step": step, "return_mean": float(rets.mean()), "return_std": float(rets.std()),
            "best_return": best_return, "reward_corr": corr, "R_corr": r_corr, "model_error": model_error,
            "disc_loss": float(last["disc_loss"]), "expert_D": float(last["expert_D"]),
            "policy_D": float(last["policy_D"]), "absorbing_logit": absorbing_logit, "alpha": alpha,
            "synthetic_ratio": ratio, "entropy_real": float(last["entropy_real"]),
            "entropy_gen": float(last["entropy_gen"]), "sps": sps, "wall_s": wall_s}


def uses_model(args: Args) -> bool:
    """Whether the run trains the dynamics ensemble: for the shaping term, the rollouts or the action mixing."""
    return not args.plain_sac and (args.reward_shaping == "transition-aware" or args.model_rollouts
                                   or args.model_action_ratio > 0)


def progress_line(args: Args, step: int, last: dict, best_return: float, model_error: float, sps: float,
                  learn_sps: float = math.nan) -> str:
    """One line per --log-every steps: the phase, the latest evaluation, speed and the time left.

    The ETA counts at the learning phase's own rate (learn_sps), several times slower than STARTING_STEP's;
    before learning it says only when learning starts, since that rate is not known yet."""
    head = f"{args.env_id} {Path(args.run_dir).name} step {step}/{args.total_timesteps}:"
    if step <= args.starting_step:
        body = (f"pre-training the model (STARTING_STEP {args.starting_step}) model_err {model_error:.4f}"
                if uses_model(args) else f"random actions before learning (STARTING_STEP {args.starting_step})")
        return f"{head} {body} SPS {sps:.0f}, learning starts in {(args.starting_step - step) / max(sps, 1e-9) / 60:.0f} min"
    body = (f"return {last['return']:.1f} (best {best_return:.1f})" if math.isfinite(best_return)
            else "no evaluation yet")
    body += f" disc_loss {float(last['disc_loss']):.3f}" if not args.plain_sac else ""
    body += f" model_err {model_error:.4f}" if uses_model(args) else ""
    rate = learn_sps if math.isfinite(learn_sps) and learn_sps > 0 else sps
    return f"{head} {body} SPS {rate:.0f} ETA {(args.total_timesteps - step) / max(rate, 1e-9) / 60:.0f} min"


def checkpoint_state(modules: dict, sac: SAC, rb, gen, env, ep: Episode, step: int, best_return: float,
                     model_error: float, last: dict, rng, args: Args) -> dict:
    """Everything a resumed run needs to continue exactly as if it had not stopped: networks, optimisers,
    buffers, the episode in progress (its MuJoCo state included), every RNG and the logged state."""
    return {**{k: m.state_dict() for k, m in modules.items()}, "log_alpha": sac.log_alpha.detach().clone(),
            "rb": rb.state(), "gen": gen.state(), "step": step, "episodes": ep.count, "best_return": best_return,
            "episode": {**dataclasses.asdict(ep), "env": env_state(env)}, "model_error": model_error,
            "last": dict(last), **rng_states(rng), "args": dataclasses.asdict(args)}


def restore_checkpoint(ck: dict, modules: dict, sac: SAC, rb, gen, env, rng) -> tuple[int, Episode, float, float]:
    """Load every module, buffer, RNG and the episode in progress; returns (step, episode, best_return,
    model_error)."""
    for k, m in modules.items():
        m.load_state_dict(ck[k])
    with torch.no_grad():
        sac.log_alpha.copy_(ck["log_alpha"])
    rb.load(ck["rb"])
    gen.load(ck["gen"])
    set_rng_states(rng, ck)
    if "episode" not in ck:  # a checkpoint without the episode in progress: continue with a fresh episode
        seed = ck["args"]["seed"]
        return ck["step"], Episode(env.reset(seed=training_episode_seed(seed, ck["episodes"]))[0],
                                   count=ck["episodes"]), ck["best_return"], float("nan")
    saved = dict(ck["episode"])
    set_env_state(env, saved.pop("env"))
    return ck["step"], Episode(**saved), ck["best_return"], ck["model_error"]


def open_run(args: Args):
    """The run folder: refuse to overwrite a run, or load its checkpoint for --resume (arguments checked)."""
    run_dir = check_writable_dir(args.run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    if not args.resume:
        if run_dir.exists() and any(run_dir.iterdir()):
            raise UsageError(f"{run_dir} already holds a run: pass --resume to continue it or choose another --run-dir")
        return run_dir, ckpt_path, None
    if not run_dir.is_dir() or not any(run_dir.glob("checkpoint*.pt")):
        raise UsageError(f"--resume given but {ckpt_path} does not exist")
    remove_stale_tmp(run_dir)
    ck = load_checkpoint(ckpt_path)
    defaults = {f.name: f.default for f in dataclasses.fields(Args)} | ABSENT_MEANS
    changed, note = check_resume_args(ck["args"], dataclasses.asdict(args), ignore=RESUME_IGNORES, defaults=defaults)
    if changed:
        raise UsageError(f"--resume with different {flag_names(changed)} than {ckpt_path} was written with; "
                         f"resume with the stored values or start a new --run-dir")
    if note:
        print(note + " (the D_gen schedule stretches to the new budget)", file=sys.stderr)
    return run_dir, ckpt_path, ck


# ----------------------------------------------------------------------------------------------
# Main: setup, then Algorithm 1
# ----------------------------------------------------------------------------------------------
def main(args: Args) -> dict:
    args = resolve_defaults(args)
    validate(args)
    run_dir, ckpt_path, ck = open_run(args)
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    env, eval_env = make_env(args), make_env(args)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    check_memory(args, obs_dim, act_dim)
    expert = None if args.plain_sac else load_expert(args, obs_dim, act_dim)  # validated before run_dir exists
    # seeded again: collecting uncached demonstrations draws from the global RNGs, and the same seed must give
    # the same networks whether or not demos/ already held them
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    is_terminal = terminal_fn(args.env_id)
    run_dir.mkdir(parents=True, exist_ok=True)

    # ---- networks (hyper-parameter table) ----
    use_disc = not args.plain_sac
    use_model = uses_model(args)
    use_absorbing = use_disc and args.terminal_handling == "absorbing"
    resample_negatives = (use_disc and args.disc_negatives == "policy-actions"
                          and args.reward_shaping != "sampled-next-state")
    device = run_device(args)
    if expert is not None:
        expert = {k: v.to(device) if torch.is_tensor(v) else v for k, v in expert.items()}
    sac = make_sac(args, obs_dim, act_dim, low, high, device)
    actor = sac.actor
    shaped = ShapedReward(obs_dim, act_dim, args.disc_hidden, args.reward_shaping, args.gamma,
                          actor.action_scale, actor.action_bias).to(device)
    disc_opt = make_disc_opt(args, shaped, use_absorbing)
    if expert is not None:
        shaped.norm.set(expert["obs"])  # R and phi see states normalised by the expert data: fixed for the run
    model = GaussianEnsemble(args.ensemble_size, obs_dim, act_dim, args.model_hidden, args.num_elites).to(device)
    model_opt = make_adam(model.parameters(), args.model_lr)
    steps = make_steps(args.compile)
    rollout = functools.partial(steps.rollout, actor, model, is_terminal, horizon=args.horizon,
                                noise=args.rollout_sampling == "sample")

    # ---- buffers: D_env (with a held-out split for the model), D_gen ----
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)
    gen_total = args.horizon * args.rollout_batch_size * (args.total_timesteps - args.starting_step)
    gen = ReplayBuffer(max(1, min(args.gen_buffer_size, gen_total)) if use_model and args.model_rollouts else 1,
                       obs_dim, act_dim, device)
    ramp = max(1, args.total_timesteps - args.starting_step)

    modules = {"actor": actor, "qf1": sac.qf1, "qf2": sac.qf2, "qf1_t": sac.qf1_t, "qf2_t": sac.qf2_t,
               **shaped.parts(), "model": model, "q_opt": sac.q_opt, "actor_opt": sac.actor_opt,
               "alpha_opt": sac.alpha_opt, "disc_opt": disc_opt, "model_opt": model_opt}
    start_step, best_return, model_error = 0, -math.inf, float("nan")
    ep = Episode(env.reset(seed=training_episode_seed(args.seed, 0))[0])
    if ck is not None:
        start_step, ep, best_return, model_error = restore_checkpoint(ck, modules, sac, rb, gen, env, rng)
        truncate_csv(run_dir / "eval.csv", start_step)
        print(f"resumed {ckpt_path} at step {start_step}", flush=True)
    else:
        (run_dir / "args.json").write_text(json.dumps(dataclasses.asdict(args), indent=2) + "\n")
        info = run_info(None if expert is None else expert["return_mean"])
        (run_dir / "run_info.json").write_text(json.dumps(info, indent=2) + "\n")

    # ---- logging ----
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(run_dir / "tb"), purge_step=start_step + 1 if ck is not None else None)
    eval_file = open(run_dir / "eval.csv", "a", newline="")
    eval_log = csv.writer(eval_file)
    if eval_file.tell() == 0:
        eval_log.writerow(EVAL_FIELDS)
    nan = torch.tensor(float("nan"))
    last = {"disc_loss": nan, "expert_D": nan, "policy_D": nan, "model_loss": nan, "q_loss": nan,
            "return": float("nan"), "entropy_real": nan, "entropy_gen": nan}
    if ck is not None:
        last.update(ck.get("last", {}))
    extra_alpha = extra_temperature(args.policy_reward) if use_disc else 0.0

    # ---- Algorithm 1 ----
    env_step_time, t0_step, t_start = 0.0, start_step, time.time()
    train_time, train_steps = 0.0, 0  # the STARTING_STEP phase excluded, for the speed benchmark
    for global_step in range(start_step, args.total_timesteps):
        t_iter = time.perf_counter()
        training = global_step >= args.starting_step
        interact(env, actor, model, ep, rb, rng, args.seed,
                 args.model_action_ratio if use_model and training else 0.0)
        step = global_step + 1
        if use_model and (step in (args.starting_step, min(args.model_batch_size, args.starting_step))
                          or step % args.elite_every == 0):
            model_error = refresh_model(model, rb, args)
        if use_model and step % args.model_train_every == 0:
            last["model_loss"] = update_model(model, model_opt, rb, rng, args)
        if training:
            frac = linear_schedule(global_step, args.starting_step, ramp)
            if args.model_rollouts and use_model and global_step % args.rollout_every == 0:
                synthetic_rollouts(rollout, rb, gen, rng, args.rollout_batch_size * args.rollout_every)
            batch = sample_batches(rb, gen, expert, rng, frac, args)
            rows = batch.sac_rows
            if use_disc:
                inputs = steps.disc_inputs(shaped, actor, model, is_terminal, batch.obs, batch.actions,
                                           batch.next_obs, batch.terminated, rows, batch.n_expert, args,
                                           resample_negatives)
                last.update(steps.discriminator(shaped, disc_opt, inputs, use_absorbing, args))
                reward = steps.reward(shaped, inputs, rows, args)
            else:
                reward = batch.env_reward
            v_abs = (absorbing_value(absorbing_reward(shaped.absorbing.logit.detach(), args.policy_reward), args.gamma)
                     if use_absorbing else torch.zeros(1, device=device))
            real = rows < batch.n_expert + args.batch_size
            last.update(steps.sac(sac, batch.obs[rows], batch.actions[rows], batch.next_obs[rows],
                                  batch.terminated[rows], real, reward, extra_alpha, v_abs, args))
        dt = time.perf_counter() - t_iter
        env_step_time += dt
        if training:
            train_time, train_steps = train_time + dt, train_steps + 1

        # ---- evaluation, progress, checkpoints ----
        sps = (step - t0_step) / max(env_step_time, 1e-9)
        if step % args.eval_every == 0 or step == args.total_timesteps:
            rets, corr, r_corr = evaluate(eval_env, actor, shaped if use_disc else None, model, is_terminal, args)
            best_return = max(best_return, float(rets.mean()))
            ratio = args.max_synthetic_ratio * linear_schedule(global_step, args.starting_step, ramp) \
                if (args.model_rollouts and use_model and training) else 0.0
            row = eval_row(step, rets, corr, r_corr, best_return, model_error, last,
                           float(shaped.absorbing.logit.detach()) if use_absorbing else float("nan"),
                           float(sac.log_alpha.detach().exp()), ratio, sps, time.time() - t_start)
            eval_log.writerow([f"{row[k]:.6g}" if isinstance(row[k], float) else row[k] for k in EVAL_FIELDS])
            eval_file.flush()
            for k, v in row.items():
                if k != "step":
                    writer.add_scalar(f"eval/{k}", v, step)
            writer.add_scalar("losses/model_loss", float(last["model_loss"]), step)
            writer.add_scalar("losses/q_loss", float(last["q_loss"]), step)
            last["return"] = row["return_mean"]
        if step % args.log_every == 0:
            print(progress_line(args, step, last, best_return, model_error, sps,
                                train_steps / train_time if train_steps else math.nan), flush=True)
            writer.add_scalar("charts/SPS", sps, step)
        if step % args.checkpoint_every == 0 or step == args.total_timesteps:
            atomic_save(checkpoint_state(modules, sac, rb, gen, env, ep, step, best_return, model_error, last, rng,
                                         args), ckpt_path)
    eval_file.close()
    writer.close()
    final = final_evaluation(eval_env, actor, run_dir, args)
    env.close()
    eval_env.close()
    steps_done = args.total_timesteps - t0_step
    return {"run_dir": str(run_dir), "best_return": best_return, "final_return": final, "steps": steps_done,
            "sps": steps_done / max(env_step_time, 1e-9), "last_return": last["return"],
            "train_steps": train_steps, "train_sps": train_steps / max(train_time, 1e-9)}


if __name__ == "__main__":
    sys.exit(run_cli(main, Args))
