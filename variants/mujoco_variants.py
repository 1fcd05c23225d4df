"""The research engine beside meirl_mujoco.py: every baseline, preset and ablation of ME-IRL on
stochastic MuJoCo, built on the teaching file's maths and networks.

    python variants/mujoco_variants.py --env-id Hopper-v4 --method dac       # faithful DAC
    python variants/mujoco_variants.py --env-id Hopper-v4 --method meirl-paper # the paper literally
    python variants/mujoco_variants.py --env-id Hopper-v4 --reward-shaping none # shaping off
    python variants/mujoco_variants.py --env-id Hopper-v4 --plain-sac        # SAC on the env reward

At meirl_mujoco.py's defaults it computes exactly what that file computes (tests/golden). What
each flag changes, and why, is in docs/meirl_mujoco.md.
"""

from __future__ import annotations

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
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import meirl_mujoco as mm  # noqa: E402
from gradient_steps import compiled_steps, gradient_step, make_adam  # noqa: E402
from mujoco_demos import make_env as make_noisy_env  # noqa: E402
from mujoco_demos import finish_run, mean_length, policy_episodes, terminal_fn  # noqa: E402
from mujoco_nets import (GaussianEnsemble, ReplayBuffer, make_sac, real_split,  # noqa: E402
                        refresh_model)
from runfiles import (EvalLog, Timer, UsageError, atomic_save, check_positive,  # noqa: E402
                      check_seed, hours_minutes, open_run, run_cli)
from video import check_rendering, recorded_episode  # noqa: E402

Shaping = Literal["transition-aware", "none", "state-only", "sampled-next-state"]


@dataclasses.dataclass
class Args(mm.Args):
    """ME-IRL and its variants on stochastic MuJoCo: meirl_mujoco.py's flags and these."""

    noise_mode: Literal["action", "state"] = "action"  # where the dynamics noise enters
    demo_seed: int = 0  # seed of the first expert episode when demonstrations are collected
    # ---- method and ablations ----
    # f: transition-aware R + g E_T[phi(s')] - phi (paper); none R(s,a); state-only R(s);
    # sampled-next-state R + g phi(s'_observed) - phi
    reward_shaping: Shaping = "transition-aware"
    model_rollouts: bool = True  # H-step model rollouts into D_gen (off: the paper's mbirl_sac)
    # after a termination: DAC's absorbing state with a learned logit, or mask (no bootstrap)
    terminal_handling: Literal["absorbing", "mask"] = "absorbing"
    absorbing_lr: float = 3e-2  # learning rate of the absorbing state's logit
    # discriminator negatives: D_env states with actions of the current pi, or the stored ones
    disc_negatives: Literal["policy-actions", "replay"] = "policy-actions"
    disc_synthetic: bool = False  # the discriminator's policy side is SAC's batch, D_gen included
    # meirl: the flags; meirl-paper: the paper's literal estimator; dac: faithful DAC on SAC
    method: Literal["meirl", "meirl-paper", "dac"] = "meirl"
    # discriminator: airl exp f / (exp f + pi(a|s)) (paper); gail sigmoid(f)
    disc_form: Literal["airl", "gail"] = "gail"
    # SAC reward: logit log D - log(1-D) (paper); soft-logit f at temperature alpha + 1; f;
    # gail -log(1 - D)
    policy_reward: Literal["logit", "soft-logit", "f", "gail"] = "gail"
    plain_sac: bool = False  # SAC on the true env reward, no discriminator or model
    # ---- the hyper-parameter table ----
    tau: float = mm.TAU  # target-critic smoothing coefficient
    buffer_size: int = mm.BUFFER_SIZE  # capacity of D_env
    alpha_lr: float = mm.ALPHA_LR  # entropy-coefficient learning rate (target entropy -|A|)
    autotune: bool = True  # tune alpha to the target entropy; off: alpha stays at --alpha
    alpha: float = mm.INITIAL_ALPHA  # initial entropy coefficient
    # critic target's entropy term: sac -alpha log pi; target-centred -alpha (log pi + H_target)
    entropy_bonus: Literal["sac", "target-centred", "none"] = "sac"
    max_grad_norm: float = mm.MAX_GRAD_NORM  # gradient-norm clip of every network
    policy_hidden: int = mm.POLICY_HIDDEN  # policy width ([64, 64], tanh)
    critic_hidden: int = mm.CRITIC_HIDDEN  # critic width ([128, 128], ReLU)
    disc_hidden: int = mm.DISC_HIDDEN  # width of R and phi ([100, 100], ReLU)
    model_hidden: int = mm.MODEL_HIDDEN  # model width (the paper's capacity ablation: 8 to 256)
    model_lr: float = mm.MODEL_LR  # model learning rate
    model_batch_size: int = mm.MODEL_BATCH_SIZE  # transitions per member in each model step
    model_train_every: int = 1  # one model MLE step every this many env steps
    holdout_every: int = mm.HOLDOUT_EVERY  # every this-many-th transition is held out
    elite_every: int = mm.ELITE_EVERY  # steps between refreshing the normaliser and elites
    rollout_every: int = 1  # start rollout_every * rollout_batch_size rollouts every so often
    # synthetic s': a sample of a random elite's Gaussian (MBPO), or that elite's mean
    rollout_sampling: Literal["sample", "mean"] = "sample"
    gen_buffer_size: int = mm.GEN_BUFFER_SIZE  # final capacity of D_gen
    log_every: int = mm.LOG_EVERY  # steps between progress lines
    # bfloat16 autocast for the model's MLE step (fast only with AMX; changes the numbers)
    model_bf16: bool = False
    # ---- CleanRL's tracking (docs/logging.md) ----
    capture_video: bool = False  # each evaluation's first episode as videos/step_<N>.gif
    wandb_project_name: str | None = None  # --track's project (default: $WANDB_PROJECT or meirl)
    wandb_entity: str | None = None  # --track's entity, a team or user (default: $WANDB_ENTITY)


