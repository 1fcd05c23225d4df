"""Exact numerical checks of the paper's theory (Theorem 1, Proposition 1, Theorems 2 and 3).

Every check returns a list of `Record`s, one per (instance, sub-check): the measured quantity,
the bound it is compared with, their ratio and a verdict. Sub-checks whose `claim` is True test a
statement of the paper ("holds" / "VIOLATED"); `claim=False` records are contrast cases the paper
makes no claim about (verdict "contrast"), reported against the bound we derive for them.

Interpretations where the paper is silent (see docs/tabular.md):
  * R_max = ||R^E||_inf, the true expert-feasible reward (Section 4.3 says ||R||_inf <= R_max).
  * Assumption 1's eps_T = max_t E_{s ~ d_t^E, a ~ pi^E(.|s)} D_TV(T(.|s,a), That(.|s,a)), with
    d_t^E the expert's state distribution at step t from rho0 (t < `assumption_horizon`); the
    alternative "worst case" eps_T = max_{s,a} D_TV.
  * Proposition 1 is checked in the finite-horizon undiscounted setting with tabular R_theta [S, A]
    and a time-indexed tabular potential phi_theta [H + 1, S] (the soft advantage A_t is
    time-dependent there, so f_t = R + E_T[phi_{t+1}] - phi_t needs phi indexed by t to equal it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tabular.mdp import TabularMDP, gridworld, random_mdp, random_transition, total_variation
from tabular.solvers import (
    policy_evaluation,
    soft_value_iteration,
    soft_value_iteration_finite,
    state_visitation_finite,
    value_iteration,
)

# Absolute slack for float round-off when a claimed bound is exactly 0 (or tiny).
NUMERIC_ATOL = 1e-9


@dataclass
class Record:
    check: str  # sub-check name, e.g. "thm2/eps_worst"
    instance: str  # instance id
    measured: float
    bound: float
    ratio: float
    verdict: str  # "holds" | "VIOLATED" | "contrast"
    claim: bool = True  # False: contrast case, no claim by the paper
    eps_T: float = float("nan")
    extra: dict = field(default_factory=dict)


def make_record(check, instance, measured, bound, claim=True, eps_T=float("nan"), atol=NUMERIC_ATOL,
                **extra) -> Record:
    """ratio = measured / bound; a claim holds when measured <= bound + atol (round-off slack)."""
    measured, bound = float(measured), float(bound)
    if bound > 0:
        ratio = measured / bound
    else:
        ratio = 0.0 if measured <= atol else math.inf
    if not claim:
        verdict = "contrast"
    else:
        verdict = "holds" if measured <= bound * (1 + 1e-9) + atol else "VIOLATED"
    return Record(check, instance, measured, bound, ratio, verdict, claim, float(eps_T), extra)


# ---------------------------------------------------------------------------------------------
# Theorem 1: policy invariance of the transition-aware shaping (Section 3, Eq.
# def::transition_reward)
# ---------------------------------------------------------------------------------------------


def potential_shaping(R, P, phi, gamma):
    """Rhat(s, a) = R(s, a) + gamma E_T[phi(s') | s, a] - phi(s) (the paper's shaping)."""
    return R + gamma * (P @ phi) - phi[:, None]


def empirical_model(P, n_samples, rng) -> np.ndarray:
    """That_n(s'|s,a): frequencies of n sampled successors per (s, a). Using it inside
    `potential_shaping` is exactly the sample-based shaping R + gamma phi(s') - phi(s) averaged
    over n sampled s'."""
    S, A, _ = P.shape
    counts = np.zeros_like(P)
    for s in range(S):
        for a in range(A):
            counts[s, a] = rng.multinomial(n_samples, P[s, a] / P[s, a].sum())
    return counts / n_samples


def advantage_gap(P, R, R_shaped, gamma, tol=1e-12) -> float:
    """max_{s,a} |A^soft_R - A^soft_Rshaped| under the true dynamics P."""
    a = soft_value_iteration(P, R, gamma, tol=tol).A
    b = soft_value_iteration(P, R_shaped, gamma, tol=tol).A
    return float(np.max(np.abs(a - b)))


def shaping_error_bound(P, P_model, phi, gamma) -> float:
    """Bound for shaping computed with a wrong model That: the reward moves by
    delta = gamma (That - T) phi with |delta| <= gamma TV(s,a) span(phi); soft Q and V then move by
    at most ||delta|| / (1 - gamma) each, so the advantage by at most 2 ||delta|| / (1 - gamma)."""
    tv = total_variation(P, P_model).max()
    return 2.0 * gamma * tv * float(np.ptp(phi)) / (1.0 - gamma)


def _invariance_tolerance(R, phi, gamma) -> float:
    # Q magnitudes are up to (||R|| + (1 + gamma) ||phi||) / (1 - gamma); allow 1e-10 of that.
    scale = (np.abs(R).max() + (1 + gamma) * np.abs(phi).max()) / (1 - gamma)
    return 1e-10 * max(1.0, scale)


def theorem1_instances(n_random=20, seed=0):
    """(id, mdp, phi) triples: random stochastic MDPs across the stochasticity knob, plus
    adversarial ones (gamma near 1, large potentials, near-deterministic rows, big rewards)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_random):
        S, A = int(rng.integers(2, 30)), int(rng.integers(2, 6))
        gamma = float(rng.choice([0.5, 0.9, 0.95, 0.99]))
        conc = float(rng.choice([0.05, 0.3, 1.0, 10.0]))
        branching = None if rng.random() < 0.5 else int(rng.integers(1, S + 1))
        m = random_mdp(S, A, gamma, branching, conc, seed=int(rng.integers(1 << 31)))
        out.append((f"random{i}(S={S},A={A},g={gamma},c={conc})", m, rng.uniform(-1, 1, S)))
    adversarial = [
        ("gamma0.999", random_mdp(10, 3, 0.999, concentration=0.1, seed=1), 1.0),
        ("phi_scale100", random_mdp(10, 3, 0.9, seed=2), 100.0),
        ("near_deterministic", random_mdp(15, 4, 0.95, concentration=0.01, seed=3), 5.0),
        ("deterministic", random_mdp(15, 4, 0.95, deterministic=True, seed=4), 5.0),
        ("reward_scale50", random_mdp(10, 3, 0.9, seed=5, reward_scale=50.0), 5.0),
        ("gridworld_slip0.3", gridworld(5, 0.3, 0.95), 10.0),
    ]
    for name, m, scale in adversarial:
        out.append((f"adv:{name}", m, scale * rng.uniform(-1, 1, m.n_states)))
    return out


def theorem1_records(instances, shaping=potential_shaping):
    """max |A_R - A_Rhat| with Rhat = shaping(R, P, phi, gamma); the paper claims 0 for the
    potential shaping (Theorem 1). `shaping` is a parameter so a planted wrong shaping can be
    shown to fail."""
    records = []
    for iid, m, phi in instances:
        measured = advantage_gap(m.P, m.R, shaping(m.R, m.P, phi, m.gamma), m.gamma)
        records.append(make_record("thm1/potential_shaping", iid, measured,
                                   _invariance_tolerance(m.R, phi, m.gamma), atol=0.0))
    return records


def theorem1_contrast_records(n_instances=6, seed=0, mixes=(0.01, 0.03, 0.1, 0.3, 1.0),
                              sample_sizes=(1, 4, 16, 64, 256, 1024)):
    """Contrast cases: the same shaping computed with a wrong model That (error against
    TV(T, That)) and estimated from n sampled successors (error against n). Each is reported
    against `shaping_error_bound`, which also holds for the empirical model."""
    rng = np.random.default_rng(seed + 1)
    records = []
    for i in range(n_instances):
        S, A = int(rng.integers(5, 20)), int(rng.integers(2, 5))
        m = random_mdp(S, A, 0.9, concentration=0.5, seed=int(rng.integers(1 << 31)))
        phi = rng.uniform(-5, 5, S)
        other = random_transition(S, A, None, 0.5, rng)
        for lam in mixes:
            P_model = (1 - lam) * m.P + lam * other
            tv = total_variation(m.P, P_model).max()
            measured = advantage_gap(m.P, m.R, potential_shaping(m.R, P_model, phi, m.gamma),
                                     m.gamma)
            records.append(make_record("thm1/wrong_model_contrast", f"mdp{i}/mix{lam}", measured,
                                       shaping_error_bound(m.P, P_model, phi, m.gamma), claim=False,
                                       eps_T=tv, tv_max=tv))
        for n in sample_sizes:
            P_n = empirical_model(m.P, n, rng)
            measured = advantage_gap(m.P, m.R, potential_shaping(m.R, P_n, phi, m.gamma), m.gamma)
            records.append(make_record("thm1/sampled_successors_contrast", f"mdp{i}/n{n}", measured,
                                       shaping_error_bound(m.P, P_n, phi, m.gamma), claim=False,
                                       eps_T=total_variation(m.P, P_n).max(), n_samples=n))
    return records


# ---------------------------------------------------------------------------------------------
# Proposition 1: -2 grad L_disc vs the MCE IRL log-likelihood gradient (Section 4.1, Appendix B)
# ---------------------------------------------------------------------------------------------


def _torch():
    import torch

    return torch


def soft_vi_finite_torch(P, R, H):
    """Differentiable finite-horizon undiscounted soft VI: returns (log_pi [H, S, A], V [H+1,
    S])."""
    torch = _torch()
    S = P.shape[0]
    V = [torch.zeros(S, dtype=R.dtype)]
    log_pi = []
    for _ in range(H):
        Q = R + P @ V[0]
        Vt = torch.logsumexp(Q, dim=-1)
        log_pi.insert(0, Q - Vt[:, None])
        V.insert(0, Vt)
    return torch.stack(log_pi), torch.stack(V)


def occupancy_finite(P, pi, rho0, H) -> np.ndarray:
    """mu[t, s, a] = Pr(s_t = s, a_t = a) under per-step policy pi [H, S, A]."""
    return state_visitation_finite(P, pi, rho0, H)[..., None] * pi


def sample_occupancy(P, pi, rho0, H, n_traj, rng) -> np.ndarray:
    """Empirical mu_hat[t, s, a] from n_traj sampled trajectories (vectorised inverse-CDF)."""
    S, A = pi.shape[1], pi.shape[2]
    mu = np.zeros((H, S, A))
    s = _draw(np.broadcast_to(rho0, (n_traj, S)), rng)
    for t in range(H):
        a = _draw(pi[t, s], rng)
        np.add.at(mu[t], (s, a), 1.0)
        s = _draw(P[s, a], rng)
    return mu / n_traj


def _draw(probs, rng):
    cdf = np.cumsum(probs, axis=-1)
    u = rng.random(probs.shape[0])[:, None] * cdf[:, -1:]
    return np.minimum((u > cdf).sum(axis=-1), probs.shape[1] - 1)


def mce_log_likelihood(P_t, R_theta, mu_E, H):
    """E_{D_exp} sum_t log pi_theta,t(a_t | s_t) (the dynamics terms do not depend on theta):
    the MCE IRL objective of Section 2, with mu_E the expert data's (t, s, a) occupancy."""
    log_pi, _ = soft_vi_finite_torch(P_t, R_theta, H)
    return (mu_E * log_pi).sum()


def discriminator_f(P_t, R_theta, phi_theta, H, stationary=False):
    """f_t(s, a) = R(s, a) + E_T[phi_{t+1}(s') | s, a] - phi_t(s) (Eq. equation::discriminator,
    gamma = 1); with stationary=True the paper's literal form R + E_T[phi(s')] - phi(s)."""
    torch = _torch()
    if stationary:
        f = R_theta + P_t @ phi_theta - phi_theta[:, None]
        return f.unsqueeze(0).expand(H, *f.shape)
    return torch.stack([R_theta + P_t @ phi_theta[t + 1] - phi_theta[t][:, None] for t in range(H)])


def discriminator_loss(f, log_pi_gen, mu_E, mu_gen):
    """L_disc = -E_D[log D] - E_pi[log(1 - D)] with D = e^f / (e^f + pi) (Eq. equation::disc_loss),
    expectations weighted by (t, s, a) occupancies summed over t, the generator pi held fixed."""
    torch = _torch()
    log_norm = torch.logaddexp(f, log_pi_gen)
    log_D = f - log_norm
    log_one_minus_D = log_pi_gen - log_norm
    return -(mu_E * log_D).sum() - (mu_gen * log_one_minus_D).sum()


@dataclass
class Prop1Setting:
    """One Proposition-1 comparison point. phi_mode: "soft_value" (phi_t = V_t, the assumption
    f = soft advantage), "stationary" (paper's stationary phi = V_0), "noisy" (phi_t = V_t +
    noise). n_traj=None: exact expert occupancy (infinite data); else that many sampled
    trajectories. free_terminal: phi_H is a parameter too (else clamped at 0 = V_H).
    through_pi: the generator's pi in D is pi_theta itself, differentiated (contrast)."""

    phi_mode: str = "soft_value"
    n_traj: int | None = None
    noise: float = 0.0
    free_terminal: bool = False
    through_pi: bool = False  # also differentiate L_disc through pi = pi_theta (not the paper's)


def proposition1_gradients(mdp: TabularMDP, R_theta, pi_E, H, setting: Prop1Setting, rng,
                           disc_sign=1.0):
    """Returns (grad L_IRL, -2 grad L_disc) flattened over theta = (R_theta, phi_theta), both by
    autograd in float64, plus the R_theta block size. disc_sign=-1 plants a sign bug (logit -f)."""
    torch = _torch()
    S, A = mdp.n_states, mdp.n_actions
    P_t = torch.tensor(mdp.P)
    mu_E = (occupancy_finite(mdp.P, pi_E, mdp.rho0, H) if setting.n_traj is None
            else sample_occupancy(mdp.P, pi_E, mdp.rho0, H, setting.n_traj, rng))
    mu_E_t = torch.tensor(mu_E)

    R = torch.tensor(R_theta, requires_grad=True)
    grad_irl_R = torch.autograd.grad(mce_log_likelihood(P_t, R, mu_E_t, H), R)[0].numpy()

    # generator: soft-optimal for R_theta (Proposition 1's assumption), held fixed
    _, V_soft, pi_gen = soft_value_iteration_finite(mdp.P, R_theta, H)
    mu_gen = torch.tensor(occupancy_finite(mdp.P, pi_gen, mdp.rho0, H))
    log_pi_gen = torch.log(torch.tensor(pi_gen))
    if setting.phi_mode == "stationary":
        phi0 = V_soft[0].copy()
    elif setting.phi_mode in ("soft_value", "noisy"):
        phi0 = V_soft.copy()  # [H + 1, S], phi_H = V_H = 0
        if setting.phi_mode == "noisy":
            phi0[:H] += setting.noise * rng.standard_normal((H, S))
    else:
        raise ValueError(f"unknown phi_mode {setting.phi_mode!r}")
    R2 = torch.tensor(R_theta, requires_grad=True)
    stationary = setting.phi_mode == "stationary"
    clamp_terminal = not (stationary or setting.free_terminal)
    phi_params = torch.tensor(phi0[:H] if clamp_terminal else phi0, requires_grad=True)
    phi_full = (torch.cat([phi_params, torch.zeros(1, S, dtype=torch.float64)]) if clamp_terminal
                else phi_params)
    if setting.through_pi:
        log_pi_gen = soft_vi_finite_torch(P_t, R2, H)[0]
    f = disc_sign * discriminator_f(P_t, R2, phi_full, H, stationary=stationary)
    loss = discriminator_loss(f, log_pi_gen, mu_E_t, mu_gen)
    gR, gphi = torch.autograd.grad(loss, (R2, phi_params))
    # the MCE likelihood does not depend on phi: its phi-gradient is exactly 0
    g_irl = np.concatenate([grad_irl_R.ravel(), np.zeros(gphi.numel())])
    g_disc = -2.0 * np.concatenate([gR.numpy().ravel(), gphi.numpy().ravel()])
    return g_irl, g_disc, S * A


def relative_error(g, h) -> float:
    return float(np.linalg.norm(g - h) / max(np.linalg.norm(g), 1e-300))


def proposition1_instances(n_random=8, seed=0):
    """(id, mdp, R_theta, pi_E, H): the expert is soft-optimal for a hidden reward, R_theta is the
    current (different) iterate."""
    rng = np.random.default_rng(seed + 2)
    out = []
    for i in range(n_random):
        S, A, H = int(rng.integers(2, 8)), int(rng.integers(2, 4)), int(rng.integers(2, 8))
        conc = float(rng.choice([0.1, 1.0, 10.0]))
        m = random_mdp(S, A, 0.9, concentration=conc, seed=int(rng.integers(1 << 31)),
                       deterministic=bool(i % 4 == 3))
        _, _, pi_E = soft_value_iteration_finite(m.P, rng.uniform(-2, 2, (S, A)), H)
        out.append(
            (f"random{i}(S={S},A={A},H={H},c={conc})", m, rng.uniform(-1, 1, (S, A)), pi_E, H))
    return out


PROP1_TOL = 1e-9


def deterministic_fixed_start(m: TabularMDP) -> TabularMDP:
    """The same MDP made deterministic (each row's most likely successor) with rho0 on state 0."""
    P = np.eye(m.n_states)[m.P.argmax(-1)]
    return TabularMDP(P=P, R=m.R, gamma=m.gamma, rho0=np.eye(m.n_states)[0])


def proposition1_records(instances, seed=0, n_traj_list=(10, 100, 1000, 10000),
                         noise_list=(0.01, 0.1, 1.0), disc_sign=1.0):
    """Relative error ||grad L_IRL - (-2 grad L_disc)|| / ||grad L_IRL|| in each regime:
      prop1/population            claim: exact expert occupancy, phi_t = V_t, phi_H clamped
      prop1/finite_data           claim as the paper states it (expert data = N trajectories)
      prop1/finite_data_det_start claim: N trajectories, deterministic T, a single start state
      prop1/free_terminal_phi     claim with phi_H a free parameter (the paper does not clamp it)
      prop1/stationary_phi        contrast: the paper's stationary phi cannot equal A_t
      prop1/phi_off_soft_value    contrast: phi_t = V_t + noise, assumption f = A violated
      prop1/through_pi            contrast: L_disc differentiated through pi_theta as well
    rel_err_R in `extra` is the same error restricted to the R_theta block.
    """
    rng = np.random.default_rng(seed + 3)
    records = []
    for iid, m, R_theta, pi_E, H in instances:
        def rel(setting, mdp=m, expert=pi_E):
            g, h, nR = proposition1_gradients(mdp, R_theta, expert, H, setting, rng, disc_sign)
            return relative_error(g, h), relative_error(g[:nR], h[:nR])

        err, err_R = rel(Prop1Setting())
        records.append(
            make_record("prop1/population", iid, err, PROP1_TOL, atol=0.0, rel_err_R=err_R))
        for n in n_traj_list:
            err, err_R = rel(Prop1Setting(n_traj=n))
            records.append(make_record("prop1/finite_data", f"{iid}/N{n}", err, PROP1_TOL, atol=0.0,
                                       n_traj=n, rel_err_R=err_R))
        det = deterministic_fixed_start(m)
        err, err_R = rel(Prop1Setting(n_traj=n_traj_list[0]), det)
        records.append(make_record("prop1/finite_data_det_start", f"{iid}/N{n_traj_list[0]}", err,
                                   PROP1_TOL, atol=0.0, rel_err_R=err_R))
        err, err_R = rel(Prop1Setting(through_pi=True))
        records.append(make_record("prop1/through_pi_contrast", iid, err, PROP1_TOL, claim=False,
                                   rel_err_R=err_R))
        err, err_R = rel(Prop1Setting(free_terminal=True))
        records.append(make_record("prop1/free_terminal_phi", iid, err, PROP1_TOL, atol=0.0,
                                   rel_err_R=err_R))
        err, err_R = rel(Prop1Setting(phi_mode="stationary"))
        records.append(
            make_record("prop1/stationary_phi_contrast", iid, err, PROP1_TOL, claim=False,
                                   rel_err_R=err_R))
        for sigma in noise_list:
            err, err_R = rel(Prop1Setting(phi_mode="noisy", noise=sigma))
            records.append(
                make_record("prop1/phi_off_soft_value_contrast", f"{iid}/sigma{sigma}", err,
                                       PROP1_TOL, claim=False, noise=sigma, rel_err_R=err_R))
    return records


# ---------------------------------------------------------------------------------------------
# Theorems 2 and 3: reward and performance error under a model error (Section 4.3, Appendix C)
# ---------------------------------------------------------------------------------------------


def explicit_feasible_reward(P, V, xi, pi_E, gamma):
    """Lemma (explicit feasible reward, Metelli et al. 2021):
    R(s, a) = V(s) - gamma sum_s' T(s'|s,a) V(s') - xi(s, a) 1{pi^E(a|s) = 0}."""
    return V[:, None] - gamma * (P @ V) - xi * (pi_E <= 0)


def feasibility_violation(P, R, pi_E, gamma) -> float:
    """How far pi^E is from optimal for R in P (implicit feasible-set lemma, Ng & Russell 2000):
    max of |Q^pi - V^pi| on the support and of (Q^pi - V^pi)^+ off it. 0 iff pi^E is optimal."""
    V = policy_evaluation(P, R, pi_E, gamma)
    adv = R + gamma * (P @ V) - V[:, None]
    on = np.abs(adv[pi_E > 0]).max(initial=0.0)
    off = np.clip(adv[pi_E <= 0], 0.0, None).max(initial=0.0)
    return float(max(on, off))


def eps_assumption1(P, P_hat, pi_E, rho0, horizon) -> float:
    """Assumption 1: max_t E_{s ~ d_t^E} E_{a ~ pi^E(.|s)} D_TV(T(.|s,a), That(.|s,a))."""
    d = state_visitation_finite(P, pi_E, rho0, horizon)
    per_state = (pi_E * total_variation(P, P_hat)).sum(-1)
    return float((d @ per_state).max())


def eps_worst(P, P_hat) -> float:
    return float(total_variation(P, P_hat).max())


def theorem2_bound(gamma, n_states, eps, R_max):
    """gamma / (1 - gamma) |S| eps_T R_max (Theorem 2)."""
    return gamma / (1 - gamma) * n_states * eps * R_max


def theorem3_bound(gamma, n_states, eps, R_max):
    """eps_T [gamma / (1 - gamma)^2 R_max + (1 + gamma) / (1 - gamma)^2 R_max |S|] (Theorem 3)."""
    return eps * R_max * (gamma + (1 + gamma) * n_states) / (1 - gamma) ** 2


def lemma_same_policy_bound(gamma, n_states, eps, R_max):
    """eps_T (1 + gamma) / (1 - gamma)^2 R_max |S| (Appendix C lemma, same policy, two MDPs)."""
    return eps * (1 + gamma) * R_max * n_states / (1 - gamma) ** 2


@dataclass
class FeasibleInstance:
    """An IRL pair (T, pi^E) and a model That, with the Lemma's (V, xi) defining R^E and Rhat^E."""

    iid: str
    P: np.ndarray
    P_hat: np.ndarray
    pi_E: np.ndarray
    V: np.ndarray
    xi: np.ndarray
    gamma: float
    rho0: np.ndarray
    family: str = "random"


def random_expert(n_states, n_actions, rng, stochastic=False):
    pi = np.eye(n_actions)[rng.integers(n_actions, size=n_states)]
    if stochastic:
        # a second action in the support of some states, with random weight
        second = np.eye(n_actions)[rng.integers(n_actions, size=n_states)]
        w = rng.uniform(0.2, 0.8, (n_states, 1)) * (rng.random((n_states, 1)) < 0.5)
        pi = (1 - w) * pi + w * second
    return pi


def mixed_model(P, lam, rng, concentration=0.5):
    """That = (1 - lam) T + lam T', T' a random transition: TV(T, That) = lam TV(T, T')."""
    other = random_transition(P.shape[0], P.shape[1], None, concentration, rng)
    return (1 - lam) * P + lam * other


def feasible_instances(n_random=30, seed=0, mixes=(0.003, 0.01, 0.03, 0.1, 0.3, 1.0)):
    """Random stochastic IRL problems over the stochasticity knob and an eps_T sweep (family
    "sweep"), plus adversarial constructions:
      tight_two_state: |S| = 2, T and That disagree completely on one pair, V = +-R_max/(1-gamma):
                       Theorem 2's bound is attained (ratio 1).
      off_support:     That = T on the expert's actions, wrong elsewhere, That chosen to make a
                       non-expert action look good: Assumption 1's eps_T is 0, errors are not.
      unvisited:       model wrong only in states the expert never reaches from rho0.
    """
    rng = np.random.default_rng(seed + 4)
    out = []
    for i in range(n_random):
        S, A = int(rng.integers(2, 12)), int(rng.integers(2, 5))
        gamma = float(rng.choice([0.5, 0.9, 0.99]))
        conc = float(rng.choice([0.1, 1.0, 10.0]))
        m = random_mdp(S, A, gamma, concentration=conc, seed=int(rng.integers(1 << 31)),
                       deterministic=bool(i % 5 == 4))
        pi_E = random_expert(S, A, rng, stochastic=bool(i % 3 == 2))
        V = rng.uniform(-1, 1, S) / (1 - gamma)
        xi = rng.uniform(0, 1, (S, A))
        lam = float(mixes[i % len(mixes)])
        out.append(FeasibleInstance(f"sweep{i}(S={S},A={A},g={gamma},c={conc},mix={lam})", m.P,
                                    mixed_model(m.P, lam, rng), pi_E, V, xi, gamma, m.rho0,
                                    "sweep"))
    for gamma in (0.5, 0.9, 0.99):
        out.append(tight_two_state(gamma))
        out.append(off_support_instance(gamma, rng))
        out.append(unvisited_instance(gamma, rng))
    return out


def tight_two_state(gamma, c=1.0) -> FeasibleInstance:
    """State 0 has V = +c/(1-gamma), state 1 V = -c/(1-gamma), both absorbing under the expert's
    action 0. Action 1 in state 0 also stays under T, but That sends it to state 1 (TV = 1).
    R^E is bounded by c (xi = 0 keeps R^E(0, 1) = c); the reward gap is 2 gamma c / (1 - gamma)."""
    P = np.zeros((2, 2, 2))
    P[0, :, 0] = 1.0
    P[1, :, 1] = 1.0
    P_hat = P.copy()
    P_hat[0, 1] = [0.0, 1.0]
    pi_E = np.array([[1.0, 0.0], [1.0, 0.0]])
    V = np.array([c, -c]) / (1 - gamma)
    xi = np.zeros((2, 2))
    return FeasibleInstance(f"adv:tight_two_state(g={gamma})", P, P_hat, pi_E, V, xi, gamma,
                            np.array([0.5, 0.5]), "tight_two_state")


def off_support_instance(gamma, rng, S=6, A=3) -> FeasibleInstance:
    """Model exact on the expert's actions; on every other action That jumps to the worst state
    (min V) while T goes to the best one. The non-expert actions cost xi = gamma span(V) / 2 under
    R^E, but look gamma span(V) better under Rhat^E, so Rhat^E makes them optimal in the true MDP
    and the deployed policy loses xi per step."""
    P = random_transition(S, A, None, 0.5, rng)
    pi_E = np.eye(A)[rng.integers(A, size=S)]
    V = rng.uniform(-1, 1, S) / (1 - gamma)
    best, worst = int(np.argmax(V)), int(np.argmin(V))
    P_hat = P.copy()
    off = pi_E <= 0
    P[off] = np.eye(S)[best]
    P_hat[off] = np.eye(S)[worst]
    xi = np.full((S, A), 0.5 * gamma * (V[best] - V[worst]))
    return FeasibleInstance(f"adv:off_support(g={gamma})", P, P_hat, pi_E, V, xi, gamma,
                            np.full(S, 1.0 / S), "off_support")


def unvisited_instance(gamma, rng, S=6, A=2) -> FeasibleInstance:
    """rho0 on state 0, which the expert never leaves under T; That is wrong for all actions in
    the other (never visited) states."""
    P = random_transition(S, A, None, 0.5, rng)
    pi_E = np.eye(A)[rng.integers(A, size=S)]
    P[0, pi_E[0] > 0] = np.eye(S)[0]
    P_hat = P.copy()
    P_hat[1:] = random_transition(S, A, 1, 1.0, rng)[1:]
    V = rng.uniform(-1, 1, S) / (1 - gamma)
    xi = rng.uniform(0, 1, (S, A))
    rho0 = np.eye(S)[0]
    return FeasibleInstance(f"adv:unvisited(g={gamma})", P, P_hat, pi_E, V, xi, gamma, rho0,
                            "unvisited")


def assumption_horizon(gamma) -> int:
    """Steps over which Assumption 1's max_t is taken: long enough for gamma^t < 1e-3."""
    return int(min(2000, math.ceil(math.log(1e-3) / math.log(gamma)) + 1)) if gamma > 0 else 1


def optimal_policy(P, R, gamma) -> np.ndarray:
    """Hard-optimal deterministic policy by exact (Howard) policy iteration."""
    return value_iteration(P, R, gamma, tol=1e-12, method="policy_iteration")[2]


def theorem23_records(instances, reward_hat_fn=explicit_feasible_reward, model_policy_fn=None):
    """For each instance: R^E (true T), Rhat^E (model That) with the same (V, xi), and
      thm2/expert_feasible_in_model  claim: pi^E optimal for Rhat^E in That (measured: violation)
      thm2/eps_assumption1           ||R^E - Rhat^E|| vs Theorem 2 with Assumption 1's eps_T
      thm2/eps_worst                 same with eps_T = max_{s,a} TV
                                     (both test the proof's construction; the theorem's own
                                     existential claim is `theorem2_as_stated_records`)
      thm3/stated_{eps}              ||V^{pi*}_{T,R^E} - V^{pihat*}_{That,Rhat^E}|| vs Theorem 3
      thm3/practical_gap_{eps}       ||V^{pi*}_{T,R^E} - V^{pitilde}_{T,R^E}||, pitilde optimal for
                                     Rhat^E in the true T (what is deployed after learning Rhat)
      thm3/lemma_same_policy_{eps}   ||V^pi_{T,R^E} - V^pi_{That,Rhat^E}|| for a random pi vs the
                                     Appendix C lemma
    `reward_hat_fn` and `model_policy_fn` are parameters so planted bugs can be shown to fail.
    """
    records = []
    for k, inst in enumerate(instances):
        P, P_hat, pi_E, g = inst.P, inst.P_hat, inst.pi_E, inst.gamma
        S = P.shape[0]
        R_E = explicit_feasible_reward(P, inst.V, inst.xi, pi_E, g)
        R_hat = reward_hat_fn(P_hat, inst.V, inst.xi, pi_E, g)
        R_max = float(np.abs(R_E).max())
        eps = {"eps_assumption1": eps_assumption1(P, P_hat, pi_E, inst.rho0, assumption_horizon(g)),
               "eps_worst": eps_worst(P, P_hat)}
        scale = max(1.0, float(np.abs(inst.V).max()))
        tag = dict(family=inst.family, gamma=g, n_states=S)

        records.append(make_record("thm2/expert_feasible_in_model", inst.iid,
                                   feasibility_violation(P_hat, R_hat, pi_E, g), 0.0,
                                   atol=1e-9 * scale, **tag))
        reward_gap = float(np.abs(R_E - R_hat).max())
        V_star = policy_evaluation(P, R_E, pi_E, g)
        pi_hat = (model_policy_fn or optimal_policy)(P_hat, R_hat, g)
        stated_gap = float(np.abs(V_star - policy_evaluation(P_hat, R_hat, pi_hat, g)).max())
        pi_tilde = optimal_policy(P, R_hat, g)
        practical_gap = float(np.abs(V_star - policy_evaluation(P, R_E, pi_tilde, g)).max())
        pi_rand = np.random.default_rng(k).dirichlet(np.ones(P.shape[1]), size=S)
        lemma_gap = float(np.abs(policy_evaluation(P, R_E, pi_rand, g)
                                 - policy_evaluation(P_hat, R_hat, pi_rand, g)).max())
        atol = 1e-9 * scale
        for name, e in eps.items():
            records.append(make_record(f"thm2/{name}", inst.iid, reward_gap,
                                       theorem2_bound(g, S, e, R_max), eps_T=e, atol=atol, **tag))
            b3 = theorem3_bound(g, S, e, R_max)
            records.append(make_record(f"thm3/stated_{name}", inst.iid, stated_gap, b3, eps_T=e,
                                       atol=atol, **tag))
            records.append(make_record(f"thm3/practical_gap_{name}", inst.iid, practical_gap, b3,
                                       eps_T=e, atol=atol, **tag))
            records.append(make_record(f"thm3/lemma_same_policy_{name}", inst.iid, lemma_gap,
                                       lemma_same_policy_bound(g, S, e, R_max), eps_T=e, atol=atol,
                                       **tag))
    return records


def theorem2_min_distance(P_hat, R_E, pi_E, gamma):
    """Theorem 2's own quantity: min over Rhat in the model's feasible set of ||R^E - Rhat||_inf.

    By the explicit-form Lemma under That, the set is {V - gamma That V - xi 1{pi^E = 0}: V free,
    xi >= 0} (`explicit_feasible_reward`), so the minimum is a linear programme over (V, xi, t):
    minimise t subject to -t <= R^E(s, a) - Rhat(s, a) <= t for every (s, a). Returns
    (distance, Rhat, objective): Rhat is rebuilt from the solver's (V, xi) with xi clipped at 0, so
    it lies in the feasible set exactly, and the distance is measured on it (an attained value);
    objective is the solver's optimum t."""
    from scipy.optimize import linprog

    S, A = R_E.shape
    off = (pi_E <= 0).ravel()
    K = int(off.sum())
    # Rhat (flattened over (s, a)) = M_V V + M_xi xi
    M_V = (np.eye(S)[:, None, :] - gamma * P_hat).reshape(S * A, S)
    M_xi = np.zeros((S * A, K))
    M_xi[np.flatnonzero(off), np.arange(K)] = -1.0
    M = np.hstack([M_V, M_xi])
    ones = np.ones((S * A, 1))
    r = R_E.ravel()
    res = linprog(np.eye(S + K + 1)[-1],
                  A_ub=np.vstack([np.hstack([M, -ones]), np.hstack([-M, -ones])]),
                  b_ub=np.concatenate([r, -r]),
                  bounds=[(None, None)] * S + [(0, None)] * (K + 1), method="highs")
    if res.status != 0:
        raise RuntimeError(f"Theorem 2 LP: {res.message}")
    V = res.x[:S]
    xi = np.zeros(S * A)
    xi[off] = np.clip(res.x[S:S + K], 0.0, None)
    R_hat = explicit_feasible_reward(P_hat, V, xi.reshape(S, A), pi_E, gamma)
    return float(np.abs(R_E - R_hat).max()), R_hat, float(res.fun)


def theorem2_as_stated_records(instances):
    """thm2/as_stated, one per instance: Theorem 2 as the paper states it. It says that for R^E
    there EXISTS a feasible Rhat^E under That within the bound; the thm2/eps_* records test only
    the proof's construction (Rhat^E with the same V and xi), which is one such Rhat.
      measured: the minimum over the model's feasible set (`theorem2_min_distance`);
      bound:    Theorem 2 with Assumption 1's eps_T (the paper's definition), R_max = ||R^E||;
    so VIOLATED means that no reward feasible under That is within the bound (the theorem fails),
    and "holds" means that one is. extra: the construction's distance; eps_T worst case and its
    bound (always met: minimum <= construction <= that bound); practical_gap_lp_rhat, the true-T
    value loss ||V^{pi*}_{T,R^E} - V^{pitilde}_{T,R^E}|| of pitilde optimal in T for the LP's Rhat.
    """
    records = []
    for inst in instances:
        P, P_hat, pi_E, g = inst.P, inst.P_hat, inst.pi_E, inst.gamma
        S = P.shape[0]
        R_E = explicit_feasible_reward(P, inst.V, inst.xi, pi_E, g)
        R_max = float(np.abs(R_E).max())
        construction = float(np.abs(R_E - explicit_feasible_reward(P_hat, inst.V, inst.xi, pi_E,
                                                                   g)).max())
        distance, R_hat, _ = theorem2_min_distance(P_hat, R_E, pi_E, g)
        e1 = eps_assumption1(P, P_hat, pi_E, inst.rho0, assumption_horizon(g))
        ew = eps_worst(P, P_hat)
        V_star = policy_evaluation(P, R_E, pi_E, g)
        pi_tilde = optimal_policy(P, R_hat, g)
        gap = float(np.abs(V_star - policy_evaluation(P, R_E, pi_tilde, g)).max())
        records.append(make_record("thm2/as_stated", inst.iid, distance,
                                   theorem2_bound(g, S, e1, R_max), eps_T=e1,
                                   atol=1e-9 * max(1.0, float(np.abs(inst.V).max())),
                                   family=inst.family, gamma=g, n_states=S,
                                   construction=construction, eps_worst=ew,
                                   bound_eps_worst=theorem2_bound(g, S, ew, R_max),
                                   practical_gap_lp_rhat=gap))
    return records


def search_violations(n_trials=300, seed=0, n_refine=150):
    """Deliberate search for the largest ratio measured / bound in Theorems 2 and 3 (worst-case
    eps_T, where the paper's bounds should hold) over tiny IRL problems (|S| in {2, 3}, A = 2),
    with near-deterministic Dirichlet rows so TV can approach 1: random sampling then a local
    random-perturbation hill climb from the best point. Returns records for the best found."""
    rng = np.random.default_rng(seed + 5)
    keys = ("thm2/eps_worst", "thm3/practical_gap_eps_worst", "thm3/lemma_same_policy_eps_worst")

    def sample():
        S = int(rng.integers(2, 4))
        g = float(rng.choice([0.5, 0.9, 0.99]))
        P = random_transition(S, 2, None, 0.05, rng)
        return FeasibleInstance("search", P, random_transition(S, 2, None, 0.05, rng),
                                np.eye(2)[rng.integers(2, size=S)], rng.uniform(-1, 1, S) / (1 - g),
                                rng.uniform(0, 0.2, (S, 2)), g, np.full(S, 1.0 / S), "search")

    def perturb(inst):
        def jitter(P):
            Q = np.clip(P + 0.1 * rng.standard_normal(P.shape) * rng.random(), 1e-12, None)
            return Q / Q.sum(-1, keepdims=True)

        V = inst.V + 0.1 * np.abs(inst.V).max() * rng.standard_normal(inst.V.shape)
        xi = np.clip(inst.xi + 0.02 * rng.standard_normal(inst.xi.shape), 0.0, None)
        return FeasibleInstance("search", jitter(inst.P), jitter(inst.P_hat), inst.pi_E, V, xi,
                                inst.gamma, inst.rho0, "search")

    def ratios(inst):
        recs = {r.check: r for r in theorem23_records([inst])}
        return {k: recs[k].ratio for k in keys}

    best = {k: (-1.0, None) for k in keys}
    for _ in range(n_trials):
        inst = sample()
        for k, v in ratios(inst).items():
            if v > best[k][0]:
                best[k] = (v, inst)
    out = []
    for k in keys:
        ratio, inst = best[k]
        for _ in range(n_refine):
            cand = perturb(inst)
            v = ratios(cand)[k]
            if v > ratio:
                ratio, inst = v, cand
        rec = next(r for r in theorem23_records([inst]) if r.check == k)
        rec.check = f"{k}/search"
        rec.instance = f"search(S={inst.P.shape[0]},g={inst.gamma})"
        out.append(rec)
    return out


def eps_sweep_instances(seed=0, lams=tuple(np.geomspace(1e-3, 1.0, 10)), S=10, A=3, gamma=0.9,
                        off_support_only=False, on_support_fraction=1e-3):
    """One base IRL problem and That = (1 - lam) T + lam T' over lam, for the plots of measured
    vs bound over eps_T. off_support_only=True mixes T' into the expert's own actions with weight
    on_support_fraction * lam only: almost all of the model error sits on actions the expert never
    takes, which Assumption 1's eps_T does not see."""
    rng = np.random.default_rng(seed + 6)
    P = random_transition(S, A, None, 0.5, rng)
    other = random_transition(S, A, None, 0.5, rng)
    pi_E = random_expert(S, A, rng)
    V = rng.uniform(-1, 1, S) / (1 - gamma)
    xi = rng.uniform(0, 0.1, (S, A))
    family = "sweep_off_support" if off_support_only else "sweep"
    out = []
    for lam in lams:
        w = np.where(pi_E > 0, on_support_fraction * lam, lam)[...,
                                                               None] if off_support_only else lam
        out.append(FeasibleInstance(f"{family}(lam={lam:.3g})", P, (1 - w) * P + w * other, pi_E, V,
                                    xi, gamma, np.full(S, 1.0 / S), family))
    return out
