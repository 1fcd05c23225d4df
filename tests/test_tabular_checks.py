"""Checks of the paper's theory: each passes where the theory holds and catches a planted bug."""

import csv
from pathlib import Path

import numpy as np
import pytest

from tabular import checks, verify
from tabular.mdp import random_mdp
from tabular.solvers import soft_value_iteration_finite, state_visitation_finite


def test_make_record_verdicts():
    assert checks.make_record("c", "i", 1.0, 2.0).verdict == "holds"
    r = checks.make_record("c", "i", 3.0, 2.0)
    assert r.verdict == "VIOLATED" and r.ratio == 1.5
    r = checks.make_record("c", "i", 1e-3, 0.0)
    assert r.verdict == "VIOLATED" and r.ratio == np.inf
    assert checks.make_record("c", "i", 1e-12, 0.0).verdict == "holds"
    assert checks.make_record("c", "i", 5.0, 1.0, claim=False).verdict == "contrast"


# ----------------------------------------------------------------------------- Theorem 1

def test_theorem1_potential_shaping_is_invariant():
    recs = checks.theorem1_records(checks.theorem1_instances(n_random=4, seed=0))
    assert len(recs) == 10 and all(r.verdict == "holds" for r in recs)
    assert max(r.measured for r in recs) < 1e-8


@pytest.mark.parametrize(
    "planted",
    [
        # a non-potential, action-dependent term
        lambda R, P, phi, g: (checks.potential_shaping(R, P, phi, g)
                              + 0.05 * np.cos(np.arange(R.size)).reshape(R.shape)),
        # the potential shaping with the wrong discount (gamma = 1 inside the shaping)
        lambda R, P, phi, g: checks.potential_shaping(R, P, phi, 1.0),
    ],
)
def test_theorem1_detects_planted_shaping(planted):
    instances = checks.theorem1_instances(n_random=4, seed=0)[:4]
    recs = checks.theorem1_records(instances, shaping=planted)
    assert all(r.verdict == "VIOLATED" for r in recs)


def test_theorem1_contrasts_within_derived_bound_and_shrink():
    recs = checks.theorem1_contrast_records(n_instances=2, seed=0, mixes=(0.01, 1.0),
                                            sample_sizes=(1, 1024))
    assert all(r.verdict == "contrast" and r.ratio <= 1.0 for r in recs)
    by = {(r.check, r.instance): r.measured for r in recs}
    wrong, sampled = "thm1/wrong_model_contrast", "thm1/sampled_successors_contrast"
    for i in range(2):
        assert by[(wrong, f"mdp{i}/mix1.0")] > 10 * by[(wrong, f"mdp{i}/mix0.01")]
        assert by[(sampled, f"mdp{i}/n1")] > 3 * by[(sampled, f"mdp{i}/n1024")]


def test_empirical_model_converges():
    m = random_mdp(4, 2, seed=0)
    P_n = checks.empirical_model(m.P, 20000, np.random.default_rng(0))
    np.testing.assert_allclose(P_n.sum(-1), 1.0)
    assert np.abs(P_n - m.P).max() < 0.02


# ----------------------------------------------------------------------------- Proposition 1

@pytest.fixture(scope="module")
def prop1_instances():
    return checks.proposition1_instances(n_random=2, seed=0)


def test_proposition1_regimes(prop1_instances):
    recs = checks.proposition1_records(prop1_instances, n_traj_list=(10, 10000), noise_list=(0.5,))
    by = {}
    for r in recs:
        by.setdefault(r.check, []).append(r)
    assert all(r.verdict == "holds" for r in by["prop1/population"])
    assert all(r.verdict == "holds" for r in by["prop1/finite_data_det_start"])
    # finite stochastic data: the B term does not cancel, the error shrinks with N
    assert all(r.verdict == "VIOLATED" for r in by["prop1/finite_data"])
    for iid, _, _, _, _ in prop1_instances:
        err = {r.extra["n_traj"]: r.measured for r in by["prop1/finite_data"]
               if r.instance.startswith(iid)}
        assert err[10000] < err[10]
    assert all(r.verdict == "VIOLATED" for r in by["prop1/free_terminal_phi"])
    assert all(r.measured > 1e-3 for r in by["prop1/stationary_phi_contrast"])
    assert all(r.measured > 1e-3 for r in by["prop1/phi_off_soft_value_contrast"])
    # differentiating through pi_theta too cancels the gradient entirely: relative error 1
    assert all(abs(r.measured - 1.0) < 1e-9 for r in by["prop1/through_pi_contrast"])


