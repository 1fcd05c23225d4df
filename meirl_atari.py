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

Choices where the paper is silent (docs/meirl_atari.md): free nats 0 and KL scale 0.1 (Dreamer-v2's
Atari setting; the table's 1.0 starves the prior of gradient); one update of each part every
--train-every agent steps; no synthetic rollouts feed the policy, the model enters through
E_prior[phi] only; the discriminator's policy side takes actions from the current pi.
The baselines and ablations are variants/atari_variants.py.
"""

from __future__ import annotations

import csv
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

from atari_env import (OBS_PIPELINE, Demo, Game, demo_dir_of, demo_files, make_env, preprocess,
                       read_demos)
from runfiles import (UsageError, atomic_save, check_resume_args, check_seed, check_writable_dir,
                      flag_names, load_checkpoint, previous_path, remove_stale_tmp, run_cli,
                      run_info, truncate_csv)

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
    """torch CPU threads"""
    device: str = "cpu"
    """torch device (cuda for the paper preset on a GPU)"""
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
    for name in ("total_timesteps", "train_every", "eval_every", "checkpoint_every",
                 "eval_episodes", "eval_max_steps", "threads"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    return args


# ---------------------------------------------------------------- replay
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

    def order(self, idx: np.ndarray) -> np.ndarray:
        """Logical index (0 = oldest row) -> physical row."""
        start = self.pos if self.size == self.capacity else 0
        return (start + idx) % self.capacity

    def sample_sequences(self, batch: int, length: int, rng: np.random.Generator) -> dict:
        """(T, B) arrays of `length` consecutive rows; episode starts inside are marked."""
        starts = rng.integers(0, self.size - length + 1, size=batch)
        rows = self.order(starts[None, :] + np.arange(length)[:, None])
        out = dict(obs=self.obs[rows], prev_action=self.prev_action[rows],
                   is_first=self.is_first[rows].copy(), is_terminal=self.is_terminal[rows])
        out["is_first"][0] = True  # no context before a sequence: start from the initial state
        return out

    def state(self) -> dict:
        n = self.size
        return dict(obs=self.obs[:n], prev_action=self.prev_action[:n], is_first=self.is_first[:n],
                    is_terminal=self.is_terminal[:n], pos=self.pos, size=n)

    def load(self, s: dict) -> None:
        n = s["size"]
        self.obs[:n], self.prev_action[:n] = s["obs"], s["prev_action"]
        self.is_first[:n], self.is_terminal[:n] = s["is_first"], s["is_terminal"]
        self.pos, self.size = s["pos"], n


def demo_buffer(trajs: list[Demo]) -> SequenceBuffer:
    """Whole demonstrations one after another: frame t with the action before it."""
    buf = SequenceBuffer(sum(len(t.frames) for t in trajs))
    for frames, actions, terminated, _ in trajs:
        T = len(actions)
        for t in range(T + 1):
            buf.add(frames[t], actions[t - 1] if t > 0 else 0, t == 0, terminated and t == T)
    return buf


def load_demos(demo_dir: Path, game: str, n_actions: int, num: int) -> SequenceBuffer:
    """The first `num` expert files of demo_dir in one SequenceBuffer (checked as read_demos)."""
    return demo_buffer(read_demos(demo_files(demo_dir, num), game, n_actions))


# ---------------------------------------------------------------- the RSSM (Dreamer-v2)
def mlp(inp: int, out: int, width: int, layers: int) -> nn.Sequential:
    mods, d = [], inp
    for _ in range(layers):
        mods += [nn.Linear(d, width), nn.ELU()]
        d = width
    return nn.Sequential(*mods, nn.Linear(d, out))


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


class LayerNormGRUCell(nn.Module):
    """Dreamer-v2 GRU: one linear map of [x, h], LayerNorm, the update gate biased by -1 so
    that the state is kept by default early in training."""

    def __init__(self, inp: int, hidden: int, update_bias: float = -1.0):
        super().__init__()
        self.linear = nn.Linear(inp + hidden, 3 * hidden, bias=False)
        self.norm = nn.LayerNorm(3 * hidden)
        self.update_bias = update_bias

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        reset, cand, update = self.norm(self.linear(torch.cat([x, h], -1))).chunk(3, -1)
        cand = torch.tanh(torch.sigmoid(reset) * cand)
        update = torch.sigmoid(update + self.update_bias)
        return update * cand + (1 - update) * h


class RSSM(nn.Module):
    """h_t = GRU(h_{t-1}, [z_{t-1}, a_{t-1}]), prior p(z_t | h_t), posterior q(z_t | h_t, e_t).
    is_first resets h, z and the action to zero inside a sequence."""

    def __init__(self, n_actions, embed_dim, stoch, discrete, recurrent, dense, hidden):
        super().__init__()
        self.n_actions, self.stoch, self.discrete = n_actions, stoch, discrete
        self.recurrent, latent = recurrent, stoch * discrete
        self.inp = nn.Sequential(nn.Linear(latent + n_actions, dense), nn.ELU())
        self.gru = LayerNormGRUCell(dense, recurrent)
        self.prior_net = nn.Sequential(nn.Linear(recurrent, hidden), nn.ELU(),
                                       nn.Linear(hidden, latent))
        self.post_net = nn.Sequential(nn.Linear(recurrent + embed_dim, hidden), nn.ELU(),
                                      nn.Linear(hidden, latent))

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
        h = self.recurrent_step(h * keep, z * keep, a_onehot * keep)
        prior = self.prior_logits(h)
        post = self.post_net(torch.cat([h, embed], -1)).view(-1, self.stoch, self.discrete)
        return h, straight_through_sample(post).flatten(1), post, prior

    def observe(self, embeds, actions_onehot, is_first):
        """Filter a (T, B) sequence; h, z, posterior and prior logits stacked over T."""
        h, z = self.initial(embeds.shape[1], embeds.device)
        out = []
        for t in range(embeds.shape[0]):
            h, z, post, prior = self.observe_step(h, z, actions_onehot[t], embeds[t], is_first[t])
            out.append((h, z, post, prior))
        return tuple(torch.stack(x) for x in zip(*out))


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
            nn.ConvTranspose2d(2 * m, m, 6, 2), nn.ELU(), nn.ConvTranspose2d(m, 1, 6, 2))

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.net(self.fc(feat).view(-1, 32 * self.m, 1, 1))[:, 0]


class WorldModel(nn.Module):
    def __init__(self, n_actions: int, a: Args):
        super().__init__()
        self.encoder = Encoder(a.cnn_multiplier)
        self.rssm = RSSM(n_actions, self.encoder.out_dim, a.stochastic_size, a.discrete_size,
                         a.recurrent_size, a.dense_units, a.hidden_size)
        self.decoder = Decoder(self.rssm.feature_dim, a.cnn_multiplier)
        self.continue_head = mlp(self.rssm.feature_dim, 1, a.dense_units, a.mlp_layers)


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


# ---------------------------------------------------------------- shaping and discriminator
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


def taken(values, actions):
    """values (N, |A|) at the actions (N,)."""
    return values.gather(-1, actions[:, None]).squeeze(-1)


def discriminator_step(opt, f_of, expert: dict, negatives: dict, logpi_expert, logpi_negatives):
    """One Adam step of D on Eq. "disc_loss"; returns the loss."""
    loss = discriminator_loss(airl_logit(f_of(expert), logpi_expert),
                              airl_logit(f_of(negatives), logpi_negatives))
    opt.zero_grad()
    loss.backward()
    opt.step()
    return loss.item()


# ---------------------------------------------------------------- discrete SAC
class DiscreteSAC(nn.Module):
    """Categorical actor and twin critics over |A| actions, on latent features."""

    def __init__(self, feat_dim: int, n_actions: int, width: int, layers: int):
        super().__init__()
        self.actor = mlp(feat_dim, n_actions, width, layers)
        self.q1, self.q2 = (mlp(feat_dim, n_actions, width, layers) for _ in range(2))
        self.q1_t, self.q2_t = (mlp(feat_dim, n_actions, width, layers) for _ in range(2))
        self.q1_t.load_state_dict(self.q1.state_dict())
        self.q2_t.load_state_dict(self.q2.state_dict())
        self.log_alpha = nn.Parameter(torch.zeros(()))

    def policy(self, x):
        """(probs, log_probs) of the categorical actor."""
        logits = self.actor(x)
        return logits.softmax(-1), logits.log_softmax(-1)

    def q(self, x):
        return self.q1(x), self.q2(x)

    def q_target(self, x):
        return torch.min(self.q1_t(x), self.q2_t(x))

    def temperature(self):
        return self.log_alpha.exp().detach()

    def critic_params(self):
        return [*self.q1.parameters(), *self.q2.parameters()]

    def actor_params(self):
        return list(self.actor.parameters())

    def target_pairs(self):
        return ((self.q1, self.q1_t), (self.q2, self.q2_t))

    def soft_update(self, tau: float):
        for net, tgt in self.target_pairs():
            for p, pt in zip(net.parameters(), tgt.parameters()):
                pt.data.mul_(1 - tau).add_(tau * p.data)


def sac_optimisers(sac: DiscreteSAC, policy_lr: float = POLICY_LR, q_lr: float = Q_LR) -> dict:
    return dict(q_opt=torch.optim.Adam(sac.critic_params(), lr=q_lr),
                actor_opt=torch.optim.Adam(sac.actor_params(), lr=policy_lr),
                alpha_opt=torch.optim.Adam([sac.log_alpha], lr=q_lr))


def sac_losses(sac: DiscreteSAC, s, actions, reward, s_next, done, target_entropy,
               gamma: float = GAMMA):
    """Discrete SAC (Christodoulou 2019): the expectations over actions are exact sums."""
    alpha = sac.temperature()
    with torch.no_grad():
        p_next, logp_next = sac.policy(s_next)
        v_next = (p_next * (sac.q_target(s_next) - alpha * logp_next)).sum(-1)
        target = reward + gamma * (1.0 - done) * v_next
    q1, q2 = sac.q(s)
    q_loss = F.mse_loss(taken(q1, actions), target) + F.mse_loss(taken(q2, actions), target)
    p, logp = sac.policy(s)
    actor_loss = (p * (alpha * logp - torch.min(q1, q2).detach())).sum(-1).mean()
    entropy = -(p.detach() * logp.detach()).sum(-1)
    alpha_loss = (sac.log_alpha * (entropy - target_entropy)).mean()
    return q_loss, actor_loss, alpha_loss, entropy.mean()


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


# ---------------------------------------------------------------- acting and evaluation
class Player:
    """Plays one env with the current policy, filtering the RSSM posterior online."""

    def __init__(self, wm, sac, n_actions: int, device):
        self.wm, self.sac, self.n_actions, self.device = wm, sac, n_actions, device

    def reset(self, frame):
        self.prev_action, self.first = 0, True
        self.h, self.z = self.wm.rssm.initial(1, self.device)

    @torch.no_grad()
    def observe(self, frame) -> torch.Tensor:
        """Advance the online state by one frame; returns the policy's input (1, .)."""
        embed = self.wm.encoder(torch.as_tensor(frame, device=self.device)[None])
        a = F.one_hot(torch.tensor([self.prev_action], device=self.device), self.n_actions)
        first = torch.tensor([self.first], device=self.device)
        self.h, self.z, _, _ = self.wm.rssm.observe_step(self.h, self.z, a.float(), embed, first)
        self.first = False
        return torch.cat([self.h, self.z], -1)

    @torch.no_grad()
    def act(self, frame, rng: np.random.Generator | None = None, greedy: bool = False) -> int:
        x = self.observe(frame)
        if rng is not None:  # uniform exploration before learning starts (state still tracked)
            action = int(rng.integers(self.n_actions))
        else:
            probs = self.sac.policy(x)[0][0]
            action = int(probs.argmax()) if greedy else int(torch.multinomial(probs, 1))
        self.prev_action = action
        return action


def evaluate(player, env, seed: int, episodes: int, max_steps: int,
             greedy: bool = False) -> tuple[list[float], list[int]]:
    """Scores and lengths of the sampled or greedy policy on episodes reset with seeds seed,
    seed + 1, ... (a seeded reset fixes the sticky-action draws too)."""
    returns, lengths = [], []
    for ep in range(episodes):
        f = preprocess(env.reset(seed=seed + ep)[0])
        player.reset(f)
        ret, done, t = 0.0, False, 0
        while not done and t < max_steps:
            frame, r, term, trunc, _ = env.step(player.act(f, greedy=greedy))
            f, ret, done, t = preprocess(frame), ret + r, term or trunc, t + 1
        returns.append(ret)
        lengths.append(t)
    return returns, lengths


# ---------------------------------------------------------------- the run folder
EVAL_COLUMNS = ["global_step", "frames", "wall_s", "return_mean", "return_std", "returns",
                "length_mean", "lengths", "greedy_return_mean", "greedy_return_std",
                "greedy_returns", "greedy_lengths"]
PROGRESS_COLUMNS = ["global_step", "wall_s", "sps", "episode_return", "disc_loss", "q_loss",
                    "actor_loss", "entropy", "alpha", "reward_mean", "wm_loss", "kl",
                    "episode_length", "prior_grad_norm"]
# fields a resumed run may change: they do not alter what the run computes up to its budget
RESUME_IGNORES = ("resume", "run_dir", "threads", "checkpoint_every")


def read_run_checkpoint(path: Path, device) -> dict:
    """runfiles.load_checkpoint plus the check that it is a checkpoint of this learner."""
    ck = load_checkpoint(path, map_location=device)
    if not isinstance(ck, dict) or any(k not in ck for k in ("args", "global_step", "buffer")):
        raise UsageError(f"{path} is not a meirl_atari.py checkpoint")
    return ck


def open_log(path: Path, columns: list[str]):
    """Append-mode CSV writer; the header is written when the file is new."""
    new = not path.exists()
    fh = open(path, "a", newline="")
    if new:
        csv.writer(fh).writerow(columns)
    return fh, csv.writer(fh)


def eta_text(step: int, total: int, learn_step0, learn_t0, now: float | None = None) -> str:
    """The time left at the wall-clock rate since the first update; none before it."""
    if learn_step0 is None or step <= learn_step0:
        return "ETA after the first update"
    rate = (step - learn_step0) / max((time.time() if now is None else now) - learn_t0, 1e-9)
    return f"ETA {(total - step) / rate / 60:.0f} min"


def done_line(summary: dict) -> str:
    """The last line of a run: its steps and the learning-phase speed of summary.json."""
    if not summary["learning_steps"]:
        return f"done: {summary['global_step']} steps, no learning steps timed"
    return (f"done: {summary['global_step']} steps, learning-phase SPS "
            f"{summary['learning_sps_wall']:.3g} (wall), "
            f"{summary['learning_sps_cpu']:.3g} (per CPU second)")


class Run:
    """One run: its folder checked before any work, the envs, replay and demonstrations, the
    checkpoint, the logs and the learning-phase timing."""

    def __init__(self, args, method: str, window: int):
        torch.set_num_threads(args.threads)
        self.args, self.method, self.dev = args, method, torch.device(args.device)
        name = f"{args.game}__{method}__{args.preset}__seed{args.seed}"
        self.dir = Path(args.run_dir or ROOT / "runs" / "meirl_atari" / name)
        self.ckpt_path = self.dir / "checkpoint.pt"
        check_writable_dir(self.dir)
        if args.resume and not (self.ckpt_path.exists() or previous_path(self.ckpt_path).exists()):
            raise UsageError(f"--resume given but {self.ckpt_path} does not exist")
        if not args.resume and self.dir.exists() and any(self.dir.iterdir()):
            raise UsageError(f"{self.dir} is not empty; pass --resume or choose another --run-dir")
        self.ck = None
        if args.resume:
            remove_stale_tmp(self.dir)
            self.ck = read_run_checkpoint(self.ckpt_path, self.dev)
            self.check_resume()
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
        self.buffer = SequenceBuffer(args.buffer_size)
        self.step, self.episodes, self.elapsed_before = 0, 0, 0.0

    def check_resume(self) -> None:
        if self.ck.get("obs_pipeline") != OBS_PIPELINE:
            raise UsageError(f"{self.ckpt_path} was trained through another observation "
                             "pipeline; start a new --run-dir")
        defaults = {f.name: f.default for f in dataclasses.fields(self.args)}
        changed, _ = check_resume_args(self.ck["args"], dataclasses.asdict(self.args),
                                       ignore=RESUME_IGNORES, defaults=defaults)
        if changed:
            raise UsageError(f"--resume with different {flag_names(changed)} than "
                             f"{self.ckpt_path} was written with; only a longer "
                             "--total-timesteps may differ")

    def sequences(self, length: int) -> tuple[dict, dict]:
        """A batch of agent and one of expert sequences, (T, B) tensors on the device."""
        def on_dev(batch):
            return {k: torch.as_tensor(v, device=self.dev) for k, v in batch.items()}
        b = self.args.batch_size
        return (on_dev(self.buffer.sample_sequences(b, length, self.rng)),
                on_dev(self.demos.sample_sequences(b, length, self.rng)))

    def start(self, modules: dict, make_player) -> None:
        """Restore the checkpoint into modules when resuming, open the logs, reset the env."""
        from torch.utils.tensorboard import SummaryWriter

        a, ck = self.args, self.ck
        self.modules, self.make_player = modules, make_player
        if ck is not None:
            try:
                for k, m in modules.items():
                    m.load_state_dict(ck[k])
            except (KeyError, RuntimeError, ValueError) as e:
                raise UsageError(f"{self.ckpt_path} does not fit this run "
                                 f"({type(e).__name__}); start a new --run-dir") from None
            self.buffer.load(ck["buffer"])
            self.step, self.episodes, self.elapsed_before = (ck["global_step"], ck["episodes"],
                                                             ck["elapsed"])
            random.setstate(ck["py_rng"])
            np.random.set_state(ck["np_rng"])
            torch.set_rng_state(ck["torch_rng"])
            self.rng = ck["rng"]
            print(f"resumed {self.dir} at step {self.step}")
            if a.total_timesteps != ck["args"]["total_timesteps"]:
                print(f"resume: budget extended from {ck['args']['total_timesteps']} to "
                      f"{a.total_timesteps} agent steps (args.json keeps the original; "
                      "resumes.jsonl records this)")
            with open(self.dir / "resumes.jsonl", "a") as fh:
                fh.write(json.dumps(dict(global_step=self.step, total_timesteps=a.total_timesteps,
                                         argv=sys.argv[1:])) + "\n")
            for name in ("eval.csv", "progress.csv"):  # rows after the checkpoint come again
                truncate_csv(self.dir / name, self.step)
        else:
            (self.dir / "args.json").write_text(json.dumps(dataclasses.asdict(a), indent=2) + "\n")
            info = run_info(float(np.mean([g.score for g in self.demo_games])))
            (self.dir / "run_info.json").write_text(json.dumps(info, indent=2) + "\n")
        self.writer = SummaryWriter(str(self.dir / "tb"),
                                    purge_step=self.step if ck is not None else None)
        self.eval_log = open_log(self.dir / "eval.csv", EVAL_COLUMNS)
        self.progress_log = open_log(self.dir / "progress.csv", PROGRESS_COLUMNS)
        self.t0, self.step0, self.metrics = time.time(), self.step, {}
        self.learn_t0 = self.learn_cpu0 = self.learn_step0 = None
        self.eval_s = self.eval_cpu = 0.0
        self.player = make_player()
        self.new_episode()
        self.ep_ret, self.ep_len, self.last_ret, self.last_len = 0.0, 0, float("nan"), ""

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
            self.writer.add_scalar("charts/episodic_return", self.ep_ret, self.step)
            self.writer.add_scalar("charts/episodic_length", self.ep_len, self.step)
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

    def log_progress(self) -> None:
        a, m, step = self.args, self.metrics, self.step
        sps = (step - self.step0) / max(time.time() - self.t0, 1e-9)
        self.writer.add_scalar("charts/SPS", sps, step)
        for k, v in m.items():
            self.writer.add_scalar(f"losses/{k}", v, step)
        wall = round(self.elapsed_before + time.time() - self.t0, 1)
        self.progress_log[1].writerow([step, wall, round(sps, 2), self.last_ret]
                                      + [m.get(k, "") for k in PROGRESS_COLUMNS[4:12]]
                                      + [self.last_len, m.get("prior_grad_norm", "")])
        self.progress_log[0].flush()
        if step % 1000 == 0 or step == a.total_timesteps:
            eta = eta_text(step, a.total_timesteps, self.learn_step0, self.learn_t0)
            print(f"step {step}/{a.total_timesteps} SPS {sps:.1f} {eta} last_return "
                  f"{self.last_ret:.1f} " + " ".join(f"{k} {v:.3g}" for k, v in m.items()),
                  flush=True)

    def evaluation(self) -> None:
        """The sampled and the greedy policy on the same fresh sticky-action episodes."""
        a, step = self.args, self.step
        t0, c0, player, row = time.time(), time.process_time(), self.make_player(), []
        for greedy in (False, True):
            rets, lens = evaluate(player, self.eval_env, a.seed + 100_000 + step,
                                  a.eval_episodes, a.eval_max_steps, greedy)
            row += [float(np.mean(rets)), float(np.std(rets)), " ".join(f"{x:g}" for x in rets)]
            row += ([] if greedy else [float(np.mean(lens))]) + [" ".join(map(str, lens))]
            name = "greedy" if greedy else "sampled"
            self.writer.add_scalar(f"eval/return_{name}", float(np.mean(rets)), step)
            self.writer.add_scalar(f"eval/length_{name}", float(np.mean(lens)), step)
            print(f"eval step {step} {name}: return {np.mean(rets):.1f} +- {np.std(rets):.1f}, "
                  f"length {np.mean(lens):.0f}", flush=True)
        wall = round(self.elapsed_before + time.time() - self.t0, 1)
        self.eval_log[1].writerow([step, 4 * step, wall, *row])
        self.eval_log[0].flush()
        if self.learn_t0 is not None:
            self.eval_s += time.time() - t0
            self.eval_cpu += time.process_time() - c0

    def checkpoint(self) -> None:
        elapsed = self.elapsed_before + time.time() - self.t0
        atomic_save(dict({k: m.state_dict() for k, m in self.modules.items()},
                         buffer=self.buffer.state(), global_step=self.step,
                         episodes=self.episodes, elapsed=elapsed, py_rng=random.getstate(),
                         np_rng=np.random.get_state(), torch_rng=torch.get_rng_state(),
                         rng=self.rng, args=dataclasses.asdict(self.args),
                         obs_pipeline=OBS_PIPELINE), self.ckpt_path)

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
                       threads=a.threads, device=a.device, preset=a.preset, method=self.method)
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        print(done_line(summary))
        self.writer.close()
        self.eval_log[0].close()
        self.progress_log[0].close()
        self.env.close()
        self.eval_env.close()


# ---------------------------------------------------------------- Algorithm 1
def main(args: Args) -> None:
    args = resolve(args)
    run = Run(args, "meirl", args.sequence_length)
    n_actions, dev, B = run.n_actions, run.dev, args.batch_size
    target_entropy = TARGET_ENTROPY_SCALE * float(np.log(n_actions))
    # l. 3: the transition model (RSSM), D's R_theta and phi_theta, the policy
    wm = WorldModel(n_actions, args).to(dev)
    feat = wm.rssm.feature_dim
    disc = LatentShaping(feat, n_actions, args.dense_units, args.mlp_layers).to(dev)
    sac = DiscreteSAC(feat, n_actions, args.dense_units, args.mlp_layers).to(dev)
    wm_opt = torch.optim.Adam(wm.parameters(), lr=WM_LR, eps=1e-5)
    disc_opt = torch.optim.Adam(disc.parameters(), lr=DISC_LR)
    sac_opts = sac_optimisers(sac)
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


def cli(argv: list[str] | None = None) -> int:
    """Entry point: bad input -> one line on stderr and exit status 2."""
    return run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
