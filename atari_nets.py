"""The standard parts the Atari learners are built from: Dreamer-v2's RSSM, pixel encoder and
decoder, a sequence replay in Dreamer's layout, discrete SAC (Christodoulou 2019) and a player that
filters the RSSM online. meirl_atari.py builds Algorithm 1 on them; nothing here is specific to the
paper."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from atari_env import Demo, demo_files, memory_bytes, preprocess, read_demos
from runfiles import UsageError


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

    @staticmethod
    def nbytes(capacity: int) -> int:
        """Memory of a buffer of `capacity` rows: a 64x64 frame, an int64 action, two flags."""
        return capacity * (64 * 64 + 8 + 2)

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


def check_device(name: str) -> None:
    """A UsageError unless `name` is a torch device this machine has: cpu, cuda[:N] or mps."""
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda", "mps"):
        raise UsageError(f"--device {name!r} is not a device; choose cpu, cuda, cuda:N or mps")
    with warnings.catch_warnings():  # a CUDA build without a driver warns here: one line only
        warnings.simplefilter("ignore")
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if dev.type == "cuda" and (dev.index or 0) >= count:
        have = f"CUDA devices cuda:0 to cuda:{count - 1}" if count else "no CUDA device"
        raise UsageError(f"--device {name}: this machine has {have}; choose another --device")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise UsageError(f"--device {name}: this machine has no MPS device; choose --device cpu")


# ---------------------------------------------------------------- network sizes
MAX_ACTIONS = 18  # ALE's full action set: a parameter count that holds for every game
BYTES_PER_PARAMETER = 16  # float32 weights, their gradients and Adam's two moments


def device_memory(name: str) -> int | None:
    """Bytes of memory behind torch device `name`: the GPU's own for cuda, this machine's for cpu
    and mps (None where the OS does not say)."""
    dev = torch.device(name)
    if dev.type == "cuda":
        return torch.cuda.get_device_properties(dev.index or 0).total_memory
    return memory_bytes()


def check_network_memory(parameters: int, device: str, flags: str) -> None:
    """A UsageError when networks of `parameters` parameters, sized by `flags`, need more than
    the memory of `device` at BYTES_PER_PARAMETER (activations come on top: a refused size could
    never train)."""
    n = float(parameters) if parameters < 1e300 else math.inf
    need, have = BYTES_PER_PARAMETER * n, device_memory(device)
    if have is not None and need > have:
        raise UsageError(f"{flags} make networks of {n:.3g} parameters, about {need / 2**30:.3g} "
                         f"GiB with their gradients and Adam's moments, more than the "
                         f"{have / 2**30:.3g} GiB of --device {device}; choose smaller sizes")


def linear_parameters(inp: int, out: int, bias: bool = True) -> int:
    return inp * out + (out if bias else 0)


def mlp_parameters(inp: int, out: int, width: int, layers: int) -> int:
    """The parameters of mlp(inp, out, width, layers), in closed form for any depth."""
    if layers == 0:
        return linear_parameters(inp, out)
    return (linear_parameters(inp, width) + (layers - 1) * linear_parameters(width, width)
            + linear_parameters(width, out))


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

    @staticmethod
    def parameter_count(n_actions, embed_dim, stoch, discrete, recurrent, dense, hidden) -> int:
        """The parameters of RSSM(...) with these arguments."""
        latent = stoch * discrete
        gru = linear_parameters(dense + recurrent, 3 * recurrent, bias=False) + 6 * recurrent
        heads = sum(linear_parameters(inp, hidden) + linear_parameters(hidden, latent)
                    for inp in (recurrent, recurrent + embed_dim))
        return linear_parameters(latent + n_actions, dense) + gru + heads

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

    @staticmethod
    def parameter_count(m: int, in_ch: int = 1) -> int:
        """The parameters of Encoder(m, in_ch)."""
        chans = (in_ch, m, 2 * m, 4 * m, 8 * m)
        return sum(16 * i * o + o for i, o in zip(chans, chans[1:]))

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

    @staticmethod
    def parameter_count(feat: int, m: int) -> int:
        """The parameters of Decoder(feat, m)."""
        convs = ((32 * m, 4 * m, 5), (4 * m, 2 * m, 5), (2 * m, m, 6), (m, 1, 6))
        return linear_parameters(feat, 32 * m) + sum(i * o * k * k + o for i, o, k in convs)


class WorldModel(nn.Module):
    """Dreamer-v2's world model: encoder, RSSM, image decoder and continue head, sized by the
    learner's Args a."""

    def __init__(self, n_actions: int, a):
        super().__init__()
        self.encoder = Encoder(a.cnn_multiplier)
        self.rssm = RSSM(n_actions, self.encoder.out_dim, a.stochastic_size, a.discrete_size,
                         a.recurrent_size, a.dense_units, a.hidden_size)
        self.decoder = Decoder(self.rssm.feature_dim, a.cnn_multiplier)
        self.continue_head = mlp(self.rssm.feature_dim, 1, a.dense_units, a.mlp_layers)

    @staticmethod
    def parameter_count(n_actions: int, a) -> int:
        """The parameters of WorldModel(n_actions, a): encoder, RSSM, decoder, continue head."""
        m, feat = a.cnn_multiplier, a.recurrent_size + a.stochastic_size * a.discrete_size
        return (Encoder.parameter_count(m) + Decoder.parameter_count(feat, m)
                + RSSM.parameter_count(n_actions, 32 * m, a.stochastic_size, a.discrete_size,
                                       a.recurrent_size, a.dense_units, a.hidden_size)
                + mlp_parameters(feat, 1, a.dense_units, a.mlp_layers))


# ---------------------------------------------------------------- discrete SAC
def taken(values, actions):
    """values (N, |A|) at the actions (N,)."""
    return values.gather(-1, actions[:, None]).squeeze(-1)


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

    @staticmethod
    def parameter_count(feat_dim: int, n_actions: int, width: int, layers: int) -> int:
        """The parameters of DiscreteSAC(...): actor, twin critics, their targets, log alpha."""
        return 5 * mlp_parameters(feat_dim, n_actions, width, layers) + 1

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


def sac_optimisers(sac: DiscreteSAC, policy_lr: float, q_lr: float) -> dict:
    return dict(q_opt=torch.optim.Adam(sac.critic_params(), lr=q_lr),
                actor_opt=torch.optim.Adam(sac.actor_params(), lr=policy_lr),
                alpha_opt=torch.optim.Adam([sac.log_alpha], lr=q_lr))


def sac_losses(sac: DiscreteSAC, s, actions, reward, s_next, done, target_entropy, gamma: float):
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


# ---------------------------------------------------------------- acting and evaluation
class Player:
    """Plays one env with the current policy, filtering the RSSM posterior online."""

    FIELDS = ("h", "z", "prev_action", "first")  # the game under way, as state() saves it

    def __init__(self, wm, sac, n_actions: int, device):
        self.wm, self.sac, self.n_actions, self.device = wm, sac, n_actions, device

    def state(self) -> dict:
        """What the next action depends on besides the frame and the networks."""
        return {k: getattr(self, k) for k in self.FIELDS}

    def load(self, state: dict) -> None:
        """Go on from what state() saved."""
        for k in self.FIELDS:
            setattr(self, k, state[k])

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
