"""Benchmark: default soft VI (soft policy iteration, exact linear solves) vs the plain soft
value-iteration loop on the same random MDP (2,000 states x 8 actions, gamma 0.99,
residual 1e-10). Prints both times and their ratio in one run.

    python scripts/bench_soft_vi.py                # the dense 2,000 x 8 instance of docs/tabular.md
    python scripts/bench_soft_vi.py --branching 10 # sparse successors (slower mixing)
"""

import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import tyro

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from tabular.mdp import random_mdp  # noqa: E402
from tabular.solvers import soft_value_iteration  # noqa: E402


@dataclass
class Args:
    n_states: int = 2000
    n_actions: int = 8
    gamma: float = 0.99
    tol: float = 1e-10
    branching: int | None = None
    """successors per (s, a); None = all states (dense Dirichlet)"""
    concentration: float = 1.0
    seed: int = 0


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main(args: Args) -> int:
    try:
        if args.tol <= 0:
            raise ValueError(f"--tol must be > 0, got {args.tol}")
        mdp = random_mdp(args.n_states, args.n_actions, args.gamma, args.branching,
                         args.concentration, seed=args.seed)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    fast, t_fast = timed(lambda: soft_value_iteration(mdp.P, mdp.R, mdp.gamma, tol=args.tol))
    slow, t_slow = timed(lambda: soft_value_iteration(mdp.P, mdp.R, mdp.gamma, tol=args.tol,
                                                      method="value_iteration"))
    gap = float(np.max(np.abs(fast.Q - slow.Q)))
    print(f"instance: S={args.n_states} A={args.n_actions} gamma={args.gamma} "
          f"branching={args.branching} concentration={args.concentration} seed={args.seed} "
          f"tol={args.tol:g}")
    print(f"policy_iteration (default): {t_fast:8.3f} s  iterations={fast.iterations:5d}  "
          f"residual={fast.residual:.2e}")
    print(f"value_iteration (reference): {t_slow:7.3f} s  iterations={slow.iterations:5d}  "
          f"residual={slow.residual:.2e}")
    print(f"speed-up: {t_slow / t_fast:.1f}x   max|Q_default - Q_reference| = {gap:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))
