"""Tabular adversarial maximum-entropy IRL with the reward forms of the paper's Table 1.

Everything the MuJoCo version approximates is exact here except what the paper says comes from
data: the expert demonstrations, the generator's samples and the transition model That, which is
a count estimate from both (so its error shrinks with data as it does in practice).

Discriminator (paper, eq. `equation::discriminator`):
    D(s, a) = exp f(s, a) / (exp f(s, a) + pi(a|s)),  logit  l = f - log pi
trained on the cross-entropy loss (eq. `equation::disc_loss`)
    L_disc = -E_expert[log D] - E_pi[log(1 - D)] = E_expert[softplus(-l)] + E_pi[softplus(l)].

Reward forms (the f inside D), all tabular; the first four are the paper's Table 1 rows:
    transition_aware  f = R(s,a) + gamma sum_s' That(s'|s,a) phi(s') - phi(s)   (ours, eq. 1)
    state_action      f = R(s,a)                                               (DAC-like)
    state_only        f = R(s)                                                 (Table 1's AIRL row)
    sampled_shaping   f = R(s,a) + gamma phi(s') - phi(s) on the sampled s'    (single sample)
and two state-only rewards with shaping, the pair that isolates the paper's idea:
    airl_state_only              f = R(s) + gamma phi(s') - phi(s), sampled s' (Fu et al. 2018)
    transition_aware_state_only  f = R(s) + gamma E_That[phi(s')] - phi(s)

Generator: the exact soft-optimal policy (soft policy iteration to a 1e-10 Bellman residual,
`tabular.solvers.soft_value_iteration`) in the TRUE MDP, as an RL learner interacting with the
environment would converge to. The reward it is optimised for (`policy_reward`):
    "f"      r = f (the default). Soft VI already adds the entropy bonus -log pi, so this is the
             entropy-regularised objective the paper derives; with a non-entropy RL learner it is
             what log D - log(1 - D) = f - log pi amounts to.
    "logit"  r = log D - log(1 - D) = f - log pi_current, the paper's text (Section 4.1) taken
             literally with an entropy-regularised learner: entropy is then counted twice.
For the sampled-s' forms the generator gets E_T[f(s, a, s')] under the true T, which is what a
model-free learner in the real environment averages to; for the model-shaped forms it gets f with
That, as the paper's learner does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tabular.mdp import TabularMDP, validate_policy
from tabular.solvers import policy_evaluation, soft_value_iteration, state_visitation

# form -> (reward input, shaping): R(s, a) or R(s); no shaping, model expectation, or sampled s'
FORM_SPEC = {
    "transition_aware": ("sa", "model"),
    "state_action": ("sa", None),
    "state_only": ("s", None),
    "sampled_shaping": ("sa", "sampled"),
    "airl_state_only": ("s", "sampled"),
    "transition_aware_state_only": ("s", "model"),
}
REWARD_FORMS = tuple(FORM_SPEC)
POLICY_REWARDS = ("f", "logit")


# ----------------------------------------------------------------------------- data


@dataclass
class Transitions:
    """Flat arrays of sampled transitions (s, a, s'), all of the same length."""

    s: np.ndarray
    a: np.ndarray
    s_next: np.ndarray

    def __len__(self) -> int:
        return len(self.s)

    def head(self, n_trajs: int, horizon: int) -> "Transitions":
        """The first n_trajs trajectories (trajectories are stored one after another)."""
        k = n_trajs * horizon
        return Transitions(self.s[:k], self.a[:k], self.s_next[:k])


def _sample_categorical(cdf: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Inverse-CDF draw, one per row of the cumulative distributions cdf [N, K], from u [N]."""
    idx = (u[:, None] > cdf).sum(axis=-1)
    return np.minimum(idx, cdf.shape[-1] - 1)


def sample_trajectories(P, pi, rho0, n_trajs: int, horizon: int, rng) -> Transitions:
    """n_trajs trajectories of `horizon` steps from rho0 under pi in the MDP with transitions P.

    All uniforms are drawn up front as one [n_trajs, 1 + 2 horizon] block, row by row, so the
    first k trajectories are the same whatever n_trajs is: a sweep over the number of
    demonstrations uses nested data sets."""
    if n_trajs < 1 or horizon < 1:
        raise ValueError(f"need n_trajs >= 1 and horizon >= 1, got {n_trajs} and {horizon}")
    u = rng.random((n_trajs, 1 + 2 * horizon))
    cdf_pi, cdf_P = np.cumsum(pi, axis=-1), np.cumsum(P, axis=-1)
    s_all = np.empty((n_trajs, horizon + 1), dtype=np.int64)
    a_all = np.empty((n_trajs, horizon), dtype=np.int64)
    s_all[:, 0] = _sample_categorical(np.cumsum(rho0)[None, :], u[:, 0])
    for t in range(horizon):
        s = s_all[:, t]
        a_all[:, t] = _sample_categorical(cdf_pi[s], u[:, 1 + t])
        s_all[:, t + 1] = _sample_categorical(cdf_P[s, a_all[:, t]], u[:, 1 + horizon + t])
    return Transitions(s_all[:, :-1].ravel(), a_all.ravel(), s_all[:, 1:].ravel())


def transition_counts(trans: Transitions, n_states: int, n_actions: int) -> np.ndarray:
    """N[s, a, s'] = number of times (s, a, s') occurs."""
    N = np.zeros((n_states, n_actions, n_states))
    np.add.at(N, (trans.s, trans.a, trans.s_next), 1.0)
    return N


def estimate_T_hat(counts: np.ndarray) -> np.ndarray:
    """That(s'|s,a) = N(s,a,s') / N(s,a); an (s, a) never seen gets the uniform distribution
    (the maximum-entropy guess; the paper's learned model has no analogue of 'unseen')."""
    n_sa = counts.sum(axis=-1, keepdims=True)
    uniform = np.full_like(counts, 1.0 / counts.shape[-1])
    return np.where(n_sa > 0, counts / np.maximum(n_sa, 1.0), uniform)


# ----------------------------------------------------------------------------- reward forms


@dataclass
class RewardParams:
    """Tabular discriminator parameters: R [S, A] (R [S] for the state-only forms) and the
    potential phi [S] (unused by state_action and state_only)."""

    R: np.ndarray
    phi: np.ndarray

    @staticmethod
    def zeros(form: str, n_states: int, n_actions: int) -> "RewardParams":
        check_form(form)
        R = np.zeros(n_states) if FORM_SPEC[form][0] == "s" else np.zeros((n_states, n_actions))
        return RewardParams(R=R, phi=np.zeros(n_states))

    def copy(self) -> "RewardParams":
        return RewardParams(self.R.copy(), self.phi.copy())


def check_form(form: str) -> None:
    if form not in REWARD_FORMS:
        raise ValueError(f"reward form must be one of {REWARD_FORMS}, got {form!r}")


def transition_aware_shaping(R, phi, T, gamma) -> np.ndarray:
    """R(s,a) + gamma E_T[phi(s') | s, a] - phi(s)  (paper eq. 1, `def::transition_reward`)."""
    return R + gamma * (T @ phi) - phi[:, None]


def sampled_shaping(R, phi, gamma) -> np.ndarray:
    """R(s,a) + gamma phi(s') - phi(s) for every successor s', shape [S, A, S]."""
    return R[:, :, None] + gamma * phi[None, None, :] - phi[:, None, None]


def reward_table(params: RewardParams, form: str, n_actions: int) -> np.ndarray:
    """The learned R as an [S, A] table (a state-only R(s) repeated over actions)."""
    if FORM_SPEC[form][0] == "s":
        return np.repeat(params.R[:, None], n_actions, axis=1)
    return params.R


def discriminator_f(params: RewardParams, form: str, T_hat, gamma) -> np.ndarray:
    """f as the discriminator sees it: [S, A], or [S, A, S'] for the sampled-s' forms."""
    check_form(form)
    R, shaping = reward_table(params, form, T_hat.shape[1]), FORM_SPEC[form][1]
    if shaping == "model":
        return transition_aware_shaping(R, params.phi, T_hat, gamma)
    if shaping == "sampled":
        return sampled_shaping(R, params.phi, gamma)
    return R.copy()


def policy_f(params: RewardParams, form: str, T_hat, P, gamma) -> np.ndarray:
    """f(s, a) as the generator sees it (see the module docstring): That for the model-shaped
    forms, the true-T expectation for the sampled-s' forms, R itself for the unshaped forms."""
    if FORM_SPEC[form][1] == "sampled":
        return transition_aware_shaping(reward_table(params, form, P.shape[1]), params.phi, P,
                                        gamma)
    return discriminator_f(params, form, T_hat, gamma)


# ----------------------------------------------------------------------------- loss


def softplus(x):
    """log(1 + e^x), computed stably."""
    return np.maximum(x, 0.0) + np.log1p(np.exp(-np.abs(x)))


def disc_loss_and_grad(params: RewardParams, form: str, T_hat, gamma, w_expert, w_gen, log_pi):
    """L_disc (eq. `equation::disc_loss`) and its gradient w.r.t. R and phi.

    w_expert, w_gen: empirical distributions of the expert and generator samples, over (s, a)
    [S, A], or over (s, a, s') [S, A, S] for the sampled-s' forms. log_pi [S, A]: log of the current
    generator policy (the pi inside D, eq. `equation::discriminator`). That is data, not a
    parameter: no gradient flows into it.
    """
    f = discriminator_f(params, form, T_hat, gamma)
    reward_input, shaping = FORM_SPEC[form]
    logit = f - (log_pi[:, :, None] if shaping == "sampled" else log_pi)
    # only entries that carry data enter the loss; evaluating just those keeps (s, a, s') cheap
    support = np.flatnonzero(w_expert + w_gen)
    l, we, wg = logit.ravel()[support], w_expert.ravel()[support], w_gen.ravel()[support]
    sp = softplus(l)  # -log(1 - D) = softplus(l) and -log D = softplus(-l) = softplus(l) - l
    loss = float(we @ (sp - l) + wg @ sp)
    D = np.exp(l - sp)
    g = np.zeros(logit.size)
    g[support] = -we * (1.0 - D) + wg * D  # dL / dlogit
    g = g.reshape(logit.shape)
    # chain rule through the linear maps (R, phi) -> f
    if shaping == "model":
        g_sa = g
        dphi = gamma * np.einsum("sa,sat->t", g, T_hat) - g.sum(axis=1)
    elif shaping == "sampled":
        g_sa = g.sum(axis=2)
        dphi = gamma * g.sum(axis=(0, 1)) - g.sum(axis=(1, 2))
    else:
        g_sa, dphi = g, np.zeros_like(params.phi)
    dR = g_sa.sum(axis=1) if reward_input == "s" else g_sa
    return loss, RewardParams(R=dR, phi=dphi)


def empirical_weights(trans: Transitions, form: str, n_states: int, n_actions: int) -> np.ndarray:
    """The sample distribution the loss averages over: (s, a) or (s, a, s') frequencies."""
    N = transition_counts(trans, n_states, n_actions)
    w = N if FORM_SPEC[form][1] == "sampled" else N.sum(axis=-1)
    return w / len(trans)


class Adam:
    """Adam (Kingma & Ba 2015) on the arrays of a RewardParams, numpy only."""

    def __init__(self, params: RewardParams, lr: float, betas=(0.9, 0.999), eps=1e-8):
        self.lr, self.b1, self.b2, self.eps, self.t = lr, betas[0], betas[1], eps, 0
        self.m = {k: np.zeros_like(v) for k, v in vars(params).items()}
        self.v = {k: np.zeros_like(v) for k, v in vars(params).items()}

    def step(self, params: RewardParams, grads: RewardParams) -> None:
        self.t += 1
        for k, g in vars(grads).items():
            self.m[k] = self.b1 * self.m[k] + (1 - self.b1) * g
            self.v[k] = self.b2 * self.v[k] + (1 - self.b2) * g * g
            m_hat = self.m[k] / (1 - self.b1**self.t)
            v_hat = self.v[k] / (1 - self.b2**self.t)
            getattr(params, k)[...] -= self.lr * m_hat / (np.sqrt(v_hat) + self.eps)


# ----------------------------------------------------------------------------- training


@dataclass
class IRLConfig:
    form: str = "transition_aware"
    policy_reward: str = "f"  # "f" or "logit" (module docstring)
    n_iterations: int = 100  # generator updates
    disc_steps: int = 5  # Adam steps on L_disc per generator update
    lr: float = 0.05  # Adam step size for R and phi
    gen_trajs: int = 20  # fresh generator trajectories per iteration (on-policy batch)
    horizon: int = 25  # length of every sampled trajectory (expert and generator)
    seed: int = 0

    def validate(self) -> "IRLConfig":
        check_form(self.form)
        if self.policy_reward not in POLICY_REWARDS:
            raise ValueError(f"policy_reward must be one of {POLICY_REWARDS}, got "
                             f"{self.policy_reward!r}")
        for name in ("n_iterations", "disc_steps", "gen_trajs", "horizon"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        return self


@dataclass
class IRLResult:
    params: RewardParams
    pi: np.ndarray  # final generator policy [S, A]
    f: np.ndarray  # final f(s, a) the generator was optimised for (before any -log pi)
    T_hat: np.ndarray  # final count estimate of T
    loss_history: list = field(default_factory=list)  # L_disc before each iteration's updates


def generator_policy(f_gen, P, gamma, policy_reward, log_pi):
    """Exact soft-optimal policy in the true MDP for r = f or r = f - log pi (module docstring).
    Returns (pi, log pi)."""
    r = f_gen - log_pi if policy_reward == "logit" else f_gen
    sol = soft_value_iteration(P, r, gamma)
    return sol.pi, sol.A  # the soft advantage is exactly log pi, without log(0) underflow


def run_irl(mdp: TabularMDP, expert: Transitions, cfg: IRLConfig) -> IRLResult:
    """Adversarial IRL: alternate disc_steps Adam steps on L_disc with an exact generator update.

    Each iteration draws a fresh on-policy batch from the current generator, adds it to the
    transition counts behind That (expert + all generator data so far), takes the Adam steps on
    L_disc (expert demos vs the fresh batch, pi in D = the current generator), then re-solves the
    generator for the new f."""
    cfg.validate()
    if len(expert) == 0:
        raise ValueError("need at least one expert transition")
    S, A, gamma = mdp.n_states, mdp.n_actions, mdp.gamma
    for name, idx, n in (("state", expert.s, S), ("action", expert.a, A),
                         ("next state", expert.s_next, S)):
        if idx.min() < 0 or idx.max() >= n:
            raise ValueError(f"expert transitions hold a {name} index outside [0, {n})")
    rng = np.random.default_rng(cfg.seed)
    params = RewardParams.zeros(cfg.form, S, A)
    opt = Adam(params, cfg.lr)
    counts = transition_counts(expert, S, A)
    w_expert = empirical_weights(expert, cfg.form, S, A)
    # f = 0 at the start, so the first generator is the soft-optimal policy for r = 0: uniform
    pi, log_pi = np.full((S, A), 1.0 / A), np.full((S, A), -np.log(A))
    losses = []
    for _ in range(cfg.n_iterations):
        gen = sample_trajectories(mdp.P, pi, mdp.rho0, cfg.gen_trajs, cfg.horizon, rng)
        counts += transition_counts(gen, S, A)
        T_hat = estimate_T_hat(counts)
        w_gen = empirical_weights(gen, cfg.form, S, A)
        for k in range(cfg.disc_steps):
            loss, grads = disc_loss_and_grad(params, cfg.form, T_hat, gamma, w_expert, w_gen,
                                             log_pi)
            if k == 0:
                losses.append(loss)
            opt.step(params, grads)
        f_gen = policy_f(params, cfg.form, T_hat, mdp.P, gamma)
        pi, log_pi = generator_policy(f_gen, mdp.P, gamma, cfg.policy_reward, log_pi)
    return IRLResult(params=params, pi=pi, f=f_gen, T_hat=T_hat, loss_history=losses)


# ----------------------------------------------------------------------------- metrics


def expected_return(mdp: TabularMDP, pi) -> float:
    """True discounted return E_rho0[V^pi] under the true reward, without entropy."""
    return float(mdp.rho0 @ policy_evaluation(mdp.P, mdp.R, pi, mdp.gamma))


def return_fraction(mdp: TabularMDP, pi, pi_expert) -> float:
    """(J(pi) - J(uniform)) / (J(expert) - J(uniform)): 0 = uniform policy, 1 = expert. A
    deterministic policy can exceed 1 because the soft expert is not return-maximising."""
    validate_policy(pi, mdp.n_states, mdp.n_actions)
    uniform = np.full_like(pi_expert, 1.0 / mdp.n_actions)
    j_unif = expected_return(mdp, uniform)
    gap = expected_return(mdp, pi_expert) - j_unif
    if abs(gap) < 1e-12:
        raise ValueError("expert and uniform policy have the same return: fraction undefined")
    return (expected_return(mdp, pi) - j_unif) / gap


def weighted_corr(x, y, w=None) -> float:
    """Pearson correlation of x and y under weights w (uniform when None); 0 if either is
    constant under w."""
    x, y = np.ravel(x), np.ravel(y)
    w = np.ones_like(x) if w is None else np.ravel(w)
    w = w / w.sum()
    xc, yc = x - w @ x, y - w @ y
    sx, sy = np.sqrt(w @ (xc * xc)), np.sqrt(w @ (yc * yc))
    if sx < 1e-12 or sy < 1e-12:
        return 0.0
    return float(w @ (xc * yc) / (sx * sy))


def evaluate(mdp: TabularMDP, result: IRLResult, form: str, pi_expert, A_expert) -> dict:
    """Metrics of the tabular comparison: return fraction of the final generator; Pearson
    correlation of the learned R with the true reward over all (s, a); and how close f is to the
    expert's soft advantage A^E = log pi_E, as a correlation and an RMSE, both weighted by the
    expert's discounted state visitation (uniform over actions), since f is unconstrained
    elsewhere."""
    d_E = state_visitation(mdp.P, pi_expert, mdp.rho0, mdp.gamma)
    w = np.repeat(d_E[:, None], mdp.n_actions, axis=1) / mdp.n_actions
    err = result.f - A_expert
    return {
        "return_fraction": return_fraction(mdp, result.pi, pi_expert),
        "reward_corr": weighted_corr(reward_table(result.params, form, mdp.n_actions), mdp.R),
        "adv_corr": weighted_corr(result.f, A_expert, w),
        "adv_rmse": float(np.sqrt(np.sum(w * err * err) / np.sum(w))),
        "final_loss": result.loss_history[-1],
    }


def transfer_return_fraction(mdp_new: TabularMDP, R_learned) -> float:
    """Reward transfer (Fu et al. 2018, Section 7.2): re-optimise the learned R (phi dropped) in
    an MDP with the same true reward but other dynamics, and score the soft-optimal policy
    there against that MDP's own soft-optimal expert."""
    pi = soft_value_iteration(mdp_new.P, R_learned, mdp_new.gamma).pi
    pi_expert = soft_value_iteration(mdp_new.P, mdp_new.R, mdp_new.gamma).pi
    return return_fraction(mdp_new, pi, pi_expert)


def state_only_equilibrium_check(mdp: TabularMDP, pi_expert) -> dict:
    """Is the expert a fixed point of the alternation when f = R(s)?

    With pi = pi_E the expert and generator samples have the same distribution, so dL/dR(s) = 0
    reads sum_a pi_E(a|s) (e^R(s) - pi_E(a|s)) / (e^R(s) + pi_E(a|s)) = 0: one root R*(s) per
    state (the left side increases from -1 to 1 in R), found by bisection. If the soft-optimal
    policy for R* is not pi_E, the expert is not an equilibrium of the state-only form, whatever
    the amount of data. (For the (s, a) forms, f = log pi_E zeroes the gradient and its
    soft-optimal policy is pi_E exactly.) Returns the root, the expert-visitation-weighted total
    variation between that policy and pi_E, and its return fraction."""
    lo, hi = np.full(mdp.n_states, -50.0), np.full(mdp.n_states, 50.0)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        e = np.exp(mid)[:, None]
        up = np.sum(pi_expert * (e - pi_expert) / (e + pi_expert), axis=1) > 0
        hi, lo = np.where(up, mid, hi), np.where(up, lo, mid)
    R_star = 0.5 * (lo + hi)
    pi_star = soft_value_iteration(mdp.P, np.repeat(R_star[:, None], mdp.n_actions, axis=1),
                                   mdp.gamma).pi
    d_E = state_visitation(mdp.P, pi_expert, mdp.rho0, mdp.gamma)
    tv = float(d_E @ (0.5 * np.abs(pi_star - pi_expert).sum(axis=1)))
    try:
        frac = return_fraction(mdp, pi_star, pi_expert)
    except ValueError:  # expert no better than uniform: the fraction is undefined
        frac = float("nan")
    return {"R_star": R_star, "tv_to_expert": tv, "return_fraction": frac}