# --method presets: the fields each one sets (a flag given with another value is refused)
PRESETS = {
    # Kostrikov et al. 2019: D = sigmoid(g(s, a)), gradient penalty 10, absorbing states,
    # negatives from the replay buffer, reward log D - log(1 - D); SAC as the policy learner
    "dac": dict(disc_form="gail", reward_shaping="none", model_rollouts=False,
                model_action_ratio=0.0, disc_negatives="replay", grad_penalty=10.0,
                terminal_handling="absorbing", policy_reward="logit"),
    # the paper read literally: D = exp f / (exp f + pi), reward log D - log(1 - D), no penalty
    "meirl-paper": dict(disc_form="airl", policy_reward="logit", grad_penalty=0.0),
}


def apply_preset(args: Args) -> dict:
    """The fields --method sets; refuses a flag that was given another value than the preset's."""
    preset = PRESETS.get(args.method, {})
    defaults = {f.name: f.default for f in dataclasses.fields(Args)}
    clash = [k for k, v in preset.items() if getattr(args, k) != v
             and getattr(args, k) != defaults[k]]
    if clash:
        given = ", ".join(f"--{k.replace('_', '-')} {preset[k]}" for k in clash)
        raise UsageError(f"--method {args.method} sets {given}; drop those flags or use --method "
                         "meirl")
    return dict(preset)


def run_name(args: Args) -> str:
    if args.plain_sac:
        return "sac"
    if args.method != "meirl":
        return args.method
    return args.reward_shaping + ("" if args.model_rollouts else "__norollouts")


def resolve_defaults(args: Args) -> Args:
    """The preset's fields, then meirl_mujoco's per-task defaults."""
    mm.check_env_id(args.env_id)
    return mm.resolve_defaults(dataclasses.replace(args, **apply_preset(args)), run_name(args))


def stored_args(run_dir: Path) -> Args:
    """The Args of a finished or interrupted run, from its args.json."""
    import json

    stored = json.loads((Path(run_dir) / "args.json").read_text())
    return resolve_defaults(Args(**stored | {"resume": False}))


