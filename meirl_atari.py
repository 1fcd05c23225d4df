"""Model-Enhanced IRL on sticky-action Atari with a Dreamer-v2 RSSM as the transition model.

    python meirl_atari.py --game SpaceInvaders --preset small --cnn-multiplier 16
    python meirl_atari.py --game BattleZone --preset paper --device cuda    # the RSSM table's sizes
    python meirl_atari.py --game SpaceInvaders --preset small --resume

The paper's Atari extension (Sec. 5 "Stochastic Atari Task", Supplementary "Atari Experiment
Details" and its RSSM table), following the steps of Algorithm 1 (Supplementary "Algorithmic
Framework"; its lines are numbered below as l. N). The RSSM's filtered posterior s_t = (h_t, z_t)
is the state of the IRL problem, and the transition-aware shaping (the f_theta of paper Eq.
"discriminator") is computed in that latent space,

    f(s_t, a_t) = R(s_t, a_t) + gamma (1 - d) E_{z' ~ prior(h')}[phi(h', z')] - phi(s_t),
    h' = GRU(h_t, z_t, a_t),

the expectation taken under the learned transition model (the RSSM prior), never the observed
next frame. D = exp f / (exp f + pi(a|s)) is trained by cross-entropy (Eq. "disc_loss"). SAC gets
f and adds the entropy -alpha log pi itself, so the paper's policy reward log D - log(1 - D) =
f - log pi counts the entropy once. The policy is discrete SAC (Christodoulou 2019): the paper's
categorical actor with "the policy update logic changed accordingly".

Per agent step (main, below): act with pi into the replay (l. 5-6); every --train-every steps
once the replay holds --learning-starts steps: one maximum-likelihood step of the RSSM on agent
and expert sequences (l. 11), one step of D on their latent transitions (l. 14-15), one SAC step
under f (l. 18-19). Its parts (RSSM, replay, discrete SAC, player) are atari_nets.py, the frames
atari_env.py, the run folder runfiles.py, atari_logs.py and `Run` below.

Choices where the paper is silent (docs/meirl_atari.md): free nats 0 and KL scale 0.1 (Dreamer-v2's
Atari setting; the table's 1.0 starves the prior of gradient); one update of each part every
--train-every agent steps; no synthetic rollouts feed the policy, the model enters through
E_prior[phi] only; the discriminator's policy side takes actions from the current pi.
The baselines and ablations are variants/atari_variants.py.
"""

from __future__ import annotations

import dataclasses
import json
import random
import sys
import time
from pathlib import Path
from typing import Literal, get_args

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from atari_env import (OBS_PIPELINE, Game, check_memory, check_threads, demo_dir_of, demo_files,
                       env_state, make_env, preprocess, read_demos, restore_env, set_threads)
from atari_logs import (EVAL_COLUMNS, GROW_NOTE, PROGRESS_COLUMNS, RESUME_IGNORES, done_line,
                        eta_text, eval_scalars, read_run_checkpoint)
from atari_nets import (MAX_ACTIONS, RSSM, DiscreteSAC, Player, SequenceBuffer, WorldModel,
                        categorical_kl, check_device, check_network_memory, demo_buffer, evaluate,
                        mlp, mlp_parameters, sac_losses, sac_optimisers, taken)
from runfiles import (CsvLog, UsageError, atomic_save, check_positive, check_seed, lock_run_dir,
                      finish_tracking, open_run, restore_state, run_cli, run_info, save_state,
                      tb_episode, tb_eval, tb_losses, tb_writer)

ROOT = Path(__file__).resolve().parent
Preset = Literal["paper", "small", "tiny"]

