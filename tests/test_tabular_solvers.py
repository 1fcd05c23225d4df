"""Exact solvers of `tabular/`: closed forms, brute-force enumeration, reference loops, bad
input."""

import itertools

import numpy as np
import pytest

from tabular.mdp import (
    TabularMDP,
    gridworld,
    random_mdp,
    total_variation,
    validate_gamma,
    validate_transition,
)
from tabular.solvers import (
    logsumexp,
    policy_evaluation,
    soft_policy_evaluation,
    soft_value_iteration,
    soft_value_iteration_finite,
    state_action_visitation,
    state_visitation,
    state_visitation_finite,
    value_iteration,
)


def two_state_closed_form(R, gamma=0.5):
    """State 1 absorbing under both actions; in state 0 action 0 stays, action 1 moves to 1.
    V1 = lse(R[1]) / (1 - gamma); with gamma = 1/2 and x = exp(V0) the soft Bellman equation is
    x = e^{R00} sqrt(x) + e^{R01 + V1 / 2}, a quadratic in sqrt(x)."""
    assert gamma == 0.5
    V1 = logsumexp(R[1]) / (1 - gamma)
    a, b = np.exp(R[0, 0]), np.exp(R[0, 1] + gamma * V1)
    y = (a + np.sqrt(a * a + 4 * b)) / 2
    return np.array([2 * np.log(y), V1])


TWO_STATE_P = np.array([[[1.0, 0.0], [0.0, 1.0]], [[0.0, 1.0], [0.0, 1.0]]])