def test_proposition1_detects_sign_bug(prop1_instances):
    recs = checks.proposition1_records(prop1_instances, n_traj_list=(10,), noise_list=(0.1,),
                                       disc_sign=-1.0)
    assert all(r.verdict == "VIOLATED" for r in recs if r.check == "prop1/population")


def test_mce_gradient_matches_finite_differences_and_feature_counts(prop1_instances):
    torch = pytest.importorskip("torch")
    _, m, R_theta, pi_E, H = prop1_instances[0]
    mu_E = checks.occupancy_finite(m.P, pi_E, m.rho0, H)

    def loglik(R):
        _, _, pi = soft_value_iteration_finite(m.P, R, H)
        return float((mu_E * np.log(pi)).sum())

    R = torch.tensor(R_theta, requires_grad=True)
    loss = checks.mce_log_likelihood(torch.tensor(m.P), R, torch.tensor(mu_E), H)
    g = torch.autograd.grad(loss, R)[0].numpy()
    fd = np.zeros_like(R_theta)
    for idx in np.ndindex(*R_theta.shape):
        e = np.zeros_like(R_theta)
        e[idx] = 1e-6
        fd[idx] = (loglik(R_theta + e) - loglik(R_theta - e)) / 2e-6
    np.testing.assert_allclose(g, fd, atol=1e-7)
    # the MCE gradient is expert minus model feature (state-action) counts
    _, _, pi = soft_value_iteration_finite(m.P, R_theta, H)
    mu_pi = state_visitation_finite(m.P, pi, m.rho0, H)[..., None] * pi
    np.testing.assert_allclose(g, mu_E.sum(0) - mu_pi.sum(0), atol=1e-12)


def test_sample_occupancy_is_unbiased():
    m = random_mdp(3, 2, seed=1)
    _, _, pi = soft_value_iteration_finite(m.P, m.R, 3)
    mu = checks.sample_occupancy(m.P, pi, m.rho0, 3, 40000, np.random.default_rng(0))
    np.testing.assert_allclose(mu.sum(axis=(1, 2)), 1.0)
    assert np.abs(mu - checks.occupancy_finite(m.P, pi, m.rho0, 3)).max() < 0.02


# ----------------------------------------------------------------------------- Theorems 2, 3

@pytest.fixture(scope="module")
def feasible():
    return checks.feasible_instances(n_random=6, seed=0)


def _by_check(recs):
    out = {}
    for r in recs:
        out.setdefault(r.check, []).append(r)
    return out


def test_theorems23_worst_case_eps_holds(feasible):
    by = _by_check(checks.theorem23_records(feasible))
    for name in ("thm2/expert_feasible_in_model", "thm2/eps_worst", "thm3/stated_eps_worst",
                 "thm3/practical_gap_eps_worst", "thm3/lemma_same_policy_eps_worst",
                 "thm3/stated_eps_assumption1"):
        assert all(r.verdict == "holds" for r in by[name]), name
    # Theorem 3 as stated compares two optimal values that coincide by construction: 0
    assert max(r.measured for r in by["thm3/stated_eps_worst"]) < 1e-9
    tight = [r for r in by["thm2/eps_worst"] if r.extra["family"] == "tight_two_state"]
    assert len(tight) == 3 and all(abs(r.ratio - 1.0) < 1e-9 for r in tight)


