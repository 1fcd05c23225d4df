"""Tests of tabular adversarial IRL (tabular/irl.py) and its experiment script."""

import csv

import numpy as np
import pytest

from tabular import experiments
from tabular.irl import (
    REWARD_FORMS,
    Adam,
    IRLConfig,
    RewardParams,
    Transitions,
    disc_loss_and_grad,
    discriminator_f,
    empirical_weights,
    estimate_T_hat,
    evaluate,
    generator_policy,
    return_fraction,
    run_irl,
    sample_trajectories,
    state_only_equilibrium_check,
    transition_aware_shaping,
    transition_counts,
)
from tabular.mdp import TabularMDP, gridworld, random_mdp, total_variation
from tabular.solvers import soft_value_iteration


def small_mdp(seed=0, deterministic=False):
    return random_mdp(8, 3, gamma=0.9, concentration=0.5, seed=seed, deterministic=deterministic,
                      reward_scale=2.0)


def expert_data(mdp, n_trajs, horizon=20, seed=1):
    sol = soft_value_iteration(mdp.P, mdp.R, mdp.gamma)
    return sol, sample_trajectories(mdp.P, sol.pi, mdp.rho0, n_trajs, horizon,
                                    np.random.default_rng(seed))


def deterministic_grid():
    g = gridworld(4, slip=0.0, gamma=0.9)
    return TabularMDP(P=g.P, R=3.0 * g.R, gamma=g.gamma, rho0=g.rho0).validate()


# ----------------------------------------------------------------------------- data and model


def test_sampled_trajectories_are_nested_and_follow_the_policy():
    mdp = small_mdp()
    sol = soft_value_iteration(mdp.P, mdp.R, mdp.gamma)
    big = sample_trajectories(mdp.P, sol.pi, mdp.rho0, 400, 10, np.random.default_rng(3))
    small = sample_trajectories(mdp.P, sol.pi, mdp.rho0, 7, 10, np.random.default_rng(3))
    head = big.head(7, 10)
    assert all(np.array_equal(getattr(head, k), getattr(small, k)) for k in ("s", "a", "s_next"))
    # consecutive steps chain: s_{t+1} of one step is s of the next, within each trajectory
    s, sn = big.s.reshape(400, 10), big.s_next.reshape(400, 10)
    assert np.array_equal(s[:, 1:], sn[:, :-1])
    # empirical action frequencies match pi at well-visited states (4000 samples, fixed seed)
    N = transition_counts(big, mdp.n_states, mdp.n_actions).sum(-1)
    visited = N.sum(1) > 300
    freq = N[visited] / N[visited].sum(1, keepdims=True)
    assert np.max(np.abs(freq - sol.pi[visited])) < 0.1


