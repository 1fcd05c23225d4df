"""The standard parts the MuJoCo learners are built from: SAC's tanh-Gaussian actor and critics
(CleanRL), mbrl-lib's Gaussian ensemble for the transition model, and a numpy replay buffer.
meirl_mujoco.py builds Algorithm 1 on them; nothing here is specific to the paper."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from gradient_steps import make_adam
from runfiles import UsageError


def squashed_gaussian_log_prob(x, mean, log_std, action_scale):
    """log pi(a|s) for a = scale * tanh(x) + bias, x ~ N(mean, std); log(1 - tanh(x)^2) written as
    2 (log 2 - x - softplus(-2x)), which stays finite for large |x|."""
    normal = -0.5 * ((x - mean) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - x - F.softplus(-2.0 * x)) + torch.log(action_scale)
    return (normal - log_det).sum(-1, keepdim=True)


def action_to_pre_tanh(action, action_scale, action_bias, eps=1e-6):
    """atanh of the action in [-1, 1], clipped inside the bounds first so that expert actions at
    +-1 get a finite log-probability."""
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


# ----------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------
def mlp(inp, hidden, out, act=nn.ReLU):
    return nn.Sequential(nn.Linear(inp, hidden), act(), nn.Linear(hidden, hidden), act(),
                         nn.Linear(hidden, out))


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy, [64, 64] tanh (hyper-parameter table)."""

    def __init__(self, obs_dim, act_dim, low, high, hidden):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden),
                                   nn.Tanh())
        self.mean = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        self.register_buffer("action_scale",
                             torch.as_tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias",
                             torch.as_tensor((high + low) / 2.0, dtype=torch.float32))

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

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic action for one numpy observation (evaluation episodes)."""
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.action_scale.device)[None]
        return self.deterministic(self(x)[0])[0].cpu().numpy()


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
        """A (near-)constant dimension keeps unit scale, as in mbrl-lib's Normalizer: a floor such
        as 1e-3 would turn the model's small errors there into inputs far outside the data."""
        std = data.std(0)
        self.mean.copy_(data.mean(0))
        self.std.copy_(torch.where(std < 1e-3, torch.ones_like(std), std))

    def forward(self, x):
        return (x - self.mean) / self.std