def test_assumption1_eps_is_blind_to_off_support_error(feasible):
    by = _by_check(checks.theorem23_records(feasible))
    off = [r for r in by["thm2/eps_assumption1"] if r.extra["family"] == "off_support"]
    assert off and all(r.eps_T == 0.0 and r.measured > 0 and r.verdict == "VIOLATED" for r in off)
    gap = [r for r in by["thm3/practical_gap_eps_assumption1"]
           if r.extra["family"] == "off_support"]
    assert all(r.verdict == "VIOLATED" for r in gap)


# The paper's bounds are loose (|S| and 1 / (1 - gamma)^2 factors), so planted bugs are tested on
# instances with a tiny model error, where the bounds are small and a bug must exceed them.
SMALL_ERROR = checks.eps_sweep_instances(0, lams=(1e-6, 1e-5))


def test_theorem2_detects_wrong_sign():
    def wrong_sign(P, V, xi, pi_E, gamma):
        return V[:, None] + gamma * (P @ V) - xi * (pi_E <= 0)

    by = _by_check(checks.theorem23_records(SMALL_ERROR, reward_hat_fn=wrong_sign))
    assert all(r.verdict == "VIOLATED" for r in by["thm2/expert_feasible_in_model"])
    assert all(r.verdict == "VIOLATED" for r in by["thm2/eps_worst"])
    honest = _by_check(checks.theorem23_records(SMALL_ERROR))
    assert all(r.verdict == "holds"
               for r in honest["thm2/eps_worst"] + honest["thm3/stated_eps_worst"])


def test_theorem3_detects_non_optimal_model_policy():
    def worst_policy(P, R, gamma):
        return checks.optimal_policy(P, -R, gamma)

    by = _by_check(checks.theorem23_records(SMALL_ERROR, model_policy_fn=worst_policy))
    assert all(r.verdict == "VIOLATED" for r in by["thm3/stated_eps_worst"])


def test_eps_definitions():
    inst = checks.off_support_instance(0.9, np.random.default_rng(0))
    assert checks.eps_assumption1(inst.P, inst.P_hat, inst.pi_E, inst.rho0, 50) == 0.0
    assert checks.eps_worst(inst.P, inst.P_hat) > 0.5
    sweep = checks.eps_sweep_instances(0, lams=(0.01, 0.1))
    e = [checks.eps_worst(i.P, i.P_hat) for i in sweep]
    assert e[1] == pytest.approx(10 * e[0])


def test_search_stays_within_worst_case_bounds():
    recs = checks.search_violations(n_trials=15, seed=0, n_refine=10)
    assert len(recs) == 3 and all(r.verdict == "holds" and 0 < r.ratio <= 1 for r in recs)


# ----------------------------------------------------------------------------- Theorem 2 as stated

def _hand_two_state(xi01, delta, gamma=0.9, v=(10.0, -10.0)):
    """Two states, expert action 0 (stay) in both, rho0 uniform. Under T action 1 in state 0 moves
    to state 1; under That it stays, and That moves the expert's own action in state 1 to state 0
    with probability delta. Under That every action of state 0 stays, so the model's feasible set
    asks Rhat(0, 1) <= Rhat(0, 0) there and nothing that binds elsewhere. The sup-norm distance of
    R^E to that set is half the excess, max(0, R^E(0, 1) - R^E(0, 0)) / 2, which is
    max(0, gamma (v0 - v1) - xi01) / 2.
    The construction moves R^E(0, 1) by gamma (v0 - v1); eps_T of Assumption 1 is delta / 2."""
    P = np.zeros((2, 2, 2))
    P[0, 0, 0] = P[0, 1, 1] = P[1, 0, 1] = P[1, 1, 1] = 1.0
    P_hat = P.copy()
    P_hat[0, 1] = [1.0, 0.0]
    P_hat[1, 0] = [delta, 1.0 - delta]
    xi = np.zeros((2, 2))
    xi[0, 1] = xi01
    return checks.FeasibleInstance(f"hand(xi={xi01},delta={delta})", P, P_hat,
                                   np.array([[1.0, 0.0], [1.0, 0.0]]), np.array(v), xi, gamma,
                                   np.array([0.5, 0.5]), "hand")