def validate(args: Args) -> None:
    """meirl_mujoco's checks, then one clear line for every impossible variant argument."""
    mm.validate(args)
    positive = ("buffer_size", "policy_hidden", "critic_hidden", "disc_hidden", "model_hidden",
                "holdout_every", "elite_every", "model_batch_size", "model_train_every",
                "rollout_every", "gen_buffer_size", "log_every", "tau", "alpha_lr", "alpha",
                "absorbing_lr", "model_lr", "max_grad_norm")
    check_positive(args, positive)
    check_seed(args.demo_seed, "--demo-seed")
    if args.holdout_every < 2:
        raise UsageError(f"--holdout-every must be >= 2 (1 would hold out every transition), "
                         f"got {args.holdout_every}")
    if not 0.0 < args.tau <= 1.0:
        raise UsageError(f"--tau must be in (0, 1], got {args.tau}")
    if args.policy_reward == "soft-logit" and args.disc_form != "airl":
        raise UsageError("--policy-reward soft-logit folds -log pi into the temperature: it needs "
                         "--disc-form airl")
    if args.capture_video:
        check_rendering(args.env_id)


def check_memory(args: Args, obs_dim: int, act_dim: int) -> None:
    """Refuse buffer sizes that cannot fit in this machine's memory, before allocating."""
    row = 4 * (2 * obs_dim + act_dim + 1) + 1  # float32 s, a, s', r and a bool
    real = min(args.buffer_size, args.total_timesteps)
    synthetic = min(args.gen_buffer_size,
                    args.horizon * args.rollout_batch_size * args.total_timesteps)
    need = row * (real + synthetic)
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    if need > 0.8 * have:
        raise UsageError(f"the replay buffers need about {need / 2**30:.1f} GiB, more than this "
                         f"machine's {have / 2**30:.1f} GiB allows; lower --buffer-size or "
                         f"--gen-buffer-size")


def uses_model(args: Args) -> bool:
    """Whether the run trains the dynamics ensemble: for the shaping, rollouts or action mixing."""
    return not args.plain_sac and (args.reward_shaping == "transition-aware" or args.model_rollouts
                                   or args.model_action_ratio > 0)


def synthetic_rows(args: Args) -> int:
    """G: D_gen rows drawn at every step, the most SAC's batch ever uses."""
    rollouts = uses_model(args) and args.model_rollouts
    return int(round(args.max_synthetic_ratio * args.batch_size)) if rollouts else 0


# ----------------------------------------------------------------------------------------------
# The variants' maths
# ----------------------------------------------------------------------------------------------
def discriminator_logit(f, log_pi, form: str = "airl"):
    """airl: D = exp(f) / (exp(f) + pi(a|s)) = sigmoid(f - log pi); gail: D = sigmoid(f)."""
    return f - log_pi if form == "airl" else f


def disc_loss(logit_expert, logit_policy):
    """Eq. (disc_loss): -E_exp[log D] - E_pi[log(1 - D)], computed from logits."""
    return -F.logsigmoid(logit_expert).mean() - F.logsigmoid(-logit_policy).mean()


def negative_samples(actor, mean, log_std, stored_actions, kind: str):
    """Actions and log pi(a|s) of the discriminator's policy side on D_env states. AIRL's D is
    optimal at f* = log rho_E(s,a) / rho(s) only if its negatives come from this pi; with stored
    actions of older policies f* drifts as pi sharpens (docs/meirl_mujoco.md)."""
    if kind == "policy-actions":
        return actor.sample(mean, log_std)
    return stored_actions, actor.log_prob(mean, log_std, stored_actions)


def policy_reward_from_logit(logit, f, kind: str):
    """Section 4.1: log D - log(1 - D) = logit = f - log pi; 'soft-logit' moves -log pi into SAC's
    temperature (extra_temperature), 'f' drops it, 'gail' pays -log(1 - D) = softplus(logit)."""
    if kind == "gail":
        return mm.gail_reward(logit)
    return logit if kind == "logit" else f


def sac_reward(f, log_pi, args: Args):
    """Step 3's reward of rows with shaped reward f: --disc-form's logit, then --policy-reward."""
    return policy_reward_from_logit(discriminator_logit(f, log_pi, args.disc_form), f,
                                    args.policy_reward)


