"""Exact tabular solvers: soft (maximum-entropy) and hard value iteration, policy evaluation by a
linear solve, and state / state-action visitation distributions.

Soft Bellman equations as in the paper's preliminaries (Section 2, "Soft Value Iteration"):
  V(s) = log sum_a exp Q(s, a),  Q(s, a) = R(s, a) + gamma E_T[V(s') | s, a],
  pi(a|s) = exp(Q(s, a) - V(s)),  A(s, a) = Q(s, a) - V(s)  (so the soft advantage is log pi).

Arrays may carry a leading batch dimension: P [B, S, A, S], R [B, S, A], pi [B, S, A],
rho0 [B, S] (or unbatched [S, A, S] etc.); batch shapes must match.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tabular.mdp import (
    validate_distribution,
    validate_gamma,
    validate_horizon,
    validate_policy,
    validate_reward,
    validate_transition,
)


@dataclass
class SoftVIResult:
    Q: np.ndarray  # [..., S, A] soft Q
    V: np.ndarray  # [..., S] soft V = logsumexp_a Q
    pi: np.ndarray  # [..., S, A] soft-optimal policy exp(Q - V)
    A: np.ndarray  # [..., S, A] soft advantage Q - V = log pi
    iterations: int
    # ||T V_k - V_k||_inf of the last iterate V_k; the returned V = T V_k, and Q, pi,
    residual: float
    # A are computed from that same step, so they are mutually consistent


def logsumexp(x: np.ndarray, axis: int = -1) -> np.ndarray:
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    return np.squeeze(m, axis=axis) + np.log(np.sum(np.exp(x - m), axis=axis))


def _check_P_R(P, R):
    P = validate_transition(P)
    R = validate_reward(R, P.shape[-1], P.shape[-2], batch_shape=P.shape[:-3])
    return P, R


def _expect_next(P: np.ndarray, V: np.ndarray) -> np.ndarray:
    """E_T[V(s') | s, a] = sum_s' T(s'|s,a) V(s'), shape [..., S, A]."""
    S, A = P.shape[-1], P.shape[-2]
    # reshape to [..., S*A, S] so the product is one BLAS matrix-vector call per instance
    flat = P.reshape(P.shape[:-3] + (S * A, S))
    return (flat @ V[..., :, None]).reshape(P.shape[:-1])


def soft_q_from_v(P, R, V, gamma) -> np.ndarray:
    """Q(s, a) = R(s, a) + gamma E_T[V(s')] (Section 2, soft VI)."""
    return R + gamma * _expect_next(P, V)


def soft_bellman(P, R, V, gamma):
    """One application of the soft Bellman operator: returns (Q, logsumexp_a Q)."""
    Q = soft_q_from_v(P, R, V, gamma)
    return Q, logsumexp(Q, axis=-1)


def policy_transition(P, pi) -> np.ndarray:
    """P_pi[s, s'] = sum_a pi(a|s) T(s'|s,a), shape [..., S, S]."""
    return (pi[..., :, None, :] @ P)[..., 0, :]


def policy_entropy(pi) -> np.ndarray:
    """H(pi(.|s)) = -sum_a pi log pi with 0 log 0 = 0, shape [..., S]."""
    pi = np.asarray(pi)
    with np.errstate(divide="ignore", invalid="ignore"):
        plogp = np.where(pi > 0, pi * np.log(np.where(pi > 0, pi, 1.0)), 0.0)
    return -plogp.sum(axis=-1)


def _solve_evaluation(P_pi, r_pi, gamma) -> np.ndarray:
    """Solve (I - gamma P_pi) V = r_pi exactly (batched)."""
    S = P_pi.shape[-1]
    M = np.eye(S) - gamma * P_pi
    return np.linalg.solve(M, r_pi[..., None])[..., 0]


def policy_evaluation(P, R, pi, gamma) -> np.ndarray:
    """V^pi = (I - gamma P_pi)^{-1} r_pi, the entropy-free discounted value (exact linear solve)."""
    P, R = _check_P_R(P, R)
    gamma = validate_gamma(gamma)
    pi = validate_policy(pi, P.shape[-1], P.shape[-2])
    return _solve_evaluation(policy_transition(P, pi), np.sum(pi * R, axis=-1), gamma)


def soft_policy_evaluation(P, R, pi, gamma) -> np.ndarray:
    """Soft value of pi: the reward gets the entropy bonus -log pi(a|s), i.e.
    V = (I - gamma P_pi)^{-1} (r_pi + H(pi))."""
    P, R = _check_P_R(P, R)
    gamma = validate_gamma(gamma)
    pi = validate_policy(pi, P.shape[-1], P.shape[-2])
    r_pi = np.sum(pi * R, axis=-1) + policy_entropy(pi)
    return _solve_evaluation(policy_transition(P, pi), r_pi, gamma)


def _result(P, R, V, gamma, iterations) -> SoftVIResult:
    Q, V_next = soft_bellman(P, R, V, gamma)
    residual = float(np.max(np.abs(V_next - V)))
    A = Q - V_next[..., None]
    return SoftVIResult(Q=Q, V=V_next, pi=np.exp(A), A=A, iterations=iterations, residual=residual)


def _soft_vi_loop(P, R, gamma, tol, max_iter):
    """The plain reference loop V <- logsumexp(R + gamma P V), from V = 0."""
    V = np.zeros(P.shape[:-2])
    for it in range(1, max_iter + 1):
        _, V_new = soft_bellman(P, R, V, gamma)
        delta = np.max(np.abs(V_new - V))
        V = V_new
        if delta < tol:
            return V, it
    return V, max_iter


def _soft_pi_loop(P, R, gamma, tol, max_iter):
    """Soft policy iteration: pi_k = softmax(Q_k); V_{k+1} = exact soft value of pi_k.

    Convergence guarantee: soft policy improvement (Haarnoja et al. 2018, Lemma 2) makes V_k
    monotone non-decreasing and bounded by V*, and the iteration is Newton's method on the soft
    Bellman equation, so it converges (locally quadratically). The stopping test is the same
    sup-norm Bellman residual as the plain loop.
    """
    V = np.zeros(P.shape[:-2])
    best, stalled = np.inf, 0
    for it in range(1, max_iter + 1):
        Q, V_next = soft_bellman(P, R, V, gamma)
        residual = np.max(np.abs(V_next - V))
        if residual < tol:
            return V, it
        # Newton steps stop shrinking the residual once it reaches float round-off of |V|
        # (e.g. tol far below 1e-16 * R_max / (1 - gamma)): return then, with the residual reported.
        stalled = stalled + 1 if residual >= best else 0
        best = min(best, residual)
        if stalled >= 3:
            return V, it
        log_pi = Q - V_next[..., None]
        pi = np.exp(log_pi)
        r_pi = np.sum(pi * (R - log_pi), axis=-1)
        V = _solve_evaluation(policy_transition(P, pi), r_pi, gamma)
    return V, max_iter


def soft_value_iteration(
    P, R, gamma, tol=1e-10, max_iter=100_000, method="policy_iteration"
) -> SoftVIResult:
    """Discounted soft VI (Section 2). method="policy_iteration" (default, fast: soft policy
    iteration with exact linear solves) or "value_iteration" (the plain reference loop).
    Returns Q, V, pi, soft advantage A, iterations and the final residual ||T V - V||_inf."""
    P, R = _check_P_R(P, R)
    gamma = validate_gamma(gamma)
    if tol <= 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    if method == "policy_iteration":
        V, it = _soft_pi_loop(P, R, gamma, tol, max_iter)
    elif method == "value_iteration":
        V, it = _soft_vi_loop(P, R, gamma, tol, max_iter)
    else:
        raise ValueError(f"method must be 'policy_iteration' or 'value_iteration', got {method!r}")
    return _result(P, R, V, gamma, it)


def soft_value_iteration_finite(P, R, horizon):
    """Undiscounted finite-horizon soft VI (the setting of Proposition 1), backwards from V[H] = 0:
    Q[t] = R + E_T[V[t+1]], V[t] = logsumexp_a Q[t], pi[t] = exp(Q[t] - V[t]).
    Returns (Q [H, S, A], V [H+1, S], pi [H, S, A]) (with any batch dims leading)."""
    P, R = _check_P_R(P, R)
    H = validate_horizon(horizon)
    batch = P.shape[:-3]
    S, A = P.shape[-1], P.shape[-2]
    Q = np.zeros(batch + (H, S, A))
    V = np.zeros(batch + (H + 1, S))
    for t in range(H - 1, -1, -1):
        Q[..., t, :, :] = R + _expect_next(P, V[..., t + 1, :])
        V[..., t, :] = logsumexp(Q[..., t, :, :], axis=-1)
    pi = np.exp(Q - V[..., :H, :, None])
    return Q, V, pi


def value_iteration(P, R, gamma, tol=1e-10, max_iter=100_000, method="value_iteration"):
    """Hard (unregularised) optimal control. method="value_iteration": V <- max_a (R + gamma E_T V)
    until the sup-norm residual is below tol; method="policy_iteration": Howard's policy
    iteration with exact linear solves (finite, exact up to ties within tol * max(1, |V|)).
    Returns (Q, V, pi_greedy) with pi_greedy one-hot on the first maximising action."""
    P, R = _check_P_R(P, R)
    gamma = validate_gamma(gamma)
    if method == "policy_iteration":
        return _hard_policy_iteration(P, R, gamma, tol, max_iter)
    if method != "value_iteration":
        raise ValueError(f"method must be 'policy_iteration' or 'value_iteration', got {method!r}")
    V = np.zeros(P.shape[:-2])
    for _ in range(max_iter):
        V_new = soft_q_from_v(P, R, V, gamma).max(axis=-1)
        delta = np.max(np.abs(V_new - V))
        V = V_new
        if delta < tol:
            break
    Q = soft_q_from_v(P, R, V, gamma)
    pi = greedy_policy(Q)
    return Q, Q.max(axis=-1), pi


def _hard_policy_iteration(P, R, gamma, tol, max_iter):
    pi = greedy_policy(R)
    for _ in range(max_iter):
        V = _solve_evaluation(policy_transition(P, pi), np.sum(pi * R, axis=-1), gamma)
        Q = soft_q_from_v(P, R, V, gamma)
        # switch only on a strict improvement, so ties cannot make the policy cycle
        slack = tol * np.maximum(1.0, np.abs(V).max(axis=-1, keepdims=True))
        improve = Q.max(axis=-1) > np.sum(Q * pi, axis=-1) + slack
        if not improve.any():
            break
        pi = np.where(improve[..., None], greedy_policy(Q), pi)
    return Q, V, pi


def greedy_policy(Q) -> np.ndarray:
    Q = np.asarray(Q)
    return np.eye(Q.shape[-1])[np.argmax(Q, axis=-1)]


def state_visitation(P, pi, rho0, gamma) -> np.ndarray:
    """Normalised discounted visitation d(s) = (1 - gamma) sum_t gamma^t Pr(s_t = s), i.e.
    d = (1 - gamma) (I - gamma P_pi^T)^{-1} rho0; sums to 1."""
    P = validate_transition(P)
    gamma = validate_gamma(gamma)
    S = P.shape[-1]
    pi = validate_policy(pi, S, P.shape[-2])
    rho0 = validate_distribution(rho0, S)
    P_pi = policy_transition(P, pi)
    M = np.eye(S) - gamma * np.swapaxes(P_pi, -1, -2)
    rho0 = np.broadcast_to(rho0, P_pi.shape[:-1])
    return (1.0 - gamma) * np.linalg.solve(M, rho0[..., None])[..., 0]


def state_action_visitation(P, pi, rho0, gamma) -> np.ndarray:
    """d(s, a) = d(s) pi(a|s) with d from `state_visitation`; sums to 1."""
    return state_visitation(P, pi, rho0, gamma)[..., None] * np.asarray(pi, dtype=float)


def state_visitation_finite(P, pi, rho0, horizon) -> np.ndarray:
    """Pr(s_t = s) for t = 0..H-1, shape [H, S]. pi may be stationary [S, A] or per-step [H, S, A].
    Unbatched P only."""
    P = validate_transition(P)
    if P.ndim != 3:
        raise ValueError("state_visitation_finite takes one MDP, P must be [S, A, S], got "
                         f"{P.shape}")
    H = validate_horizon(horizon)
    S, A = P.shape[0], P.shape[1]
    pi = np.asarray(pi, dtype=float)
    if pi.ndim == 2:
        pi = np.broadcast_to(pi, (H, S, A))
    if pi.shape != (H, S, A):
        raise ValueError(f"policy pi must be [S, A] or [H={H}, S, A], got {pi.shape}")
    validate_policy(pi, S, A)
    d = np.zeros((H, S))
    d[0] = validate_distribution(rho0, S)
    for t in range(H - 1):
        d[t + 1] = d[t] @ policy_transition(P, pi[t])
    return d