@pytest.mark.parametrize("xi01, delta, theorem", [
    (0.0, 0.0, "VIOLATED"),  # min 9 > bound 0
    (10.0, 0.01, "VIOLATED"),  # min 4 > bound 0.81
    (10.0, 0.1, "holds"),  # min 4 <= bound 8.1 < construction 18
    (25.0, 0.0, "holds"),  # R^E itself is feasible under That: min 0 = bound 0
])
def test_theorem2_lp_closed_form_two_state(xi01, delta, theorem):
    inst = _hand_two_state(xi01, delta)
    g, (v0, v1) = inst.gamma, inst.V
    by = {r.check: r for r in checks.theorem23_records([inst])
          + checks.theorem2_as_stated_records([inst])}
    stated, construction = by["thm2/as_stated"], by["thm2/eps_assumption1"]
    r_max = max((1 - g) * v0, abs(v0 - g * v1 - xi01), (1 - g) * abs(v1))
    assert stated.eps_T == pytest.approx(delta / 2, abs=1e-15)
    assert stated.bound == pytest.approx(g / (1 - g) * 2 * (delta / 2) * r_max, abs=1e-12)
    assert stated.measured == pytest.approx(max(0.0, g * (v0 - v1) - xi01) / 2, abs=1e-9)
    assert construction.measured == pytest.approx(g * (v0 - v1), abs=1e-12)
    assert stated.extra["construction"] == construction.measured
    assert construction.verdict == "VIOLATED" and stated.verdict == theorem
    R_E = checks.explicit_feasible_reward(inst.P, inst.V, inst.xi, inst.pi_E, g)
    dist, R_hat, objective = checks.theorem2_min_distance(inst.P_hat, R_E, inst.pi_E, g)
    assert checks.feasibility_violation(inst.P_hat, R_hat, inst.pi_E, g) < 1e-9
    assert dist == pytest.approx(objective, abs=1e-9)


def test_theorem2_lp_against_independent_facts(feasible):
    recs = checks.theorem2_as_stated_records(feasible)
    construction = {r.instance: r for r in checks.theorem23_records(feasible)
                    if r.check == "thm2/eps_assumption1"}
    assert len(recs) == len(feasible) == len(construction)
    for inst, r in zip(feasible, recs):
        R_E = checks.explicit_feasible_reward(inst.P, inst.V, inst.xi, inst.pi_E, inst.gamma)
        dist, R_hat, _ = checks.theorem2_min_distance(inst.P_hat, R_E, inst.pi_E, inst.gamma)
        scale = max(1.0, float(np.abs(inst.V).max()))
        assert checks.feasibility_violation(inst.P_hat, R_hat, inst.pi_E, inst.gamma) < 1e-9 * scale
        assert dist == r.measured
        # the construction and the zero reward are both in the model's feasible set
        assert r.measured <= construction[r.instance].measured + 1e-9 * scale
        assert r.measured <= np.abs(R_E).max() + 1e-9 * scale
        assert r.extra["bound_eps_worst"] >= r.measured
        if construction[r.instance].verdict == "holds":
            assert r.verdict == "holds"
        if r.bound == 0.0:
            # a zero bound: the theorem holds iff R^E itself is feasible under That (Ng-Russell)
            infeasible = checks.feasibility_violation(inst.P_hat, R_E, inst.pi_E, inst.gamma)
            assert (r.verdict == "VIOLATED") == (infeasible > 1e-6 * scale), r.instance
    fails = {r.extra["family"] for r in recs if r.verdict == "VIOLATED"}
    assert fails == {"unvisited"}


RESULTS = Path(__file__).resolve().parents[1] / "results" / "tabular" / "theorems"