# ---------------------------------------------------------------- hyper-parameters
KL_BALANCE = 0.8  # KL balancing alpha on KL(sg(post) || prior) (RSSM table)
FREE_NATS = 0.0  # Dreamer-v2's Atari value; the table's 1.0 gave the prior no gradient
KL_SCALE = 0.1  # Dreamer-v2's Atari KL scale (the table's 1.0 goes with its free nats)
WM_LR, WM_GRAD_CLIP = 2e-4, 100.0  # Dreamer-v2's world-model Adam and clipping
DISC_LR, POLICY_LR, Q_LR = 3e-4, 3e-4, 3e-4  # the MuJoCo learner's rates
GAMMA, TAU = 0.99, 0.005  # discount of the shaping and of SAC; critic target smoothing
TARGET_ENTROPY_SCALE = 0.43  # x log|A|: the SpaceInvaders expert's entropy on its demos
NUM_PRIOR_SAMPLES = 8  # Monte-Carlo samples of z' ~ prior(h') for E[phi(s')]


# ---------------------------------------------------------------- Algorithm 1
def main(args: Args) -> None:
    args = resolve(args)
    run = Run(args, "meirl", args.sequence_length)
    n_actions, dev, B = run.n_actions, run.dev, args.batch_size
    target_entropy = TARGET_ENTROPY_SCALE * float(np.log(n_actions))
    # l. 3: the transition model (RSSM), D's R_theta and phi_theta, the policy
    wm, disc, sac = (net.to(dev) for net in networks(args, n_actions))
    wm_opt = torch.optim.Adam(wm.parameters(), lr=WM_LR, eps=1e-5)
    disc_opt = torch.optim.Adam(disc.parameters(), lr=DISC_LR)
    sac_opts = sac_optimisers(sac, POLICY_LR, Q_LR)
    run.start(dict(disc=disc, sac=sac, disc_opt=disc_opt, **sac_opts, wm=wm, wm_opt=wm_opt),
              lambda: Player(wm, sac, n_actions, dev))

    def f_of(p):
        return latent_f(disc, wm.rssm, p, n_actions)

    while run.step < args.total_timesteps:  # l. 4
        run.act()  # l. 5-6
        metrics = None
        if run.update_due():  # l. 7-9: before learning_starts, uniform actions fill the replay
            # l. 11: the RSSM by maximum likelihood on real agent and expert sequences
            agent_b, exp_b = run.sequences(args.sequence_length)
            wm_loss, metrics, h, z = world_model_step(wm, wm_opt, agent_b, exp_b, n_actions)
            # the pre-step states, detached: the adversarial losses never shape the model
            h, z = h.detach(), z.detach()
            pol = latent_transitions(h[:, :B], z[:, :B], agent_b)
            exp = latent_transitions(h[:, B:], z[:, B:], exp_b)
            # l. 14-15: D against the current pi's actions on replay states (Eq. "disc_loss")
            with torch.no_grad():
                probs, logp = sac.policy(pol["feat"])
                logpi_e = taken(sac.policy(exp["feat"])[1], exp["a"])
                neg = dict(pol, a=torch.distributions.Categorical(probs=probs).sample())
            d_loss = discriminator_step(disc_opt, f_of, exp, neg, logpi_e, taken(logp, neg["a"]))
            # l. 18: the reward f of the updated D; SAC adds the entropy term itself
            with torch.no_grad():
                reward = f_of(pol)
            # l. 19: one discrete-SAC step on the latent transitions
            metrics.update(sac_step(sac, sac_opts, pol["feat"], pol["a"], reward,
                                    pol["feat_next"], pol["done"], target_entropy),
                           wm_loss=wm_loss.item(), disc_loss=d_loss,
                           reward_mean=reward.mean().item())
        run.after_step(metrics)
    run.finish()


