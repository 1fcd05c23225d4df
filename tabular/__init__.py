"""Exact tabular MDP solvers and numerical checks of the paper's theorems."""

from tabular.mdp import TabularMDP, gridworld, random_mdp, validate_gamma, validate_transition
from tabular.solvers import (
    SoftVIResult,
    policy_evaluation,
    soft_policy_evaluation,
    soft_value_iteration,
    soft_value_iteration_finite,
    state_action_visitation,
    state_visitation,
    state_visitation_finite,
    value_iteration,
)

__all__ = [
    "TabularMDP",
    "gridworld",
    "random_mdp",
    "validate_gamma",
    "validate_transition",
    "SoftVIResult",
    "policy_evaluation",
    "soft_policy_evaluation",
    "soft_value_iteration",
    "soft_value_iteration_finite",
    "state_action_visitation",
    "state_visitation",
    "state_visitation_finite",
    "value_iteration",
]