def absorbing_reward(logit_abs, kind: str):
    """Reward of the absorbing state from its logit: no action is taken there, so no log pi."""
    return F.softplus(logit_abs) if kind == "gail" else logit_abs


def extra_temperature(kind: str) -> float:
    """Temperature added to SAC's alpha: with reward f - log pi for the current pi, SAC's soft
    backup at alpha equals that of reward f at alpha + 1 (Q' = Q + log pi)."""
    return 1.0 if kind == "soft-logit" else 0.0


def soft_next_value(q_next, log_pi_next, alpha, entropy_ref):
    """V(s') = min_i Q_i(s', a') + alpha (-log pi(a'|s') - entropy_ref), a' ~ pi; SAC has
    entropy_ref 0, target-centred the target entropy (a zero bonus on average there)."""
    return q_next - alpha * (log_pi_next + entropy_ref)


class VariantReward(mm.ShapedReward):
    """f in the forms of --reward-shaping: transition-aware (meirl_mujoco's), none (R(s, a)),
    state-only (R(s), AIRL's disentangling form) and sampled-next-state (phi at the observed s')."""

    def __init__(self, obs_dim, act_dim, hidden, shaping: str, gamma, action_scale, action_bias):
        self.shaping = shaping
        self.use_phi = shaping in ("transition-aware", "sampled-next-state")
        super().__init__(obs_dim, act_dim, hidden, gamma, action_scale, action_bias)

    def reward_dim(self, obs_dim, act_dim):
        return obs_dim if self.shaping == "state-only" else obs_dim + act_dim

    def reward_input(self, obs, act):
        return self.norm(obs) if self.shaping == "state-only" else super().reward_input(obs, act)

    def forward(self, obs, act, next_obs, next_terminal):
        return super().forward(obs, act, next_obs, next_terminal) if self.use_phi else self.R(obs,
                                                                                              act)

    def trained_parameters(self) -> list:
        return super().trained_parameters() if self.use_phi else [*self.reward_net.parameters()]


def next_states_for_f(shaping, model, is_terminal, obs, act, real_next, real_term, num_samples):
    """What E_T averages over: K samples of the elite mixture (transition-aware), else the s'."""
    if shaping == "transition-aware":
        return mm.model_next_states(model, is_terminal, obs, act, num_samples)
    return real_next[None], real_term.view(1, -1)


def gradient_penalty(shaped: VariantReward, obs, act, n_expert):
    """meirl_mujoco's penalty on g = R - phi, or on g = R where f has no phi."""
    if shaped.use_phi:
        return mm.gradient_penalty(shaped, obs, act, n_expert)
    eps = torch.rand(n_expert, 1, device=obs.device)
    x_r = shaped.reward_input(obs, act)
    x_r = (eps * x_r[:n_expert] + (1 - eps) * x_r[n_expert:]).requires_grad_(True)
    (grad,) = torch.autograd.grad(shaped.reward_net(x_r).sum(), [x_r], create_graph=True)
    return ((grad.norm(dim=-1) - 1.0) ** 2).mean()


# ----------------------------------------------------------------------------------------------
# Algorithm 1's steps with the variants' switches
# ----------------------------------------------------------------------------------------------
def update_model(model: GaussianEnsemble, model_opt, rb, rng, args: Args):
    """Step 1: one maximum-likelihood step of T_hat (in bfloat16 matmuls with --model-bf16)."""
    train_ids, _ = real_split(rb.size, args.holdout_every)
    ids = train_ids[rng.integers(0, len(train_ids), (args.ensemble_size, args.model_batch_size))]
    o, a, o2, _, _ = rb.get(ids)
    with torch.autocast(o.device.type, dtype=torch.bfloat16, enabled=args.model_bf16):
        loss = model.loss(o, a, o2)
    gradient_step(model_opt, loss, args.max_grad_norm)
    return loss.detach()