# ---------------------------------------------------------------- settings
# "paper": the RSSM table with Dreamer-v2's batch 16 x 50 and the Atari100k budget (100k agent
# steps, 400k frames); "small": the same budget on CPU networks; "tiny": for the tests
PRESETS = {
    "paper": dict(cnn_multiplier=48, dense_units=400, recurrent_size=600, hidden_size=600,
                  stochastic_size=32, discrete_size=32, mlp_layers=4, batch_size=16,
                  sequence_length=50, total_timesteps=100_000, learning_starts=5_000,
                  train_every=5, buffer_size=100_000, eval_every=10_000, eval_episodes=10,
                  checkpoint_every=10_000),
    "small": dict(cnn_multiplier=4, dense_units=128, recurrent_size=128, hidden_size=128,
                  stochastic_size=16, discrete_size=16, mlp_layers=2, batch_size=4,
                  sequence_length=16, total_timesteps=100_000, learning_starts=2_000,
                  train_every=16, buffer_size=100_000, eval_every=10_000, eval_episodes=10,
                  checkpoint_every=10_000),
    "tiny": dict(cnn_multiplier=2, dense_units=16, recurrent_size=16, hidden_size=16,
                 stochastic_size=4, discrete_size=4, mlp_layers=1, batch_size=2,
                 sequence_length=6, total_timesteps=48, learning_starts=16, train_every=8,
                 buffer_size=64, eval_every=48, eval_episodes=1, checkpoint_every=24),
}


@dataclasses.dataclass
class Args:
    game: Game = "SpaceInvaders"
    """Atari game, SpaceInvaders or BattleZone"""
    preset: Preset = "small"
    """paper | small | tiny: fills every size and budget field left unset below"""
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
    """torch CPU threads (0: every core)"""
    device: str = "cpu"
    """torch device (cuda for the paper preset on a GPU)"""
    track: bool = False
    """also log to Weights & Biases (pip install wandb; docs/logging.md)"""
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
    eval_max_steps: int = 27_000
    """cap on an evaluation episode (agent steps; ALE's own cap is 27k)"""


def resolve(args: Args) -> Args:
    """fill_and_check, then a UsageError where Algorithm 1's networks exceed the device's memory."""
    args = fill_and_check(args)
    check_network_memory(parameter_count(args), args.device, size_flags(args, SIZE_FIELDS))
    return args


def fill_and_check(args: Args) -> Args:
    """The preset's sizes in every field left unset; a UsageError for a meaningless value."""
    for name, kind in (("game", Game), ("preset", Preset)):
        if getattr(args, name) not in get_args(kind):  # reachable from Python only: tyro refuses
            raise UsageError(f"unknown --{name} {getattr(args, name)!r}; "
                             f"choose one of {', '.join(get_args(kind))}")
    unset = {k: v for k, v in PRESETS[args.preset].items() if getattr(args, k) is None}
    args = dataclasses.replace(args, **unset)
    check_seed(args.seed)
    if args.sequence_length < 2 or args.batch_size < 1 or args.num_expert_trajs < 1:
        raise UsageError("need --sequence-length >= 2, --batch-size >= 1, --num-expert-trajs >= 1")
    if not args.sequence_length <= args.learning_starts <= args.buffer_size:
        raise UsageError("need --sequence-length <= --learning-starts <= --buffer-size")
    check_positive(args, ("total_timesteps", "train_every", "eval_every", "checkpoint_every",
                          "eval_episodes", "eval_max_steps", "cnn_multiplier", "dense_units",
                          "recurrent_size", "hidden_size", "stochastic_size", "discrete_size"))
    check_threads(args.threads)
    if args.mlp_layers < 0:
        raise UsageError(f"--mlp-layers must be >= 0, got {args.mlp_layers}")
    check_device(args.device)
    # the replay, and its copy while a checkpoint is written or read
    check_memory(2 * SequenceBuffer.nbytes(args.buffer_size), f"--buffer-size {args.buffer_size}")
    return args


SIZE_FIELDS = ("cnn_multiplier", "dense_units", "recurrent_size", "hidden_size", "stochastic_size",
               "discrete_size", "mlp_layers")


def size_flags(args, fields) -> str:
    """The flags and values of `fields`, as a command line has them."""
    return " ".join(f"--{name.replace('_', '-')} {getattr(args, name)}" for name in fields)