class GaussianEnsemble(nn.Module):
    """E Gaussian MLPs [in, 256, 256, 2 * obs] predicting s' - s with a soft-bounded learned
    log-variance (mbrl-lib GaussianMLP). Weights are [E, in, out], so every member runs in one
    batched matmul; a chosen subset of members (the elites) is indexed at forward time."""

    def __init__(self, ensemble_size, obs_dim, act_dim, hidden, num_elites):
        super().__init__()
        self.obs_dim = obs_dim
        dims = [obs_dim + act_dim, hidden, hidden, 2 * obs_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            bound = 1.0 / math.sqrt(d_in)  # nn.Linear's default initialisation, per member
            w = torch.empty(ensemble_size, d_in, d_out).uniform_(-bound, bound)
            self.weights.append(nn.Parameter(w))
            self.biases.append(
                nn.Parameter(torch.empty(ensemble_size, 1, d_out).uniform_(-bound, bound)))
        self.max_log_var = nn.Parameter(torch.full((obs_dim,), 0.5))
        self.min_log_var = nn.Parameter(torch.full((obs_dim,), -10.0))
        self.input_norm = Normaliser(obs_dim + act_dim)
        self.register_buffer("elites", torch.arange(num_elites))

    def forward(self, obs, act, members=None):
        """obs, act: [G, B, *] with G == E, or G == len(members) for the chosen members (an index
        tensor). Picking members here means no cached copy of their weights can go stale.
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
        """Maximum likelihood (Step 1): NLL summed over members + 0.01 (sum max - sum min)."""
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
        """s' ~ T_hat(.|s,a) from the elite mixture: [K, B, obs]. The K*B rows are shuffled and
        split into equal groups, one per elite, so each row gets a uniformly random elite at the
        cost of one member-forward per row, in one batched matmul per layer."""
        k, b = num_samples, obs.shape[0]
        n = k * b
        obs_k, act_k = (obs.repeat(k, 1), act.repeat(k, 1)) if k > 1 else (obs, act)
        members, g = self.elites, len(self.elites)
        if n < g:  # fewer rows than elites: n distinct random elites
            members, g = self.elites.index_select(0, torch.randperm(g, device=obs.device)[:n]), n
        perm = torch.rand(n, device=obs.device).argsort()  # inductor cannot compile randperm
        per = -(-n // g)
        pad = g * per - n
        idx = torch.cat([perm, perm[:pad]]) if pad else perm
        o = obs_k.index_select(0, idx).view(g, per, -1)
        a = act_k.index_select(0, idx).view(g, per, -1)
        mean, log_var = self(o, a, members)
        s2 = o + mean + (0.5 * log_var).exp() * torch.randn_like(mean) if noise else o + mean
        s2 = s2.reshape(g * per, -1)[:n]
        out = torch.empty_like(obs_k).index_copy(0, perm, s2)  # row j of s2 is input row perm[j]
        return out.view(k, b, -1)


ELITE_SCORING_ROWS = 5000  # the newest held-out transitions the elites are scored on


def real_split(n, holdout_every=10):
    """Indices 0..n-1 of D_env split into model-training and held-out rows (fixed by position)."""
    ids = np.arange(n)
    held = ids % holdout_every == holdout_every - 1
    return ids[~held], ids[held]


def refresh_model(model: GaussianEnsemble, rb, num_elites, holdout_every=10) -> float:
    """Refresh T_hat's input normaliser from D_env and pick the elites by held-out error."""
    train_ids, held_ids = real_split(rb.size, holdout_every)
    o, a, _, _, _ = rb.get(train_ids)
    model.input_norm.set(torch.cat([o, a], -1))
    if len(held_ids) == 0:
        return float("nan")
    o, a, o2, _, _ = rb.get(held_ids[-ELITE_SCORING_ROWS:])
    err = model.heldout_mse(o[None], a[None], o2[None])
    model.elites.copy_(select_elites(err, num_elites))
    return float(err[model.elites].mean())


# ----------------------------------------------------------------------------------------------
# SAC (Haarnoja et al. 2018, CleanRL's sac_continuous_action)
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


def make_sac(obs_dim, act_dim, low, high, hidden: tuple, lrs: tuple, alpha: float, device) -> SAC:
    """SAC on device; hidden: actor and critic widths; lrs: actor, critics, entropy coefficient."""
    actor = Actor(obs_dim, act_dim, low, high, hidden[0]).to(device)
    qf1, qf2, qf1_t, qf2_t = (SoftQNetwork(obs_dim, act_dim, hidden[1]).to(device)
                              for _ in range(4))
    qf1_t.load_state_dict(qf1.state_dict())
    qf2_t.load_state_dict(qf2.state_dict())
    q_opt = make_adam([*qf1.parameters(), *qf2.parameters()], lrs[1])
    log_alpha = torch.full((1,), math.log(alpha), device=device, requires_grad=True)
    return SAC(actor, qf1, qf2, qf1_t, qf2_t, q_opt, make_adam(actor.parameters(), lrs[0]),
               log_alpha, make_adam([log_alpha], lrs[2]), -float(act_dim))


def critic_loss(qf1, qf2, obs, act, target):
    """SAC's twin-critic regression to the soft Bellman target."""
    return F.mse_loss(qf1(obs, act), target) + F.mse_loss(qf2(obs, act), target)


def actor_loss(qf1, qf2, obs, pi, log_pi, alpha):
    """SAC's policy loss E[alpha log pi(a|s) - min_i Q_i(s, a)], a reparameterised."""
    return (alpha * log_pi - torch.min(qf1(obs, pi), qf2(obs, pi))).mean()


# ----------------------------------------------------------------------------------------------
# Buffers
# ----------------------------------------------------------------------------------------------
class ReplayBuffer:
    """Flat numpy ring buffer of (s, a, s', r_env, terminated); truncation is not stored as done.
    Its batches come as tensors on `device`."""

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
        """n indices among the `window` most recent items (D_gen's growing capacity)."""
        window = max(1, min(window, self.size))
        return (self.pos - 1 - rng.integers(0, window, n)) % self.capacity

    def state(self):
        """Contents oldest first, so a resumed run may use a larger capacity."""
        order = (self.pos - self.size + np.arange(self.size)) % self.capacity
        return {"size": self.size, **{k: getattr(self, k)[order] for k in self.KEYS}}

    def load(self, s):
        if s["size"] > self.capacity:
            raise UsageError(f"checkpoint buffer holds {s['size']} items, more than the capacity "
                             f"{self.capacity}")
        for k in self.KEYS:
            getattr(self, k)[: s["size"]] = s[k]
        self.size, self.pos = s["size"], s["size"] % self.capacity
