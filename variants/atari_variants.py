"""The Atari research engine: the CNN-AIRL baseline and the ablations, on meirl_atari.py's maths.

    python variants/atari_variants.py --game SpaceInvaders --preset small --cnn-multiplier 16
    python variants/atari_variants.py --game SpaceInvaders --preset small --method cnn-airl
    python variants/atari_variants.py --game SpaceInvaders --policy-reward logit --burn-in 8

At its defaults this is meirl_atari.py, number for number (tests/test_meirl_atari_golden.py).
What it adds, each a flag: every hyper-parameter that meirl_atari.py holds as a constant;
--method cnn-airl (Tucker et al. 2018: no world model, a CNN discriminator on 4 stacked frames,
f = g(s, a) + gamma (1 - d) h(s') - h(s) with the observed next stack, discrete SAC with its own
CNN encoders); the policy reward (f, soft-logit = f at temperature alpha + 1, logit =
f - log pi) and its running normalisation; the discriminator's negatives (the current pi's
actions or the stored ones); several world-model or discriminator steps per update; a burn-in
before each training window; free nats per step or on the posterior's KL term only.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Literal, get_args

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

import atari_nets as an  # noqa: E402
import meirl_atari as ma  # noqa: E402
from meirl_atari import UsageError, taken  # noqa: E402
from runfiles import check_positive, check_range, run_cli  # noqa: E402

Method = Literal["meirl", "cnn-airl"]
PolicyReward = Literal["soft-logit", "logit", "f"]
DiscNegatives = Literal["policy-actions", "replay"]
RewardNorm = Literal["none", "running"]
CHOICES = {"method": Method, "policy_reward": PolicyReward, "disc_negatives": DiscNegatives,
           "reward_norm": RewardNorm}
# each method's own policy reward: f counts SAC's entropy once, while CNN-AIRL's larger rewards
# saturate its policy without soft-logit's fixed temperature of 1 (docs/meirl_atari.md)
DEFAULT_POLICY_REWARD = {"meirl": "f", "cnn-airl": "soft-logit"}


@dataclasses.dataclass
class Args(ma.Args):
    method: Method = "meirl"
    """meirl (RSSM, transition-aware shaping) or cnn-airl (the paper's baseline)"""
    burn_in: int = 0
    """steps filtered before each training window; only the world model trains on them"""
    kl_balance: float = ma.KL_BALANCE
    """KL balancing alpha: weight of KL(sg(post) || prior) (Dreamer-v2; paper table 0.8)"""
    free_nats: float = ma.FREE_NATS
    """free nats of the KL terms (Dreamer-v2 Atari 0; paper table 1.0)"""
    free_nats_per_step: bool = False
    """apply the free nats to each step's KL (DreamerV3's free bits), not to the batch average"""
    free_nats_prior: bool = True
    """the free nats clip the prior's KL term too (Dreamer-v2, DreamerV3); off: the posterior's"""
    kl_scale: float = ma.KL_SCALE
    """KL regulariser scale (Dreamer-v2 Atari 0.1; paper table 1.0)"""
    wm_lr: float = ma.WM_LR
    """world-model Adam learning rate (Dreamer-v2 Atari)"""
    wm_grad_clip: float = ma.WM_GRAD_CLIP
    """world-model gradient norm clip (Dreamer-v2)"""
    disc_lr: float = ma.DISC_LR
    """discriminator (R_theta, phi_theta / g, h) learning rate"""
    policy_lr: float = ma.POLICY_LR
    """actor learning rate"""
    q_lr: float = ma.Q_LR
    """critic learning rate"""
    gamma: float = ma.GAMMA
    """discount factor of the shaping and of SAC"""
    tau: float = ma.TAU
    """critic target smoothing"""
    target_entropy_scale: float = ma.TARGET_ENTROPY_SCALE
    """SAC target entropy as a fraction of log|A| (CleanRL sac_atari: 0.89)"""
    num_prior_samples: int = ma.NUM_PRIOR_SAMPLES
    """Monte-Carlo samples of z' ~ prior for E_RSSM[phi(z')]"""
    policy_reward: PolicyReward | None = None
    """f, soft-logit (f at temperature alpha + 1) or logit (f - log pi); unset: the method's own"""
    reward_norm: RewardNorm = "none"
    """policy reward normalisation: none, or running (minus a running mean, over a running std)"""
    disc_negatives: DiscNegatives = "policy-actions"
    """discriminator negatives: replay states with the current pi's actions, or the stored ones"""
    wm_updates: int = 1
    """world-model gradient steps per update, each on fresh sequences"""
    disc_updates: int = 1
    """discriminator gradient steps per update on the same batch (both methods)"""
    frame_stack: int = 4
    """stacked frames for the CNN-AIRL baseline"""


def resolve(args: Args) -> Args:
    """meirl_atari.resolve with the method's own policy reward, the engine's checks and the
    method's networks in the device's memory."""
    for name, kind in CHOICES.items():
        value = getattr(args, name)
        if value not in get_args(kind) and not (name == "policy_reward" and value is None):
            raise UsageError(f"unknown --{name.replace('_', '-')} {value!r}; "
                             f"choose one of {', '.join(get_args(kind))}")
    if args.policy_reward is None:
        args = dataclasses.replace(args, policy_reward=DEFAULT_POLICY_REWARD[args.method])
    args = ma.fill_and_check(args)
    if args.burn_in < 0:
        raise UsageError(f"--burn-in must be >= 0, got {args.burn_in}")
    if args.sequence_length + args.burn_in > args.learning_starts:
        raise UsageError("need --sequence-length + --burn-in <= --learning-starts")
    for name in ("wm_updates", "disc_updates", "num_prior_samples", "frame_stack"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    # a tau of 0 would never move the critics' targets
    check_positive(args, ("wm_lr", "disc_lr", "policy_lr", "q_lr", "wm_grad_clip", "tau"))
    for name in ("gamma", "tau", "kl_balance", "target_entropy_scale"):
        check_range(args, name, 0.0, 1.0)
    if not (args.free_nats >= 0 and args.kl_scale >= 0
            and np.isfinite(args.free_nats + args.kl_scale)):
        raise UsageError("--free-nats and --kl-scale must be finite and >= 0")
    ma.check_network_memory(parameter_count(args), args.device,
                            ma.size_flags(args, METHOD_SIZES[args.method]))
    return args


# the size flags of each method's networks
METHOD_SIZES = {"meirl": ma.SIZE_FIELDS,
                "cnn-airl": ("cnn_multiplier", "dense_units", "mlp_layers", "frame_stack")}


def parameter_count(a: Args, n_actions: int = ma.MAX_ACTIONS) -> int:
    """The parameters of build(a, n_actions, ...)'s networks, from the sizes alone."""
    if a.method == "meirl":
        return ma.parameter_count(a, n_actions)
    return CNNAIRLDisc.parameter_count(n_actions, a) + FrameSAC.parameter_count(n_actions, a)


# ---------------------------------------------------------------- world-model variants
def kl_balanced_loss(post_logits, prior_logits, alpha: float, free_nats: float,
                     per_step: bool = False, clip_prior: bool = True):
    """meirl_atari.kl_balanced_loss with the free nats on each step before averaging (DreamerV3's
    free bits: only the steps under them pass no gradient) or, with clip_prior off, on the
    posterior's term only (the prior, which E_prior[phi] needs, learns on every update)."""
    if not per_step and clip_prior:
        return ma.kl_balanced_loss(post_logits, prior_logits, alpha, free_nats)
    lhs = ma.categorical_kl(post_logits.detach(), prior_logits)
    rhs = ma.categorical_kl(post_logits, prior_logits.detach())
    if not per_step:
        lhs, rhs = lhs.mean(), rhs.mean()
    free = torch.tensor(free_nats, dtype=lhs.dtype, device=lhs.device)
    prior_term = torch.maximum(lhs, free) if clip_prior else lhs
    loss = alpha * prior_term.mean() + (1 - alpha) * torch.maximum(rhs, free).mean()
    return loss, lhs.detach().mean()


def after_burn_in(batch: dict, n: int) -> dict:
    """The (T, B) batch without its first n steps, whose filtered states only warm the RSSM."""
    return {k: v[n:] for k, v in batch.items()}


class RunningNorm(nn.Module):
    """(x - mean) / sqrt(var + eps) over every value seen so far, updated by batch (Chan et al.'s
    parallel update); the default output normalisation of imitation's AIRL reward."""

    def __init__(self, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.register_buffer("mean", torch.zeros(()))
        self.register_buffer("var", torch.ones(()))
        self.register_buffer("count", torch.zeros(()))

    def update(self, x: torch.Tensor) -> None:
        n, m, v = x.numel(), x.mean(), x.var(unbiased=False)
        total = self.count + n
        delta = m - self.mean
        self.var.copy_((self.var * self.count + v * n + delta ** 2 * self.count * n / total)
                       / total)
        self.mean.add_(delta * n / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / torch.sqrt(self.var + self.eps)


# ---------------------------------------------------------------- the CNN-AIRL baseline
class CNNAIRLDisc(nn.Module):
    """CNN-AIRL: f = g(s, a) + gamma (1 - d) h(s') - h(s) on stacked frames, observed s'."""

    def __init__(self, n_actions: int, a: Args):
        super().__init__()
        self.enc = an.Encoder(a.cnn_multiplier, a.frame_stack)
        self.g = ma.mlp(self.enc.out_dim, n_actions, a.dense_units, a.mlp_layers)
        self.h = ma.mlp(self.enc.out_dim, 1, a.dense_units, a.mlp_layers)

    @staticmethod
    def parameter_count(n_actions: int, a: Args) -> int:
        """The parameters of CNNAIRLDisc(n_actions, a): the encoder, g and h."""
        return (an.Encoder.parameter_count(a.cnn_multiplier, a.frame_stack)
                + ma.LatentShaping.parameter_count(32 * a.cnn_multiplier, n_actions, a.dense_units,
                                                   a.mlp_layers))

    def f(self, s, actions, s_next, done, gamma):
        e, e_next = self.enc(s), self.enc(s_next)
        return ma.shaped_reward_f(taken(self.g(e), actions), self.h(e).squeeze(-1),
                                  self.h(e_next).squeeze(-1), done, gamma)


class VariantSAC(ma.DiscreteSAC):
    """Discrete SAC whose soft value and actor loss may use alpha + extra_temperature."""

    extra_temperature = 0.0

    def temperature(self):
        return super().temperature() + self.extra_temperature


class FrameSAC(VariantSAC):
    """Discrete SAC with a CNN encoder per network on frame stacks (CleanRL sac_atari)."""

    def __init__(self, n_actions: int, a: Args):
        width = an.Encoder(a.cnn_multiplier, a.frame_stack).out_dim
        encoders = [an.Encoder(a.cnn_multiplier, a.frame_stack) for _ in range(3)]
        super().__init__(width, n_actions, a.dense_units, a.mlp_layers)
        self.actor_enc, self.critic_enc, self.target_enc = encoders
        self.target_enc.load_state_dict(self.critic_enc.state_dict())

    @staticmethod
    def parameter_count(n_actions: int, a: Args) -> int:
        """The parameters of FrameSAC(n_actions, a): three encoders and discrete SAC's heads."""
        m = a.cnn_multiplier
        return (3 * an.Encoder.parameter_count(m, a.frame_stack)
                + ma.DiscreteSAC.parameter_count(32 * m, n_actions, a.dense_units, a.mlp_layers))

    def policy(self, x):
        return super().policy(self.actor_enc(x))

    def q(self, x):
        return super().q(self.critic_enc(x))

    def q_target(self, x):
        return super().q_target(self.target_enc(x))

    def critic_params(self):
        return [*self.critic_enc.parameters(), *super().critic_params()]

    def actor_params(self):
        return [*self.actor_enc.parameters(), *super().actor_params()]

    def target_pairs(self):
        return ((self.critic_enc, self.target_enc), *super().target_pairs())


class FramePlayer(ma.Player):
    """Plays with the last `k` frames as the policy's input (CNN-AIRL)."""

    FIELDS = ("stack", "prev_action", "first")

    def __init__(self, sac, n_actions: int, k: int, device):
        super().__init__(None, sac, n_actions, device)
        self.k = k

    def reset(self, frame):
        self.prev_action, self.first = 0, True
        self.stack = [frame] * self.k

    @torch.no_grad()
    def observe(self, frame) -> torch.Tensor:
        self.stack = self.stack[1:] + [frame]
        self.first = False
        return torch.as_tensor(np.stack(self.stack), device=self.device)[None]


def player_for(a: Args, wm, sac, n_actions: int, device):
    """The method's Player: an RSSM filter (meirl) or a frame stack (cnn-airl)."""
    if a.method == "meirl":
        return ma.Player(wm, sac, n_actions, device)
    return FramePlayer(sac, n_actions, a.frame_stack, device)


def stacked(buf: ma.SequenceBuffer, rows: np.ndarray, k: int) -> np.ndarray:
    """(N, k, 64, 64) frame stacks ending at physical `rows`, repeating an episode's first frame."""
    oldest = buf.order(np.zeros(1, np.int64))[0]
    cols, cur = [rows], rows.copy()
    for _ in range(k - 1):
        back = (cur - 1) % buf.capacity
        cur = np.where(buf.is_first[cur] | (cur == oldest), cur, back)
        cols.append(cur)
    return buf.obs[np.stack(cols[::-1], axis=1)]


def sample_transitions(buf: ma.SequenceBuffer, batch: int, rng: np.random.Generator):
    """Physical rows t with a successor t+1 in the same episode."""
    out = []
    while sum(len(o) for o in out) < batch:
        logical = rng.integers(0, buf.size - 1, size=2 * batch)
        rows, nxt = buf.order(logical), buf.order(logical + 1)
        out.append(rows[~buf.is_first[nxt]])
    return np.concatenate(out)[:batch]


def frame_transitions(buf: ma.SequenceBuffer, rows, k: int, dev) -> dict:
    """Stacks s and s' of the transitions at rows, their actions and terminations."""
    nxt = (rows + 1) % buf.capacity
    return dict(s=torch.as_tensor(stacked(buf, rows, k), device=dev),
                s_next=torch.as_tensor(stacked(buf, nxt, k), device=dev),
                a=torch.as_tensor(buf.prev_action[nxt], device=dev),
                done=torch.as_tensor(buf.is_terminal[nxt], device=dev).float())


# ---------------------------------------------------------------- the learners and one update
@dataclasses.dataclass
class Nets:
    disc: nn.Module
    sac: VariantSAC
    disc_opt: torch.optim.Optimizer
    sac_opts: dict
    target_entropy: float
    wm: ma.WorldModel | None = None
    wm_opt: torch.optim.Optimizer | None = None
    reward_norm: RunningNorm | None = None

    def modules(self) -> dict:
        out = dict(disc=self.disc, sac=self.sac, disc_opt=self.disc_opt, **self.sac_opts)
        out.update({k: m for k, m in (("reward_norm", self.reward_norm), ("wm", self.wm),
                                      ("wm_opt", self.wm_opt)) if m is not None})
        return out


def build(a: Args, n_actions: int, dev) -> Nets:
    """The method's networks and optimisers, in meirl_atari.main's order (the same seeded init)."""
    wm = wm_opt = None
    if a.method == "meirl":
        wm = ma.WorldModel(n_actions, a).to(dev)
        feat = wm.rssm.feature_dim
        disc = ma.LatentShaping(feat, n_actions, a.dense_units, a.mlp_layers).to(dev)
        sac = VariantSAC(feat, n_actions, a.dense_units, a.mlp_layers).to(dev)
        wm_opt = torch.optim.Adam(wm.parameters(), lr=a.wm_lr, eps=1e-5)
    else:
        disc = CNNAIRLDisc(n_actions, a).to(dev)
        sac = FrameSAC(n_actions, a).to(dev)
    sac.extra_temperature = 1.0 if a.policy_reward == "soft-logit" else 0.0
    return Nets(disc, sac, torch.optim.Adam(disc.parameters(), lr=a.disc_lr),
                ma.sac_optimisers(sac, a.policy_lr, a.q_lr),
                a.target_entropy_scale * float(np.log(n_actions)), wm, wm_opt,
                RunningNorm().to(dev) if a.reward_norm == "running" else None)


def latent_batches(a: Args, run: ma.Run, nets: Nets, metrics: dict):
    """--wm-updates world-model steps; the last one's agent and expert latent transitions."""
    kl_loss = lambda post, prior: kl_balanced_loss(  # noqa: E731
        post, prior, a.kl_balance, a.free_nats, a.free_nats_per_step, a.free_nats_prior)
    for _ in range(a.wm_updates):
        agent_b, exp_b = run.sequences(a.burn_in + a.sequence_length)
        wm_loss, wm_metrics, h, z = ma.world_model_step(
            nets.wm, nets.wm_opt, agent_b, exp_b, run.n_actions, a.wm_grad_clip,
            kl_loss=kl_loss, kl_scale=a.kl_scale)
    metrics.update(wm_metrics, wm_loss=wm_loss.item())
    h, z, B, n = h.detach(), z.detach(), a.batch_size, a.burn_in
    pol = ma.latent_transitions(h[n:, :B], z[n:, :B], after_burn_in(agent_b, n))
    exp = ma.latent_transitions(h[n:, B:], z[n:, B:], after_burn_in(exp_b, n))
    for p in (pol, exp):
        p["s"], p["s_next"] = p["feat"], p["feat_next"]
    return pol, exp


def update(a: Args, run: ma.Run, nets: Nets) -> dict:
    """One update of world model, discriminator and policy (meirl_atari.main's steps)."""
    metrics, sac = {}, nets.sac
    if a.method == "meirl":
        pol, exp = latent_batches(a, run, nets, metrics)

        def f_of(p):
            return ma.latent_f(nets.disc, nets.wm.rssm, p, run.n_actions, a.gamma,
                               a.num_prior_samples)
    else:
        n = a.batch_size * a.sequence_length
        rows_p = sample_transitions(run.buffer, n, run.rng)
        rows_e = sample_transitions(run.demos, n, run.rng)
        pol = frame_transitions(run.buffer, rows_p, a.frame_stack, run.dev)
        exp = frame_transitions(run.demos, rows_e, a.frame_stack, run.dev)

        def f_of(p):
            return nets.disc.f(p["s"], p["a"], p["s_next"], p["done"], a.gamma)
    # CNN-AIRL's f needs the observed next stack of the stored action: its negatives are stored
    with torch.no_grad():
        probs, logp = sac.policy(pol["s"])
        logpi_e = taken(sac.policy(exp["s"])[1], exp["a"])
        neg = pol
        if a.disc_negatives == "policy-actions" and a.method == "meirl":
            neg = dict(pol, a=torch.distributions.Categorical(probs=probs).sample())
    for _ in range(a.disc_updates):
        d_loss = ma.discriminator_step(nets.disc_opt, f_of, exp, neg, logpi_e,
                                       taken(logp, neg["a"]))
    with torch.no_grad():
        f_p = f_of(pol)
        raw = ma.airl_logit(f_p, taken(logp, pol["a"])) if a.policy_reward == "logit" else f_p
        reward = raw
        if nets.reward_norm is not None:
            nets.reward_norm.update(raw)
            reward = nets.reward_norm(raw)
    metrics.update(ma.sac_step(sac, nets.sac_opts, pol["s"], pol["a"], reward, pol["s_next"],
                               pol["done"], nets.target_entropy, a.gamma, a.tau),
                   disc_loss=d_loss, reward_mean=raw.mean().item())
    return metrics


def main(args: Args) -> None:
    args = resolve(args)
    run = ma.Run(args, args.method, args.sequence_length + args.burn_in)
    nets = build(args, run.n_actions, run.dev)
    run.start(nets.modules(), lambda: player_for(args, nets.wm, nets.sac, run.n_actions, run.dev))
    while run.step < args.total_timesteps:
        run.act()
        run.after_step(update(args, run, nets) if run.update_due() else None)
    run.finish()


def load_run(run_dir: Path, device="cpu"):
    """(resolved Args, Nets with the checkpoint's weights, n_actions, checkpoint) of a run."""
    ck = ma.read_run_checkpoint(run_dir / "checkpoint.pt", device)
    fields = {f.name for f in dataclasses.fields(Args)}
    a = resolve(Args(**{k: v for k, v in ck["args"].items() if k in fields}))
    n_actions = int(ma.make_env(a.game, 0).action_space.n)
    nets = build(a, n_actions, device)
    for k, m in nets.modules().items():
        if not k.endswith("_opt"):
            m.load_state_dict(ck[k])
    return a, nets, n_actions, ck


def cli(argv: list[str] | None = None) -> int:
    """Entry point: bad input -> one line on stderr and exit status 2."""
    return run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