def networks(args: Args, n_actions: int) -> tuple:
    """Algorithm 1's networks: the world model, D's R_theta and phi_theta, discrete SAC."""
    wm = WorldModel(n_actions, args)
    feat = wm.rssm.feature_dim
    return (wm, LatentShaping(feat, n_actions, args.dense_units, args.mlp_layers),
            DiscreteSAC(feat, n_actions, args.dense_units, args.mlp_layers))


def parameter_count(a: Args, n_actions: int = MAX_ACTIONS) -> int:
    """The parameters of networks(a, n_actions), from the sizes alone (nothing is allocated)."""
    feat = a.recurrent_size + a.stochastic_size * a.discrete_size
    return (WorldModel.parameter_count(n_actions, a)
            + LatentShaping.parameter_count(feat, n_actions, a.dense_units, a.mlp_layers)
            + DiscreteSAC.parameter_count(feat, n_actions, a.dense_units, a.mlp_layers))


# ---------------------------------------------------------------- l. 11: the world model
def kl_balanced_loss(post_logits, prior_logits, alpha: float = KL_BALANCE,
                     free_nats: float = FREE_NATS):
    """Dreamer-v2 KL balancing, alpha KL(sg(post)||prior) + (1-alpha) KL(post||sg(prior)), each
    term clipped from below at the free nats on its batch average (under them it passes no
    gradient). Returns (loss, mean KL)."""
    lhs = categorical_kl(post_logits.detach(), prior_logits).mean()
    rhs = categorical_kl(post_logits, prior_logits.detach()).mean()
    free = torch.tensor(free_nats, dtype=lhs.dtype, device=lhs.device)
    loss = alpha * torch.maximum(lhs, free) + (1 - alpha) * torch.maximum(rhs, free)
    return loss, lhs.detach()


def filter_sequences(wm: WorldModel, batch: dict, n_actions: int):
    """Encode and filter (T, B) real sequences: h, z, posterior and prior logits over T."""
    T, B = batch["obs"].shape[:2]
    embed = wm.encoder(batch["obs"].flatten(0, 1)).view(T, B, -1)
    actions = F.one_hot(batch["prev_action"], n_actions).float()
    return wm.rssm.observe(embed, actions, batch["is_first"])


def image_nll_of(decoder, feat, obs_u8):
    """Unit-Gaussian NLL of (T, B) uint8 frames x / 255 - 0.5 under the decoder's means at
    features feat, summed over pixels, averaged over frames (Dreamer-v2's image loss)."""
    T, B = obs_u8.shape[:2]
    recon = decoder(feat.flatten(0, 1)).view(T, B, 64, 64)
    return 0.5 * ((recon - (obs_u8.float() / 255.0 - 0.5)) ** 2).sum((-1, -2)).mean()


def world_model_loss(wm: WorldModel, batch: dict, n_actions: int, kl_loss=kl_balanced_loss,
                     kl_scale: float = KL_SCALE):
    """Dreamer-v2's loss on real sequences: image NLL + continue NLL + the scaled KL term.
    Returns (loss, metrics, h, z) with h, z the filtered posterior states (T, B, .)."""
    h, z, post, prior = filter_sequences(wm, batch, n_actions)
    feat = torch.cat([h, z], -1)
    image_nll = image_nll_of(wm.decoder, feat, batch["obs"])
    cont_logits = wm.continue_head(feat).squeeze(-1)
    cont_nll = F.binary_cross_entropy_with_logits(cont_logits, 1.0 - batch["is_terminal"].float())
    kl_term, kl = kl_loss(post, prior)
    loss = image_nll + cont_nll + kl_scale * kl_term
    return loss, dict(image_nll=image_nll.item(), cont_nll=cont_nll.item(), kl=kl.item()), h, z