def test_T_hat_is_the_count_estimate_and_uniform_where_unseen():
    trans = Transitions(s=np.array([0, 0, 0, 1]), a=np.array([1, 1, 1, 0]),
                        s_next=np.array([2, 2, 1, 0]))
    T_hat = estimate_T_hat(transition_counts(trans, 3, 2))
    np.testing.assert_allclose(T_hat[0, 1], [0.0, 1 / 3, 2 / 3])
    np.testing.assert_allclose(T_hat[1, 0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(T_hat[2, 0], [1 / 3] * 3)
    np.testing.assert_allclose(T_hat.sum(-1), 1.0)


def test_T_hat_error_shrinks_with_data():
    mdp = small_mdp()
    uniform = np.full((mdp.n_states, mdp.n_actions), 1.0 / mdp.n_actions)
    tv = []
    for n in (5, 50, 500):
        data = sample_trajectories(mdp.P, uniform, mdp.rho0, n, 20, np.random.default_rng(0))
        tv.append(total_variation(mdp.P, estimate_T_hat(transition_counts(data, 8, 3))).mean())
    assert tv[0] > tv[1] > tv[2] and tv[2] < 0.15


# ----------------------------------------------------------------------------- reward forms and
# loss


def test_transition_aware_shaping_keeps_the_soft_advantage_with_the_true_model_only():
    mdp = small_mdp()
    phi = np.random.default_rng(0).normal(size=mdp.n_states) * 3
    A = soft_value_iteration(mdp.P, mdp.R, mdp.gamma).A
    A_true_T = soft_value_iteration(mdp.P, transition_aware_shaping(mdp.R, phi, mdp.P, mdp.gamma),
                                    mdp.gamma).A
    assert np.max(np.abs(A - A_true_T)) < 1e-8  # Theorem 1
    wrong_T = small_mdp(seed=5).P  # planted: shaping computed with a wrong model
    A_wrong_T = soft_value_iteration(
        mdp.P, transition_aware_shaping(mdp.R, phi, wrong_T, mdp.gamma), mdp.gamma).A
    assert np.max(np.abs(A - A_wrong_T)) > 0.1


def relative_grad_error(form, params, grads, args, eps=1e-6):
    """max |analytic - central finite difference| / max |finite difference| over all entries."""
    worst, scale = 0.0, 0.0
    for name in ("R", "phi"):
        arr = getattr(params, name)
        for idx in np.ndindex(arr.shape):
            old = arr[idx]
            arr[idx] = old + eps
            up = disc_loss_and_grad(params, form, *args)[0]
            arr[idx] = old - eps
            down = disc_loss_and_grad(params, form, *args)[0]
            arr[idx] = old
            fd = (up - down) / (2 * eps)
            worst = max(worst, abs(fd - getattr(grads, name)[idx]))
            scale = max(scale, abs(fd))
    return worst / scale


def loss_setup(form, seed=0):
    mdp = small_mdp()
    rng = np.random.default_rng(seed)
    S, A = mdp.n_states, mdp.n_actions
    params = RewardParams.zeros(form, S, A)
    params.R[...] = rng.normal(size=params.R.shape)
    params.phi[...] = rng.normal(size=S)
    sol, expert = expert_data(mdp, 5)
    pi = rng.dirichlet(np.ones(A), size=S)
    gen = sample_trajectories(mdp.P, pi, mdp.rho0, 5, 20, rng)
    T_hat = estimate_T_hat(transition_counts(expert, S, A) + transition_counts(gen, S, A))
    args = (T_hat, mdp.gamma, empirical_weights(expert, form, S, A),
            empirical_weights(gen, form, S, A), np.log(pi))
    return params, args


@pytest.mark.parametrize("form", REWARD_FORMS)
def test_disc_gradient_matches_finite_differences(form):
    params, args = loss_setup(form)
    loss, grads = disc_loss_and_grad(params, form, *args)
    assert np.isfinite(loss) and loss > 0
    assert relative_grad_error(form, params, grads, args) < 1e-6


def test_gradient_check_detects_a_planted_sign_error():
    params, args = loss_setup("transition_aware")
    _, grads = disc_loss_and_grad(params, "transition_aware", *args)
    grads.phi = -grads.phi
    assert relative_grad_error("transition_aware", params, grads, args) > 0.1


def test_discriminator_steps_lower_the_loss_for_a_fixed_generator_and_ascent_raises_it():
    for sign, check in ((1.0, lambda a, b: b < a - 1e-3), (-1.0, lambda a, b: b > a + 1e-3)):
        params, args = loss_setup("transition_aware")
        opt = Adam(params, lr=0.05)
        first = disc_loss_and_grad(params, "transition_aware", *args)[0]
        for _ in range(20):
            _, g = disc_loss_and_grad(params, "transition_aware", *args)
            opt.step(params, RewardParams(sign * g.R, sign * g.phi))
        assert check(first, disc_loss_and_grad(params, "transition_aware", *args)[0])


def test_generator_reward_f_has_the_expert_as_fixed_point_and_the_logit_counts_entropy_twice():
    mdp = small_mdp()
    sol = soft_value_iteration(mdp.P, mdp.R, mdp.gamma)
    # f = log pi_E is the discriminator's optimum when pi = pi_E (D = 1/2 everywhere)
    pi_f, _ = generator_policy(sol.A, mdp.P, mdp.gamma, "f", sol.A)
    pi_logit, _ = generator_policy(sol.A, mdp.P, mdp.gamma, "logit", sol.A)
    assert np.max(np.abs(pi_f - sol.pi)) < 1e-8
    np.testing.assert_allclose(pi_logit, 1.0 / mdp.n_actions, atol=1e-8)  # r = 0: uniform


def test_sampled_shaping_potential_never_reaches_the_generator():
    # the generator plans in the true MDP, where gamma E_T[phi(s')] - phi(s) is an exact potential
    # shaping (Theorem 1): its policy is the soft-optimal policy of R alone, whatever phi learned;
    # with That in place of T (transition_aware) phi does reach it, through gamma (That - T) phi
    mdp = small_mdp()
    _, expert = expert_data(mdp, 2)
    for form, should_match in (("sampled_shaping", True), ("transition_aware", False)):
        result = run_irl(mdp, expert, IRLConfig(form=form, n_iterations=15))
        assert np.max(np.abs(result.params.phi)) > 0.1
        pi_R = soft_value_iteration(mdp.P, result.params.R, mdp.gamma).pi
        assert (np.max(np.abs(result.pi - pi_R)) < 1e-8) == should_match


def test_only_the_transition_aware_state_only_form_represents_the_expert_advantage_under_slip():
    # with a state-only true reward r, (R, phi) = (r, V_soft) makes the model-shaped f equal the
    # soft advantage log pi_E exactly (That = T); the sampled form's f(s, a, s') = A(s, a) +
    # gamma (V(s') - E_T V) carries the successor noise, which vanishes only without slip
    for slip, airl_exact in ((0.0, True), (0.3, False)):
        g = gridworld(4, slip=slip, gamma=0.9)
        sol = soft_value_iteration(g.P, 3.0 * g.R, g.gamma)
        params = RewardParams(R=3.0 * g.R[:, 0], phi=sol.V)
        f_ta = discriminator_f(params, "transition_aware_state_only", g.P, g.gamma)
        assert np.max(np.abs(f_ta - sol.A)) < 1e-8
        f_airl = discriminator_f(params, "airl_state_only", g.P, g.gamma)
        spread = np.max(np.where(g.P > 0, np.abs(f_airl - sol.A[:, :, None]), 0.0))
        assert (spread < 1e-8) == airl_exact


# ----------------------------------------------------------------------------- training


QUICK_CFG = dict(n_iterations=60, gen_trajs=10, horizon=20)


@pytest.mark.parametrize("form", ["transition_aware", "state_action", "sampled_shaping"])
def test_every_consistent_form_recovers_the_expert_on_a_deterministic_mdp_with_many_demos(form):
    mdp = deterministic_grid()
    sol, expert = expert_data(mdp, 200)
    result = run_irl(mdp, expert, IRLConfig(form=form, **QUICK_CFG))
    assert return_fraction(mdp, result.pi, sol.pi) > 0.9
    assert result.loss_history[-1] < result.loss_history[0] - 0.3  # the discriminator loss falls


def test_state_only_form_has_no_equilibrium_at_the_expert_even_when_the_reward_is_state_only():
    # the gridworld reward is state-only, yet f = R(s) inside D cannot settle at pi_E: the R(s)
    # that zeroes the discriminator gradient at pi = pi_E ranks the goal lowest (pi_E is uniform
    # there), so its soft-optimal policy is worse than uniform
    mdp = deterministic_grid()
    sol, expert = expert_data(mdp, 200)
    check = state_only_equilibrium_check(mdp, sol.pi)
    assert check["tv_to_expert"] > 0.1 and check["return_fraction"] < 0.0
    assert np.argmin(check["R_star"]) == mdp.n_states - 1  # the goal
    result = run_irl(mdp, expert, IRLConfig(form="state_only", **QUICK_CFG))
    assert return_fraction(mdp, result.pi, sol.pi) < 0.9
    # the check can pass: with a constant reward the expert is uniform and is a fixed point
    flat = TabularMDP(P=mdp.P, R=np.zeros_like(mdp.R), gamma=mdp.gamma, rho0=mdp.rho0)
    flat_pi = soft_value_iteration(flat.P, flat.R, flat.gamma).pi
    assert state_only_equilibrium_check(flat, flat_pi)["tv_to_expert"] < 1e-8


def test_recovery_check_fails_when_demos_come_from_a_non_expert():
    mdp = deterministic_grid()
    sol = soft_value_iteration(mdp.P, mdp.R, mdp.gamma)
    uniform = np.full_like(sol.pi, 0.25)
    bad = sample_trajectories(mdp.P, uniform, mdp.rho0, 200, 20, np.random.default_rng(1))
    result = run_irl(mdp, bad, IRLConfig(form="transition_aware", **QUICK_CFG))
    assert return_fraction(mdp, result.pi, sol.pi) < 0.5
    assert abs(return_fraction(mdp, uniform, sol.pi)) < 1e-12
    assert return_fraction(mdp, sol.pi, sol.pi) == pytest.approx(1.0)


def test_a_run_is_reproducible_for_a_seed_and_changes_with_it():
    mdp = small_mdp()
    sol, expert = expert_data(mdp, 3)
    runs = [run_irl(mdp, expert, IRLConfig(form="sampled_shaping", seed=s, n_iterations=15))
            for s in (4, 4, 5)]
    assert np.array_equal(runs[0].pi, runs[1].pi) and runs[0].loss_history == runs[1].loss_history
    assert not np.array_equal(runs[0].pi, runs[2].pi)
    metrics = evaluate(mdp, runs[0], "sampled_shaping", sol.pi, sol.A)
    assert set(metrics) == {"return_fraction", "reward_corr", "adv_corr", "adv_rmse", "final_loss"}
    assert all(np.isfinite(v) for v in metrics.values())


def test_bad_inputs_raise_value_errors():
    mdp = small_mdp()
    _, expert = expert_data(mdp, 1)
    with pytest.raises(ValueError, match="reward form"):
        run_irl(mdp, expert, IRLConfig(form="airl"))
    with pytest.raises(ValueError, match="policy_reward"):
        run_irl(mdp, expert, IRLConfig(policy_reward="log_d"))
    with pytest.raises(ValueError, match="n_iterations"):
        run_irl(mdp, expert, IRLConfig(n_iterations=0))
    with pytest.raises(ValueError, match="expert transition"):
        run_irl(mdp, expert.head(0, 20), IRLConfig())
    with pytest.raises(ValueError, match="action index"):
        run_irl(mdp, Transitions(expert.s, expert.a + 3, expert.s_next), IRLConfig())
    with pytest.raises(ValueError, match="policy"):
        return_fraction(mdp, np.ones((mdp.n_states, mdp.n_actions)), np.full((8, 3), 1 / 3))


# ----------------------------------------------------------------------------- the script


def read_rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_quick_experiment_writes_outputs_is_deterministic_and_refuses_to_overwrite(tmp_path,
                                                                                   capsys):
    out = tmp_path / "quick"
    args = experiments.Args(out_dir=str(out), quick=True, workers=1)
    assert experiments.main(args) == 0
    for name in ("results.csv", "summary.csv", "summary.md", "paired.csv", "state_only_check.csv",
                 "tabular_irl.png", "run_info.json"):
        assert (out / name).stat().st_size > 0, name
    rows = read_rows(out / "results.csv")
    assert {r["form"] for r in rows} == set(REWARD_FORMS)
    assert "transition-aware (ours)" in (out / "summary.md").read_text()
    before = (out / "results.csv").read_bytes()
    # a second run into the same folder is refused with one line and leaves the outputs alone
    assert experiments.main(args) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--force" in err
    assert (out / "results.csv").read_bytes() == before
    # the same seed again (elsewhere) reproduces every number
    again = tmp_path / "again"
    assert experiments.main(
        experiments.Args(out_dir=str(again), quick=True, workers=1, plots=False)) == 0
    assert (again / "results.csv").read_bytes() == before


def test_experiment_rejects_bad_arguments_without_writing(tmp_path, capsys):
    out = tmp_path / "bad"
    assert experiments.main(experiments.Args(out_dir=str(out), grid_slips=(0.8,))) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err
    assert not out.exists()


def test_quick_keeps_explicitly_given_flags():
    assert experiments.explicit_fields(
        ["--quick", "--n-seeds", "4", "--horizon=7", "--no-plots"]) == {
        "quick", "n_seeds", "horizon", "plots"}
    args = experiments.apply_quick(experiments.Args(quick=True, n_seeds=4, horizon=7),
                                   {"n_seeds", "horizon"})
    assert args.n_seeds == 4 and args.horizon == 7
    assert (args.n_iterations == experiments.QUICK["n_iterations"]
            and args.n_states == experiments.QUICK["n_states"])


@pytest.mark.parametrize("change, message", [
    ({"seed": -2}, "--seed"), ({"lr": float("nan")}, "--lr"),
    ({"reward_scale": float("inf")}, "--reward-scale"), ({"workers": 10_000}, "CPU cores"),
    ({"n_states": 10**6}, "GiB"), ({"random_concentrations": (float("nan"),)}, "concentrations"),
])
def test_experiment_refuses_bad_numbers_in_one_line(tmp_path, capsys, change, message):
    out = tmp_path / "bad"
    assert experiments.main(experiments.Args(out_dir=str(out), **change)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and message in err
    assert not out.exists()


def test_experiment_out_dir_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("keep")
    assert experiments.main(experiments.Args(out_dir=str(f), quick=True, workers=1)) == 2
    assert "is a file" in capsys.readouterr().err and f.read_text() == "keep"