def discriminator_inputs(shaped, actor, model, is_terminal, obs, act, next_obs, term, sac_rows,
                         B: int, args: Args, resample_negatives: bool):
    """meirl_mujoco.discriminator_inputs with log pi(a|s) of every row, the negatives of
    --disc-negatives, the policy side of --disc-synthetic and the s' of --reward-shaping.
    Returns (obs, actions, next samples, their terminal flags, terminated, log_pi, disc_rows)."""
    with torch.no_grad():
        mean, log_std = actor(obs)
        log_pi = actor.log_prob(mean, log_std, act)
        neg = sac_rows if args.disc_synthetic else torch.arange(B, 2 * B, device=obs.device)
        disc_rows = torch.cat([torch.arange(B, device=obs.device), neg])
        if resample_negatives:
            a_neg, log_pi_neg = negative_samples(actor, mean[neg], log_std[neg], act[neg],
                                                 args.disc_negatives)
            n = len(obs)
            obs, act = torch.cat([obs, obs[neg]]), torch.cat([act, a_neg])
            next_obs, term = torch.cat([next_obs, next_obs[neg]]), torch.cat([term, term[neg]])
            log_pi = torch.cat([log_pi, log_pi_neg])
            disc_rows = torch.cat([torch.arange(B, device=obs.device),
                                   torch.arange(n, n + B, device=obs.device)])
        next_s, next_term = next_states_for_f(args.reward_shaping, model, is_terminal, obs, act,
                                              next_obs, term, args.num_next_state_samples)
        return obs, act, next_s, next_term, term, log_pi, disc_rows


def update_discriminator(shaped, disc_opt, inputs, use_absorbing: bool, args: Args):
    """Step 2 with --disc-form's D and, with --terminal-handling mask, no absorbing visits."""
    obs, act, next_s, next_term, term, log_pi, rows = inputs
    B = len(rows) // 2
    f = shaped(obs[rows], act[rows], next_s[:, rows], next_term[:, rows])
    logit = discriminator_logit(f, log_pi[rows], args.disc_form)
    if use_absorbing:
        done = term[rows].squeeze(-1).float()
        loss = mm.disc_loss_absorbing(logit[:B], logit[B:], shaped.absorbing.logit, done[:B],
                                      done[B:])
    else:
        loss = disc_loss(logit[:B], logit[B:])
    if args.grad_penalty > 0:
        loss = loss + args.grad_penalty * gradient_penalty(shaped, obs[rows], act[rows], B)
    gradient_step(disc_opt, loss, args.max_grad_norm)
    logit = logit.detach()
    return {"disc_loss": loss.detach(), "expert_D": torch.sigmoid(logit[:B]).mean(),
            "policy_D": torch.sigmoid(logit[B:]).mean()}


def learned_reward(shaped, inputs, sac_rows, args: Args):
    """Step 3's reward of SAC's rows (Section 4.1 and --policy-reward)."""
    obs, act, next_s, next_term, _, log_pi, _ = inputs
    with torch.no_grad():
        f = shaped(obs[sac_rows], act[sac_rows], next_s[:, sac_rows], next_term[:, sac_rows])
        return sac_reward(f, log_pi[sac_rows], args)


def update_sac(sac, obs, act, next_obs, term, real, reward, extra_alpha: float, v_abs, args: Args):
    """Step 3 with --entropy-bonus, --autotune, --tau and --policy-reward's extra temperature."""
    alpha = sac.log_alpha.detach().exp() + extra_alpha
    with torch.no_grad():
        a2, log_pi2 = sac.actor.sample(*sac.actor(next_obs))
        entropy_ref = sac.target_entropy if args.entropy_bonus == "target-centred" else 0.0
        q_next = soft_next_value(torch.min(sac.qf1_t(next_obs, a2), sac.qf2_t(next_obs, a2)),
                                 log_pi2, 0.0 if args.entropy_bonus == "none" else alpha,
                                 entropy_ref)
        target = mm.critic_target(reward, q_next, term, args.gamma, v_abs)
    q_loss = mm.critic_loss(sac.qf1, sac.qf2, obs, act, target)
    gradient_step(sac.q_opt, q_loss, args.max_grad_norm)
    pi, log_pi = sac.actor.sample(*sac.actor(obs))
    loss = mm.actor_loss(sac.qf1, sac.qf2, obs, pi, log_pi, alpha)
    gradient_step(sac.actor_opt, loss, args.max_grad_norm)
    if args.autotune:
        gradient_step(sac.alpha_opt,
                      -(sac.log_alpha * (log_pi.detach() + sac.target_entropy)).mean())
    with torch.no_grad():
        torch._foreach_lerp_([*sac.qf1_t.parameters(), *sac.qf2_t.parameters()],
                             [*sac.qf1.parameters(), *sac.qf2.parameters()], args.tau)
        neg_log_pi = -log_pi.detach().squeeze(-1)
        return {"q_loss": q_loss.detach(), "actor_loss": loss.detach(), "alpha": alpha,
                "entropy_real": mm.masked_mean(neg_log_pi, real),
                "entropy_gen": mm.masked_mean(neg_log_pi, ~real)}