def world_model_step(wm, opt, agent_b: dict, exp_b: dict, n_actions: int,
                     grad_clip: float = WM_GRAD_CLIP, **loss_kw):
    """One clipped Adam step on agent and expert sequences side by side (batch dim 1).
    Returns (loss, metrics, h, z) of the model before the step, as world_model_loss."""
    both = {k: torch.cat([agent_b[k], exp_b[k]], 1) for k in agent_b}
    loss, metrics, h, z = world_model_loss(wm, both, n_actions, **loss_kw)
    opt.zero_grad()
    loss.backward()
    sq = [p.grad.pow(2).sum() for p in wm.rssm.prior_net.parameters() if p.grad is not None]
    metrics["prior_grad_norm"] = float(torch.stack(sq).sum().sqrt()) if sq else 0.0
    nn.utils.clip_grad_norm_(wm.parameters(), grad_clip)
    opt.step()
    return loss, metrics, h, z


def latent_transitions(h, z, batch: dict) -> dict:
    """(T, B) filtered states -> flat transitions (t, t+1) inside an episode; the action of
    transition t is the one stored with row t+1 (Dreamer's layout)."""
    valid = ~batch["is_first"][1:]
    feat = torch.cat([h, z], -1)
    return dict(feat=feat[:-1][valid], h=h[:-1][valid], z=z[:-1][valid],
                feat_next=feat[1:][valid], a=batch["prev_action"][1:][valid],
                done=batch["is_terminal"][1:][valid].float())


# ---------------------------------------------------------------- l. 14-18: shaping and D
def shaped_reward_f(R_sa, phi_s, phi_next, done, gamma):
    """f = R(s,a) + gamma (1 - d) E[phi(s')] - phi(s) (paper Eq. "discriminator")."""
    return R_sa + gamma * (1.0 - done) * phi_next - phi_s


def airl_logit(f, log_pi):
    """logit of D = exp f / (exp f + pi(a|s)), which is also log D - log(1 - D)."""
    return f - log_pi


def discriminator_loss(logit_expert, logit_policy):
    """Cross-entropy of D (paper Eq. "disc_loss"): expert labelled 1, policy labelled 0."""
    return (F.binary_cross_entropy_with_logits(logit_expert, torch.ones_like(logit_expert))
            + F.binary_cross_entropy_with_logits(logit_policy, torch.zeros_like(logit_policy)))


class LatentShaping(nn.Module):
    """R_theta(s, a) (one output per action) and phi_theta(s) on latent features s = (h, z)."""

    def __init__(self, feat: int, n_actions: int, width: int, layers: int):
        super().__init__()
        self.R = mlp(feat, n_actions, width, layers)
        self.phi = mlp(feat, 1, width, layers)

    @staticmethod
    def parameter_count(feat: int, n_actions: int, width: int, layers: int) -> int:
        """The parameters of LatentShaping(...): R with one output per action, phi with one."""
        return sum(mlp_parameters(feat, out, width, layers) for out in (n_actions, 1))


@torch.no_grad()
def prior_next_features(rssm: RSSM, h, z, a_onehot, k: int):
    """K samples of s' = (h', z'), h' = GRU(h, z, a), z' ~ prior(h'): shape (K, N, feat)."""
    h_next = rssm.recurrent_step(h, z, a_onehot)
    idx = torch.distributions.Categorical(logits=rssm.prior_logits(h_next)).sample((k,))
    z_next = F.one_hot(idx, rssm.discrete).float().flatten(2)
    return torch.cat([h_next.expand(k, *h_next.shape), z_next], -1)


def latent_f(shaping: LatentShaping, rssm: RSSM, p: dict, n_actions: int, gamma: float = GAMMA,
             k: int = NUM_PRIOR_SAMPLES):
    """f on latent transitions p, E_RSSM[phi(s')] a Monte-Carlo mean over the prior."""
    onehot = F.one_hot(p["a"], n_actions).float()
    R_sa = taken(shaping.R(p["feat"]), p["a"])
    phi_s = shaping.phi(p["feat"]).squeeze(-1)
    phi_next = shaping.phi(prior_next_features(rssm, p["h"], p["z"], onehot, k)).squeeze(-1)
    return shaped_reward_f(R_sa, phi_s, phi_next.mean(0), p["done"], gamma)