@pytest.mark.parametrize("method", ["policy_iteration", "value_iteration"])
def test_soft_vi_two_state_closed_form(method):
    R = np.array([[0.3, -0.7], [1.1, 0.2]])
    res = soft_value_iteration(TWO_STATE_P, R, 0.5, tol=1e-13, method=method)
    np.testing.assert_allclose(res.V, two_state_closed_form(R), atol=1e-11)
    np.testing.assert_allclose(res.pi.sum(-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(res.A, np.log(res.pi), atol=1e-12)
    assert res.residual < 1e-13


def test_closed_form_check_can_fail():
    # planted: a different reward must not match the closed form of the original one
    R = np.array([[0.3, -0.7], [1.1, 0.2]])
    res = soft_value_iteration(TWO_STATE_P, R + np.array([[0.0, 0.5], [0.0, 0.0]]), 0.5)
    assert np.max(np.abs(res.V - two_state_closed_form(R))) > 1e-3


def enumerate_soft_objective(P, R, pi, rho0, H):
    """Brute force over all (s_0, a_0, ..., s_{H-1}, a_{H-1}) of E[sum_t R - log pi_t]; also the
    state marginals Pr(s_t = s)."""
    S, A = R.shape
    total, marg = 0.0, np.zeros((H, S))
    for states in itertools.product(range(S), repeat=H):
        for actions in itertools.product(range(A), repeat=H):
            p, ret = rho0[states[0]], 0.0
            for t in range(H):
                s, a = states[t], actions[t]
                p *= pi[t, s, a]
                ret += R[s, a] - np.log(pi[t, s, a])
                if t + 1 < H:
                    p *= P[s, a, states[t + 1]]
            total += p * ret
            for t in range(H):
                marg[t, states[t]] += p
    return total, marg


def test_finite_soft_vi_against_enumeration():
    m = random_mdp(3, 2, seed=4)
    H = 3
    Q, V, pi = soft_value_iteration_finite(m.P, m.R, H)
    assert Q.shape == (H, 3, 2) and V.shape == (H + 1, 3) and pi.shape == (H, 3, 2)
    np.testing.assert_allclose(V[H], 0.0)
    objective, marg = enumerate_soft_objective(m.P, m.R, pi, m.rho0, H)
    # the soft value is the entropy-regularised return of the soft-optimal policy
    np.testing.assert_allclose(objective, m.rho0 @ V[0], atol=1e-12)
    np.testing.assert_allclose(state_visitation_finite(m.P, pi, m.rho0, H), marg, atol=1e-12)
    # and no other policy does better: soft optimality against random policies
    rng = np.random.default_rng(0)
    for _ in range(20):
        other = rng.dirichlet(np.ones(2), size=(H, 3))
        assert enumerate_soft_objective(m.P, m.R, other, m.rho0, H)[0] < objective


def test_finite_soft_vi_deterministic_partition_function():
    # deterministic T: V_0(s) = log sum over action sequences of exp(total reward) (Ziebart 2008)
    m = random_mdp(3, 2, seed=5, deterministic=True)
    H = 4
    _, V, _ = soft_value_iteration_finite(m.P, m.R, H)
    nxt = m.P.argmax(-1)
    for s0 in range(3):
        terms = []
        for actions in itertools.product(range(2), repeat=H):
            s, ret = s0, 0.0
            for a in actions:
                ret += m.R[s, a]
                s = nxt[s, a]
            terms.append(ret)
        np.testing.assert_allclose(V[0, s0], logsumexp(np.array(terms)), atol=1e-12)


def test_default_solver_matches_reference_loop():
    m = random_mdp(40, 4, gamma=0.95, branching=5, concentration=0.3, seed=2)
    fast = soft_value_iteration(m.P, m.R, m.gamma)
    slow = soft_value_iteration(m.P, m.R, m.gamma, method="value_iteration")
    assert fast.residual < 1e-10 and slow.residual < 1e-10
    assert fast.iterations < 20 < slow.iterations
    # residual 1e-10 bounds the error by 1e-10 * gamma / (1 - gamma)
    np.testing.assert_allclose(fast.Q, slow.Q, atol=3e-9)
    np.testing.assert_allclose(fast.V, soft_policy_evaluation(m.P, m.R, fast.pi, m.gamma),
                               atol=3e-9)


def test_unreachable_tol_stops_at_round_off():
    # 1e-300 is below float resolution of |V|: the default solver must stop, not run max_iter
    m = random_mdp(10, 3, gamma=0.99, seed=0)
    res = soft_value_iteration(m.P, m.R, m.gamma, tol=1e-300)
    assert res.iterations < 30 and 0 < res.residual < 1e-11


def test_soft_vi_batched_matches_single():
    ms = [random_mdp(6, 3, gamma=0.9, seed=s) for s in range(3)]
    P = np.stack([m.P for m in ms])
    R = np.stack([m.R for m in ms])
    batched = soft_value_iteration(P, R, 0.9)
    for i, m in enumerate(ms):
        np.testing.assert_allclose(batched.Q[i], soft_value_iteration(m.P, m.R, 0.9).Q, atol=1e-9)
    Qf, _, _ = soft_value_iteration_finite(P, R, 3)
    np.testing.assert_allclose(Qf[1], soft_value_iteration_finite(ms[1].P, ms[1].R, 3)[0])


def test_gridworld_and_hard_vi():
    g = gridworld(size=4, slip=0.2, gamma=0.9)
    validate_transition(g.P)
    Q, V, pi = value_iteration(g.P, g.R, g.gamma)
    np.testing.assert_allclose(V, policy_evaluation(g.P, g.R, pi, g.gamma), atol=1e-8)
    assert V[15] == pytest.approx(1 / (1 - 0.9))
    # from the cell left of the goal the greedy move is "right" (action 1)
    assert pi[14].argmax() == 1
    # hard VI is the zero-temperature limit: Q* >= Q^pi for any other policy
    rng = np.random.default_rng(1)
    other = rng.dirichlet(np.ones(4), size=16)
    assert np.all(policy_evaluation(g.P, g.R, other, g.gamma) <= V + 1e-9)
    # the gridworld has no slip noise at slip=0: deterministic rows
    assert np.all(gridworld(size=3, slip=0.0).P.max(-1) == 1.0)


def test_visitation_distributions():
    m = random_mdp(5, 3, gamma=0.8, seed=3)
    pi = np.random.default_rng(0).dirichlet(np.ones(3), size=5)
    d = state_visitation(m.P, pi, m.rho0, m.gamma)
    # against the truncated series (1 - gamma) sum_t gamma^t rho0 P_pi^t
    P_pi = np.einsum("sa,sat->st", pi, m.P)
    series, x = np.zeros(5), m.rho0.copy()
    for t in range(400):
        series += (1 - m.gamma) * m.gamma**t * x
        x = x @ P_pi
    np.testing.assert_allclose(d, series, atol=1e-12)
    dsa = state_action_visitation(m.P, pi, m.rho0, m.gamma)
    np.testing.assert_allclose(dsa.sum(), 1.0)
    # value = <d, r_pi> / (1 - gamma)
    V = policy_evaluation(m.P, m.R, pi, m.gamma)
    np.testing.assert_allclose(m.rho0 @ V, (dsa * m.R).sum() / (1 - m.gamma), atol=1e-12)
    # per-step policy gives the same marginals as the stationary one repeated
    H = 4
    np.testing.assert_allclose(
        state_visitation_finite(m.P, pi, m.rho0, H),
        state_visitation_finite(m.P, np.broadcast_to(pi, (H, 5, 3)), m.rho0, H),
    )


def test_random_mdp_knobs():
    dense = random_mdp(20, 3, seed=0)
    sparse = random_mdp(20, 3, branching=3, seed=0)
    det = random_mdp(20, 3, seed=0, deterministic=True)
    assert np.all((sparse.P > 0).sum(-1) <= 3)
    assert np.all(det.P.max(-1) == 1.0)
    assert (dense.P > 0).sum(-1).min() > 3
    # low concentration -> rows closer to deterministic (larger max entry)
    peaky = random_mdp(20, 3, concentration=0.05, seed=0)
    assert peaky.P.max(-1).mean() > dense.P.max(-1).mean()
    np.testing.assert_array_equal(random_mdp(7, 2, seed=9).P, random_mdp(7, 2, seed=9).P)
    assert total_variation(det.P, det.P).max() == 0.0


@pytest.mark.parametrize(
    "P, match",
    [
        (np.array([[[0.5, 0.4]], [[0.0, 1.0]]]), "sum to 1"),
        (np.array([[[1.5, -0.5]], [[0.0, 1.0]]]), "negative probability"),
        (np.ones((2, 1, 3)) / 3, "differ"),
        (np.ones((2, 2)) / 2, "shape"),
        (np.array([[[np.nan, 1.0]], [[0.0, 1.0]]]), "NaN"),
    ],
)
def test_bad_transition(P, match):
    with pytest.raises(ValueError, match=match):
        validate_transition(P)
    with pytest.raises(ValueError, match=match):
        soft_value_iteration(P, np.zeros((2, 1)), 0.9)


@pytest.mark.parametrize("gamma", [1.0, -0.1, 1.5, "x"])
def test_bad_gamma(gamma):
    with pytest.raises(ValueError, match="gamma"):
        validate_gamma(gamma)
    with pytest.raises(ValueError, match="gamma"):
        soft_value_iteration(TWO_STATE_P, np.zeros((2, 2)), gamma)


def test_other_bad_inputs():
    assert validate_gamma(1.0, horizon=5) == 1.0
    with pytest.raises(ValueError, match="reward R must have shape"):
        soft_value_iteration(TWO_STATE_P, np.zeros((2, 3)), 0.9)
    with pytest.raises(ValueError, match="horizon"):
        soft_value_iteration_finite(TWO_STATE_P, np.zeros((2, 2)), 0)
    with pytest.raises(ValueError, match="rho0"):
        state_visitation(TWO_STATE_P, np.full((2, 2), 0.5), np.array([0.5, 0.6]), 0.9)
    with pytest.raises(ValueError, match="policy"):
        policy_evaluation(TWO_STATE_P, np.zeros((2, 2)), np.full((2, 2), 0.7), 0.9)
    with pytest.raises(ValueError, match="method"):
        soft_value_iteration(TWO_STATE_P, np.zeros((2, 2)), 0.9, method="newton")
    with pytest.raises(ValueError, match="gamma"):
        TabularMDP(P=TWO_STATE_P, R=np.zeros((2, 2)), gamma=1.0,
                   rho0=np.array([0.5, 0.5])).validate()
    with pytest.raises(ValueError, match="branching"):
        random_mdp(4, 2, branching=5)
    with pytest.raises(ValueError, match="slip"):
        gridworld(slip=1.5)