# ----------------------------------------------------------------------------------------------
# Evaluation and progress
# ----------------------------------------------------------------------------------------------
def evaluation_episodes(eval_env, actor, step: int, args: Args) -> list[dict]:
    """The evaluation's episodes; with --capture-video the first one is played on a rendering copy
    of the task (the same episode) and saved as run_dir/videos/step_<step>.gif."""
    if not args.capture_video:
        return policy_episodes(eval_env, actor.act, args.eval_episodes, mm.EVAL_SEED_BASE)
    gif = Path(args.run_dir) / "videos" / f"step_{step}.gif"
    first = recorded_episode(args, actor.act, mm.EVAL_SEED_BASE, gif)
    return [first, *policy_episodes(eval_env, actor.act, args.eval_episodes - 1,
                                    mm.EVAL_SEED_BASE + 1)]


def evaluate(eval_env, actor, shaped, model, is_terminal, step: int, args: Args):
    """The deterministic policy on the true (noisy) env, the same episodes every time; with a
    discriminator, the correlation of the SAC reward, and of R alone, with the true reward.
    Returns (episodes, the two correlations)."""
    episodes = evaluation_episodes(eval_env, actor, step, args)
    if shaped is None:
        return episodes, float("nan"), float("nan")
    traj = {k: np.concatenate([e[k] for e in episodes]) for k in ("obs", "act", "next_obs", "term",
                                                                  "rew")}
    device = actor.action_scale.device
    o, a, o2 = (torch.as_tensor(traj[k], dtype=torch.float32, device=device)
                for k in ("obs", "act", "next_obs"))
    d = torch.as_tensor(traj["term"], dtype=torch.bool, device=device).view(-1, 1)
    with torch.no_grad():
        f = shaped(o, a, *next_states_for_f(args.reward_shaping, model, is_terminal, o, a, o2, d,
                                            args.num_next_state_samples))
        learned = sac_reward(f, actor.log_prob(*actor(o), a), args)
        return (episodes, mm.pearson(learned.squeeze(-1).cpu().numpy(), traj["rew"]),
                mm.pearson(shaped.R(o, a).squeeze(-1).cpu().numpy(), traj["rew"]))


def evaluation_row(eval_env, net: mm.Learners, is_terminal, state: mm.RunState, step, ratio,
                   timer, use_disc, use_absorbing, args: Args) -> dict:
    episodes, corr, r_corr = evaluate(eval_env, net.sac.actor, net.shaped if use_disc else None,
                                      net.model, is_terminal, step, args)
    rets = np.asarray([e["return"] for e in episodes])
    state.best_return = max(state.best_return, float(rets.mean()))
    state.last["return"] = float(rets.mean())
    last = {k: float(state.last[k]) for k in ("disc_loss", "expert_D", "policy_D", "entropy_real",
                                              "entropy_gen")}
    logit = float(net.shaped.absorbing.logit.detach()) if use_absorbing else float("nan")
    return {"step": step, "return_mean": float(rets.mean()), "return_std": float(rets.std()),
            "best_return": state.best_return, "reward_corr": corr, "R_corr": r_corr,
            "model_error": state.model_error, "length": mean_length(episodes), **last,
            "absorbing_logit": logit, "alpha": float(net.sac.log_alpha.detach().exp()),
            "synthetic_ratio": ratio, "sps": timer.sps(step), "wall_s": time.time() - timer.wall0}