def discriminator_step(opt, f_of, expert: dict, negatives: dict, logpi_expert, logpi_negatives):
    """One Adam step of D on Eq. "disc_loss"; returns the loss."""
    loss = discriminator_loss(airl_logit(f_of(expert), logpi_expert),
                              airl_logit(f_of(negatives), logpi_negatives))
    opt.zero_grad()
    loss.backward()
    opt.step()
    return loss.item()


# ---------------------------------------------------------------- l. 19: discrete SAC
def sac_step(sac, opts: dict, s, actions, reward, s_next, done, target_entropy,
             gamma: float = GAMMA, tau: float = TAU) -> dict:
    """One step of the critics, the actor and the temperature, then the soft target update."""
    losses = sac_losses(sac, s, actions, reward, s_next, done, target_entropy, gamma)
    for loss, name in zip(losses, ("q_opt", "actor_opt", "alpha_opt")):
        opts[name].zero_grad()
        loss.backward()
        opts[name].step()
    sac.soft_update(tau)
    q_loss, actor_loss, _, entropy = losses
    return dict(q_loss=q_loss.item(), actor_loss=actor_loss.item(), entropy=entropy.item(),
                alpha=sac.log_alpha.exp().item())


# ---------------------------------------------------------------- the run folder
class Run:
    """One run: its folder checked (runfiles.open_run) before any work, the envs, replay and
    demonstrations, the logs, the checkpoint and the learning-phase timing."""

    def __init__(self, args, method: str, window: int):
        set_threads(args.threads)
        self.args, self.method, self.dev = args, method, torch.device(args.device)
        name = f"{args.game}__{method}__{args.preset}__seed{args.seed}"
        run_dir = args.run_dir or str(ROOT / "runs" / "meirl_atari" / name)
        self.dir, self.ckpt_path, self.ck = open_run(dataclasses.replace(args, run_dir=run_dir),
                                                     RESUME_IGNORES, GROW_NOTE)
        if self.ck is not None and self.ck.get("obs_pipeline") != OBS_PIPELINE:
            raise UsageError(f"{self.ckpt_path} was trained through another observation "
                             "pipeline; start a new --run-dir")
        random.seed(args.seed)
        np.random.seed(args.seed)
        torch.manual_seed(args.seed)
        self.rng = np.random.default_rng(args.seed)
        self.env, self.eval_env = make_env(args.game, args.seed), make_env(args.game, args.seed)
        self.n_actions = int(self.env.action_space.n)
        files = demo_files(demo_dir_of(args.demo_dir, args.game), args.num_expert_trajs)
        self.demo_games = read_demos(files, args.game, self.n_actions)
        self.demos = demo_buffer(self.demo_games)
        if self.demos.size < window:
            raise UsageError(f"demonstrations hold {self.demos.size} steps, fewer than one "
                             f"training window ({window})")
        self.dir.mkdir(parents=True, exist_ok=True)
        lock_run_dir(self.dir)  # open_run holds it already on --resume
        self.buffer = SequenceBuffer(args.buffer_size)
        self.step, self.episodes, self.elapsed_before = 0, 0, 0.0

    def sequences(self, length: int) -> tuple[dict, dict]:
        """A batch of agent and one of expert sequences, (T, B) tensors on the device."""
        return tuple({k: torch.as_tensor(v, device=self.dev) for k, v in
                      buf.sample_sequences(self.args.batch_size, length, self.rng).items()}
                     for buf in (self.buffer, self.demos))

    def start(self, modules: dict, make_player) -> None:
        """Restore the checkpoint into modules, the replay and the game under way when resuming
        (or record a new run's arguments and reset the env), open the logs."""
        a, ck, resumed = self.args, self.ck, self.ck is not None
        self.modules, self.make_player, self.player = modules, make_player, make_player()
        if resumed:
            try:
                restore_state(ck, modules, dict(buffer=self.buffer, player=self.player), self.rng)
                restore_env(self.env, ck["env"])
                (self.frame, self.ep_ret, self.ep_len, self.last_ret, self.last_len,
                 self.metrics) = ck["live"]
            except (KeyError, RuntimeError, ValueError, TypeError) as e:
                raise UsageError(f"{self.ckpt_path} does not fit this run "
                                 f"({type(e).__name__}); start a new --run-dir") from None
            self.step, self.episodes, self.elapsed_before = (ck["global_step"], ck["episodes"],
                                                             ck["elapsed"])
            print(f"resumed {self.dir} at step {self.step}")
            with open(self.dir / "resumes.jsonl", "a") as fh:
                fh.write(json.dumps(dict(global_step=self.step, total_timesteps=a.total_timesteps,
                                         argv=sys.argv[1:])) + "\n")
        else:
            (self.dir / "args.json").write_text(json.dumps(dataclasses.asdict(a), indent=2) + "\n")
            info = run_info(float(np.mean([g.score for g in self.demo_games])))
            (self.dir / "run_info.json").write_text(json.dumps(info, indent=2) + "\n")
        # rows after the checkpoint's step are cut from the logs: the resumed run writes them again
        self.writer = tb_writer(self.dir, self.step, resumed,
                                dataclasses.replace(a, run_dir=str(self.dir)))
        self.eval_log = CsvLog(self.dir / "eval.csv", EVAL_COLUMNS, self.step, resumed)
        self.progress_log = CsvLog(self.dir / "progress.csv", PROGRESS_COLUMNS, self.step, resumed)
        self.t0, self.step0 = time.time(), self.step
        self.learn_t0 = self.learn_cpu0 = self.learn_step0 = None
        self.eval_s = self.eval_cpu = 0.0
        if not resumed:
            self.new_episode()
            self.ep_ret, self.ep_len, self.last_ret, self.last_len, self.metrics = (
                0.0, 0, float("nan"), "", {})

    def new_episode(self) -> None:
        frame, _ = self.env.reset(seed=self.args.seed + 7919 * self.episodes)
        self.frame = preprocess(frame)
        self.player.reset(self.frame)
        self.buffer.add(self.frame, 0, True, False)

    def act(self) -> None:
        """Alg. 1 l. 5-6: one agent step into the replay, uniform before learning starts."""
        explore = self.rng if self.step < self.args.learning_starts else None
        action = self.player.act(self.frame, explore)
        frame, r, term, trunc, _ = self.env.step(action)
        self.frame = preprocess(frame)
        self.ep_ret, self.ep_len, self.step = self.ep_ret + r, self.ep_len + 1, self.step + 1
        self.buffer.add(self.frame, action, False, term)
        if term or trunc:
            self.episodes += 1
            self.last_ret, self.last_len = self.ep_ret, self.ep_len
            tb_episode(self.writer, self.step, self.ep_ret, self.ep_len)
            self.new_episode()
            self.ep_ret, self.ep_len = 0.0, 0

    def update_due(self) -> bool:
        a = self.args
        return self.step >= a.learning_starts and self.step % a.train_every == 0

    def after_step(self, metrics: dict | None) -> None:
        """Time the learning phase from the first update; log, evaluate, checkpoint on time."""
        a, step, last = self.args, self.step, self.step == self.args.total_timesteps
        if metrics is not None:
            self.metrics = metrics
            if self.learn_t0 is None:  # k steps after the first update hold k/train_every more
                self.learn_t0, self.learn_cpu0, self.learn_step0 = (time.time(),
                                                                    time.process_time(), step)
        if step % 100 == 0 or last:
            self.log_progress()
        if step % a.eval_every == 0 or last:
            self.evaluation()
        if step % a.checkpoint_every == 0 or last:
            self.checkpoint()

    def wall(self) -> float:
        return round(self.elapsed_before + time.time() - self.t0, 1)

    def log_progress(self) -> None:
        a, m, step = self.args, self.metrics, self.step
        sps = (step - self.step0) / max(time.time() - self.t0, 1e-9)
        tb_losses(self.writer, step, m, sps)
        self.progress_log.write(dict(m, global_step=step, wall_s=self.wall(), sps=round(sps, 2),
                                     episode_return=self.last_ret, episode_length=self.last_len))
        if step % 1000 == 0 or step == a.total_timesteps:
            eta = eta_text(step, a.total_timesteps, self.learn_step0, self.learn_t0)
            print(f"step {step}/{a.total_timesteps} SPS {sps:.1f} {eta} last_return "
                  f"{self.last_ret:.1f} " + " ".join(f"{k} {v:.3g}" for k, v in m.items()),
                  flush=True)

    def evaluation(self) -> None:
        """The sampled and the greedy policy on the same fresh sticky-action episodes."""
        a, step = self.args, self.step
        t0, c0, player = time.time(), time.process_time(), self.make_player()
        row = dict(global_step=step, frames=4 * step)
        for greedy, name in ((False, "sampled"), (True, "greedy")):
            rets, lens = evaluate(player, self.eval_env, a.seed + 100_000 + step,
                                  a.eval_episodes, a.eval_max_steps, greedy)
            pre = "greedy_" if greedy else ""
            row.update({pre + "return_mean": float(np.mean(rets)),
                        pre + "return_std": float(np.std(rets)),
                        pre + "returns": " ".join(f"{x:g}" for x in rets),
                        pre + "length_mean": float(np.mean(lens)),
                        pre + "lengths": " ".join(map(str, lens))})
            print(f"eval step {step} {name}: return {np.mean(rets):.1f} +- {np.std(rets):.1f}, "
                  f"length {np.mean(lens):.0f}", flush=True)
        row["wall_s"] = self.wall()
        self.eval_log.write(row)
        tb_eval(self.writer, eval_scalars(row))
        if self.learn_t0 is not None:
            self.eval_s += time.time() - t0
            self.eval_cpu += time.process_time() - c0

    def checkpoint(self) -> None:
        """Everything the run goes on from, the game under way included; the TensorBoard events
        so far are flushed first (a resume purges the later ones)."""
        self.writer.flush()
        live = (self.frame, self.ep_ret, self.ep_len, self.last_ret, self.last_len, self.metrics)
        atomic_save(save_state(self.modules, dict(buffer=self.buffer, player=self.player),
                               self.rng, self.args, global_step=self.step, episodes=self.episodes,
                               elapsed=self.elapsed_before + time.time() - self.t0, live=live,
                               env=env_state(self.env), obs_pipeline=OBS_PIPELINE), self.ckpt_path)

    def finish(self) -> None:
        """summary.json: agent steps per wall and per CPU second while learning, evaluation
        excluded (the wall rate depends on the machine's load, the CPU rate on one core)."""
        a = self.args
        n = self.step - self.learn_step0 if self.learn_t0 is not None else 0
        wall = time.time() - self.learn_t0 - self.eval_s if n else 0.0
        cpu = time.process_time() - self.learn_cpu0 - self.eval_cpu if n else 0.0
        summary = dict(global_step=self.step, frames=4 * self.step,
                       wall_s=round(time.time() - self.t0, 1), learning_steps=n,
                       learning_updates=n // a.train_every,
                       learning_sps_wall=n / max(wall, 1e-9) if n else None,
                       learning_sps_cpu=n / max(cpu, 1e-9) if n else None,
                       threads=torch.get_num_threads(), device=a.device, preset=a.preset,
                       method=self.method)
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        print(done_line(summary))
        for log in (self.writer, self.eval_log, self.progress_log, self.env, self.eval_env):
            log.close()
        finish_tracking()


def cli(argv: list[str] | None = None) -> int:
    """Entry point: bad input -> one line on stderr and exit status 2."""
    return run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
