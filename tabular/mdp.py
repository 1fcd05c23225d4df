"""Finite MDPs for the exact checks of the paper's theory (Sections 2-4).

Conventions used across `tabular/`:
  P[s, a, s'] = T(s' | s, a)      shape [S, A, S] (a leading batch dimension [B, S, A, S] is
                                  accepted by the validators and by most solvers)
  R[s, a]                         shape [S, A]
  rho0[s]                         shape [S]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Rows of a transition matrix may be off from 1 by float round-off, not by more.
PROB_ATOL = 1e-8


def validate_transition(P) -> np.ndarray:
    """Return P as a float array after checking it is a stochastic [..., S, A, S] tensor.

    Raises ValueError naming the problem: wrong rank, S mismatch between axes, non-finite or
    negative entries, or rows T(. | s, a) that do not sum to 1.
    """
    P = np.asarray(P, dtype=float)
    if P.ndim < 3:
        raise ValueError(f"transition P must have shape [..., S, A, S], got shape {P.shape}")
    if P.shape[-1] != P.shape[-3]:
        raise ValueError(
            f"transition P shape {P.shape}: first state axis ({P.shape[-3]}) and next-state axis "
            f"({P.shape[-1]}) differ"
        )
    if P.shape[-1] == 0 or P.shape[-2] == 0:
        raise ValueError(f"transition P shape {P.shape} has no states or no actions")
    if not np.all(np.isfinite(P)):
        raise ValueError("transition P contains NaN or inf")
    if np.any(P < -PROB_ATOL):
        idx = tuple(int(i) for i in np.argwhere(P < -PROB_ATOL)[0])
        raise ValueError(f"transition P has a negative probability {P[idx]:.3g} at index {idx}")
    row_sums = P.sum(axis=-1)
    bad = np.abs(row_sums - 1.0) > 1e-6
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"transition P rows must sum to 1: row (s, a) index {idx} sums to {row_sums[idx]:.6g}"
        )
    return P


def validate_gamma(gamma, horizon=None) -> float:
    """Discount check: gamma in [0, 1) for the infinite horizon, [0, 1] with a finite horizon."""
    try:
        g = float(gamma)
    except (TypeError, ValueError):
        raise ValueError(f"discount gamma must be a number, got {gamma!r}") from None
    if horizon is None:
        if not 0.0 <= g < 1.0:
            raise ValueError(f"discount gamma must be in [0, 1) for the infinite horizon, got {g}")
    else:
        validate_horizon(horizon)
        if not 0.0 <= g <= 1.0:
            raise ValueError(f"discount gamma must be in [0, 1] with a finite horizon, got {g}")
    return g


def validate_horizon(horizon) -> int:
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    return int(horizon)


def validate_reward(R, n_states: int, n_actions: int, batch_shape=()) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    want = tuple(batch_shape) + (n_states, n_actions)
    if R.shape != want:
        raise ValueError(f"reward R must have shape {want} to match P, got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError("reward R contains NaN or inf")
    return R


def validate_distribution(d, n_states: int, name: str = "rho0") -> np.ndarray:
    d = np.asarray(d, dtype=float)
    if d.shape[-1:] != (n_states,):
        raise ValueError(
            f"{name} must have last dimension {n_states} (states), got shape {d.shape}")
    if not np.all(np.isfinite(d)) or np.any(d < -PROB_ATOL):
        raise ValueError(f"{name} must be finite and non-negative")
    if np.any(np.abs(d.sum(axis=-1) - 1.0) > 1e-6):
        raise ValueError(f"{name} must sum to 1, sums to "
                         f"{np.asarray(d.sum(axis=-1)).ravel()[0]:.6g}")
    return d


def validate_policy(pi, n_states: int, n_actions: int) -> np.ndarray:
    """pi[..., s, a] = pi(a | s); every row a distribution over actions."""
    pi = np.asarray(pi, dtype=float)
    if pi.shape[-2:] != (n_states, n_actions):
        raise ValueError(f"policy pi must end in shape ({n_states}, {n_actions}), got {pi.shape}")
    if not np.all(np.isfinite(pi)) or np.any(pi < -PROB_ATOL):
        raise ValueError("policy pi must be finite and non-negative")
    if np.any(np.abs(pi.sum(axis=-1) - 1.0) > 1e-6):
        raise ValueError("policy pi rows pi(. | s) must sum to 1")
    return pi


@dataclass(frozen=True)
class TabularMDP:
    P: np.ndarray  # [S, A, S] transition probabilities T(s'|s,a)
    R: np.ndarray  # [S, A] reward
    gamma: float
    rho0: np.ndarray  # [S] initial distribution

    @property
    def n_states(self) -> int:
        return self.P.shape[0]

    @property
    def n_actions(self) -> int:
        return self.P.shape[1]

    def validate(self) -> "TabularMDP":
        """Raise ValueError naming the first problem found; return self when all is well."""
        P = validate_transition(self.P)
        if P.ndim != 3:
            raise ValueError(f"TabularMDP holds one MDP: P must be [S, A, S], got {P.shape}")
        validate_reward(self.R, P.shape[0], P.shape[1])
        validate_gamma(self.gamma)
        validate_distribution(self.rho0, P.shape[0])
        return self


def _rng(seed) -> np.random.Generator:
    return np.random.default_rng(seed)


def random_transition(
    n_states: int,
    n_actions: int,
    branching: int | None = None,
    concentration: float = 1.0,
    rng: np.random.Generator | None = None,
    deterministic: bool = False,
) -> np.ndarray:
    """Random T(s'|s,a): each (s, a) reaches `branching` distinct successors (all S when None)
    with Dirichlet(concentration) weights. Small concentration -> nearly deterministic rows,
    large -> nearly uniform over the successors; deterministic=True puts all mass on one."""
    rng = _rng(0) if rng is None else rng
    if n_states < 1 or n_actions < 1:
        raise ValueError(f"need at least one state and action, got S={n_states}, A={n_actions}")
    if concentration <= 0:
        raise ValueError(f"Dirichlet concentration must be > 0, got {concentration}")
    k = n_states if branching is None else int(branching)
    if deterministic:
        k = 1
    if not 1 <= k <= n_states:
        raise ValueError(f"branching must be in [1, n_states={n_states}], got {branching}")
    P = np.zeros((n_states, n_actions, n_states))
    # Successor sets drawn by a random permutation per (s, a): argsort of uniforms is a batched one.
    succ = np.argsort(rng.random((n_states, n_actions, n_states)), axis=-1)[..., :k]
    if k == 1:
        w = np.ones((n_states, n_actions, 1))
    else:
        w = rng.dirichlet(np.full(k, concentration), size=(n_states, n_actions))
    np.put_along_axis(P, succ, w, axis=-1)
    return P


def random_mdp(
    n_states,
    n_actions,
    gamma=0.9,
    branching=None,
    concentration=1.0,
    seed=0,
    deterministic=False,
    reward_scale=1.0,
) -> TabularMDP:
    """Random MDP: Dirichlet transitions (see `random_transition`), R ~ U[-reward_scale,
    reward_scale] per (s, a), rho0 ~ Dirichlet(1) over states (full support almost surely)."""
    validate_gamma(gamma)
    rng = _rng(seed)
    P = random_transition(n_states, n_actions, branching, concentration, rng, deterministic)
    R = rng.uniform(-reward_scale, reward_scale, size=(n_states, n_actions))
    rho0 = rng.dirichlet(np.ones(n_states))
    return TabularMDP(P=P, R=R, gamma=float(gamma), rho0=rho0).validate()


# Actions of the gridworld: up, right, down, left as (row, col) moves.
GRID_MOVES = np.array([[-1, 0], [0, 1], [1, 0], [0, -1]])


def gridworld(size=5, slip=0.1, gamma=0.9, goal=None, seed=0, reward_noise=0.0) -> TabularMDP:
    """size x size grid, state = row * size + col, 4 actions (up, right, down, left).

    The intended move happens with probability 1 - slip; with probability slip the agent moves in
    one of the other three directions uniformly. Moves into a wall leave it in place. The goal
    (default: bottom-right cell) is absorbing and pays reward 1 per step; other cells pay 0 plus
    optional U[-reward_noise, reward_noise] noise drawn with `seed`. rho0 is uniform over the
    non-goal cells.
    """
    validate_gamma(gamma)
    if size < 2:
        raise ValueError(f"gridworld size must be >= 2, got {size}")
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip probability must be in [0, 1], got {slip}")
    n = size * size
    goal = n - 1 if goal is None else int(goal)
    if not 0 <= goal < n:
        raise ValueError(f"goal must be a state index in [0, {n}), got {goal}")
    P = np.zeros((n, 4, n))
    for s in range(n):
        r, c = divmod(s, size)
        for a in range(4):
            for move in range(4):
                p = 1.0 - slip if move == a else slip / 3.0
                nr, nc = r + GRID_MOVES[move, 0], c + GRID_MOVES[move, 1]
                if not (0 <= nr < size and 0 <= nc < size):
                    nr, nc = r, c
                P[s, a, nr * size + nc] += p
    P[goal] = 0.0
    P[goal, :, goal] = 1.0
    rng = _rng(seed)
    R = rng.uniform(-reward_noise, reward_noise,
                    size=(n, 4)) if reward_noise > 0 else np.zeros((n, 4))
    R[goal] = 1.0
    rho0 = np.full(n, 1.0 / (n - 1))
    rho0[goal] = 0.0
    return TabularMDP(P=P, R=R, gamma=float(gamma), rho0=rho0).validate()


def total_variation(P, P_hat) -> np.ndarray:
    """D_TV(T(.|s,a), That(.|s,a)) = 1/2 sum_s' |T - That|, shape [..., S, A]."""
    return 0.5 * np.abs(np.asarray(P) - np.asarray(P_hat)).sum(axis=-1)