def progress_line(args: Args, step: int, state: mm.RunState, timer: Timer) -> str:
    """meirl_mujoco's progress line, for runs without a model or a discriminator too."""
    if uses_model(args) and not args.plain_sac:
        return mm.progress_line(args, step, state, timer)
    head = f"{args.env_id} {Path(args.run_dir).name} step {step}/{args.total_timesteps}:"
    sps = timer.sps(step)
    if step <= args.starting_step:
        left = hours_minutes((args.starting_step - step) / max(sps, 1e-9))
        return (f"{head} random actions before learning (STARTING_STEP {args.starting_step}) "
                f"SPS {sps:.0f}, learning starts in {left}")
    body = (f"return {state.last['return']:.1f} (best {state.best_return:.1f})"
            if math.isfinite(state.best_return) else "no evaluation yet")
    body += f" disc_loss {float(state.last['disc_loss']):.3f}" if not args.plain_sac else ""
    rate = timer.train_sps() if math.isfinite(timer.train_sps()) else sps
    eta = hours_minutes((args.total_timesteps - step) / max(rate, 1e-9))
    return f"{head} {body} SPS {rate:.0f} ETA {eta}"


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------
def make_learners(args: Args, env, expert, use_absorbing: bool, device) -> mm.Learners:
    """meirl_mujoco.make_learners at the variant's sizes, shaping form and optimiser groups."""
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    sac = make_sac(obs_dim, act_dim, low, high, (args.policy_hidden, args.critic_hidden),
                   (args.policy_lr, args.q_lr, args.alpha_lr), args.alpha, device)
    shaped = VariantReward(obs_dim, act_dim, args.disc_hidden, args.reward_shaping, args.gamma,
                           sac.actor.action_scale, sac.actor.action_bias).to(device)
    disc_opt = mm.make_disc_opt(shaped, args.disc_lr, args.absorbing_lr if use_absorbing else None)
    if expert is not None:
        shaped.norm.set(expert["obs"])
    model = GaussianEnsemble(args.ensemble_size, obs_dim, act_dim, args.model_hidden,
                             args.num_elites).to(device)
    return mm.Learners(sac, shaped, disc_opt, model, make_adam(model.parameters(), args.model_lr))


def main(args: Args) -> dict:
    args = resolve_defaults(args)
    validate(args)
    run_dir, ckpt_path, ck = open_run(args, mm.RESUME_IGNORES,
                                      " (the D_gen schedule stretches to the new budget)")
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    env, eval_env = (make_noisy_env(args.env_id, args.noise_std, args.noise_mode) for _ in range(2))
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    check_memory(args, obs_dim, act_dim)
    device = mm.run_device(args)
    expert = None if args.plain_sac else mm.load_expert(
        args.env_id, args.noise_std, args.num_expert_trajs, args.demo_path, args.noise_mode,
        args.demo_seed, device)
    np.random.seed(args.seed)  # collecting uncached demonstrations draws from the global RNGs
    torch.manual_seed(args.seed)
    use_disc, use_model = not args.plain_sac, uses_model(args)
    use_absorbing = use_disc and args.terminal_handling == "absorbing"
    net = make_learners(args, env, expert, use_absorbing, device)
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)
    gen_total = args.horizon * args.rollout_batch_size * (args.total_timesteps - args.starting_step)
    rollouts = use_model and args.model_rollouts
    gen = ReplayBuffer(max(1, min(args.gen_buffer_size, gen_total)) if rollouts else 1, obs_dim,
                       act_dim, device)
    state = mm.start_or_resume(ck, args, net, rb, gen, env, rng, run_dir,
                               expert or {"return_mean": None, "sha256": None})
    log = EvalLog(run_dir, mm.EVAL_FIELDS, state.step, ck is not None, args)
    timer = Timer(state.step)
    train(args, env, eval_env, net, expert, rb, gen, rng, state, log, timer, ckpt_path,
          (use_disc, use_model, use_absorbing))
    log.close()
    return finish_run(env, eval_env, net.sac.actor.act, run_dir, args, state, timer,
                      mm.FINAL_EVAL_SEED_BASE)