def test_committed_theorem2_records_rebuild_and_readme_counts():
    with open(RESULTS / "records.csv", newline="") as fh:
        rows = [row for row in csv.DictReader(fh) if row["check"].startswith("thm2/")]
    stated = [row for row in rows if row["check"] == "thm2/as_stated"]
    construction = [row for row in rows if row["check"] == "thm2/eps_assumption1"]
    assert [row["instance"] for row in stated] == [row["instance"] for row in construction]
    instances = (checks.feasible_instances(30, 0) + checks.eps_sweep_instances(0)
                 + checks.eps_sweep_instances(0, off_support_only=True))
    fresh = {r.instance: r for r in checks.theorem2_as_stated_records(instances)}
    assert set(fresh) == {row["instance"] for row in stated}
    for row in stated:
        r = fresh[row["instance"]]
        assert row["verdict"] == r.verdict
        assert float(row["measured"]) == pytest.approx(r.measured, rel=1e-6, abs=1e-9)
        assert float(row["bound"]) == pytest.approx(r.bound, rel=1e-9, abs=1e-15)
    fails = [row for row in stated if row["verdict"] == "VIOLATED"]
    n_con = sum(row["verdict"] == "VIOLATED" for row in construction)
    readme = (RESULTS.parents[1] / "README.md").read_text()  # results/README.md
    line = next(ln for ln in readme.splitlines() if ln.startswith("| Theorem 2 "))
    assert f"fails on {len(fails)}/{len(stated)}" in line
    assert f"construction fails on {n_con}/{len(construction)}" in line
    for row in fails:
        assert f"{float(row['measured']):.3g}" in line, row["instance"]


# ----------------------------------------------------------------------------- verify CLI

SMALL = dict(n_thm1=1, n_prop1=1, n_feasible=2, search_trials=3, search_refine=2)


def test_verify_writes_table_plots_and_is_deterministic(tmp_path, capsys):
    out1, out2 = tmp_path / "a", tmp_path / "unused"
    assert verify.main(verify.Args(out_dir=str(out1), **SMALL)) == 0
    table = capsys.readouterr().out
    assert "thm2/eps_assumption1" in table and "VIOLATED" in table and "worst ratio" in table
    assert "thm2/as_stated" in table and "the theorem fails (thm2/as_stated" in table
    for name in ("records.csv", "thm23_eps_sweep.png", "thm23_ratio_vs_eps.png", "thm1_prop1.png"):
        assert (out1 / name).stat().st_size > 0
    # same seed, same records (plots are not redrawn: they are slow and carry no extra numbers)
    records, sweep = verify.run_all(verify.Args(out_dir=str(out2), **SMALL))
    verify.write_csv(tmp_path / "again.csv", records + sweep)
    assert (out1 / "records.csv").read_text() == (tmp_path / "again.csv").read_text()


def test_verify_bad_args_write_nothing(tmp_path, capsys):
    out = tmp_path / "never"
    assert verify.main(verify.Args(out_dir=str(out), n_feasible=0)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "n-feasible" in err
    assert not out.exists()
    blocker = tmp_path / "file"
    blocker.write_text("keep")
    assert verify.main(verify.Args(out_dir=str(blocker))) == 2
    assert blocker.read_text() == "keep"


def test_verify_refuses_an_existing_out_dir_unless_forced(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "records.csv").write_text("earlier run")
    assert verify.main(verify.Args(out_dir=str(out), **SMALL)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--force" in err
    assert (out / "records.csv").read_text() == "earlier run"
    assert verify.main(verify.Args(out_dir=str(out), force=True, **SMALL)) == 0
    assert (out / "records.csv").read_text() != "earlier run"


@pytest.mark.parametrize("change, message", [
    ({"seed": -1}, "--seed"), ({"n_thm1": 10**9}, "--n-thm1"),
])
def test_verify_refuses_bad_numbers(tmp_path, capsys, change, message):
    assert verify.main(verify.Args(out_dir=str(tmp_path / "o"), **{**SMALL, **change})) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not (tmp_path / "o").exists()


def test_verify_out_dir_under_a_file(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("keep")
    assert verify.main(verify.Args(out_dir=str(blocker / "sub"), **SMALL)) == 2
    assert "which is a file" in capsys.readouterr().err