def train(args: Args, env, eval_env, net, expert, rb, gen, rng, state, log, timer, ckpt_path,
          uses) -> None:
    """Algorithm 1 as in meirl_mujoco.main, with each variant's switch where it acts."""
    use_disc, use_model, use_absorbing = uses
    actor, shaped, model, is_terminal = net.sac.actor, net.shaped, net.model, terminal_fn(
        args.env_id)
    steps = compiled_steps(args.compile, rollout=mm.rollout_steps, disc_inputs=discriminator_inputs,
                           discriminator=update_discriminator, reward=learned_reward,
                           sac=update_sac)
    rollout = functools.partial(steps.rollout, actor, model, is_terminal, horizon=args.horizon,
                                noise=args.rollout_sampling == "sample")
    resample_negatives = (use_disc and args.disc_negatives == "policy-actions"
                          and args.reward_shaping != "sampled-next-state")
    extra_alpha = extra_temperature(args.policy_reward) if use_disc else 0.0
    G, ramp = synthetic_rows(args), max(1, args.total_timesteps - args.starting_step)
    rollouts = args.model_rollouts and use_model
    for global_step in range(state.step, args.total_timesteps):
        timer.start()
        training = global_step >= args.starting_step
        mm.interact(env, actor, model, state.ep, rb, rng, args.seed,
                    args.model_action_ratio if use_model and training else 0.0)
        step = global_step + 1
        if use_model and (
            step in (args.starting_step, min(args.model_batch_size, args.starting_step))
                          or step % args.elite_every == 0):
            state.model_error = refresh_model(model, rb, args.num_elites, args.holdout_every)
        if use_model and step % args.model_train_every == 0:
            state.last["model_loss"] = update_model(model, net.model_opt, rb, rng, args)
        if training:
            frac = mm.linear_schedule(global_step, args.starting_step, ramp)
            if rollouts and global_step % args.rollout_every == 0:
                mm.synthetic_rollouts(rollout, rb, gen, rng,
                                      args.rollout_batch_size * args.rollout_every)
            batch = mm.sample_batches(rb, gen, expert, rng, frac, G, args, args.gen_buffer_size)
            rows = batch.sac_rows
            if use_disc:
                inputs = steps.disc_inputs(shaped, actor, model, is_terminal, batch.obs,
                                           batch.actions, batch.next_obs, batch.terminated, rows,
                                           batch.n_expert, args, resample_negatives)
                state.last.update(steps.discriminator(shaped, net.disc_opt, inputs, use_absorbing,
                                                      args))
                reward = steps.reward(shaped, inputs, rows, args)
            else:
                reward = batch.env_reward
            v_abs = (mm.absorbing_value(absorbing_reward(shaped.absorbing.logit.detach(),
                                                         args.policy_reward), args.gamma)
                     if use_absorbing else torch.zeros(1, device=rb.device))
            real = rows < batch.n_expert + args.batch_size
            state.last.update(steps.sac(net.sac, batch.obs[rows], batch.actions[rows],
                                        batch.next_obs[rows], batch.terminated[rows], real, reward,
                                        extra_alpha, v_abs, args))
        timer.stop(training)
        log.train(step, state.last, timer.sps(step), env.pop_finished())
        if step % args.eval_every == 0 or step == args.total_timesteps:
            ratio = args.max_synthetic_ratio * frac if rollouts and training else 0.0
            log.write(evaluation_row(eval_env, net, is_terminal, state, step, ratio, timer,
                                     use_disc, use_absorbing, args))
        if step % args.log_every == 0:
            print(progress_line(args, step, state, timer), flush=True)
        if step % args.checkpoint_every == 0 or step == args.total_timesteps:
            atomic_save(mm.checkpoint_state(net, rb, gen, env, state, step, rng, args), ckpt_path)


if __name__ == "__main__":
    sys.exit(run_cli(main, Args))
