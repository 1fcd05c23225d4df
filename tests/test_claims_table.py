"""scripts/claims_table.py: the scores on planted runs, the estimators on tiny arrays, the tables.

Planted runs are eval.csv and final.json files whose scores can be worked out by hand. The last test
rebuilds the committed results/claims/*.csv and results.md from the committed runs.
"""

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import claims_table as ct  # noqa: E402

OUTPUTS = ["idp_shaping.csv", "hopper_shaping.csv", "summary.csv", "results.md"]


def plant(runs: Path, task: str, name: str, curve: list[float], final: float | None) -> Path:
    """A run folder: eval.csv with the periodic returns `curve`, final.json unless final is None."""
    run = runs / task / name
    run.mkdir(parents=True)
    best = np.maximum.accumulate(curve)
    with open(run / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "return_mean", "return_std", "best_return", "model_error"])
        w.writerows([[1000 * (i + 1), r, 1.0, b, "nan"]
                     for i, (r, b) in enumerate(zip(curve, best))])
    if final is not None:
        (run / "final.json").write_text(json.dumps(
            {"step": 1000 * len(curve), "episodes": 50, "seeds_from": 1000000,
             "return_mean": final, "return_std": 0.0, "returns": [final] * 50}))
    return run


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def build(runs: Path, out: Path, *extra: str) -> int:
    return ct.cli(["--runs", str(runs), "--out", str(out), "--reps", "200", *extra])


# ----------------------------------------------------------------------------------------------
# Scores of one run
# ----------------------------------------------------------------------------------------------
def test_scores_of_a_planted_run(tmp_path):
    run = plant(tmp_path, "idp", "defaults_seed0", [10, 20, 60, 30, 30], final=45.0)
    assert ct.final_score(run) == 45.0
    assert ct.late_score(run) == pytest.approx(40.0)  # (60 + 30 + 30) / 3
    assert ct.auc_score(run) == pytest.approx(30.0)  # 150 / 5
    assert ct.best_score(run) == (60.0, 5)  # max over 5 evaluations
    short = plant(tmp_path, "idp", "defaults_seed1", [7, 9], final=None)
    assert ct.final_score(short) is None
    assert ct.late_score(short) == pytest.approx(8.0)  # fewer than 3 evaluations: all of them


def test_a_broken_final_json_is_a_usage_error(tmp_path):
    run = plant(tmp_path, "idp", "defaults_seed0", [1, 2], final=2.0)
    (run / "final.json").write_text("{not json")
    with pytest.raises(ct.UsageError, match="final.json"):
        ct.final_score(run)


# ----------------------------------------------------------------------------------------------
# The estimators
# ----------------------------------------------------------------------------------------------
def test_iqm_by_hand():
    assert ct.iqm([5, 1, 4, 2, 3]) == pytest.approx(3.0)  # 1 cut at each end: (2 + 3 + 4) / 3
    assert ct.iqm([1, 2, 3, 4, 100, 200, 300, 400]) == pytest.approx(76.75)  # (3+4+100+200) / 4
    assert ct.iqm([7.0]) == 7.0


def test_probability_of_improvement_by_hand():
    assert ct.probability_of_improvement([3, 4], [1, 3]) == pytest.approx(3.5 / 4)  # a tie: half
    assert ct.probability_of_improvement([1, 2, 3], [2, 2]) == pytest.approx(0.5)
    assert ct.probability_of_improvement([5, 6], [1, 2]) == 1.0
    assert ct.probability_of_improvement([1, 2], [5, 6]) == 0.0


def test_probability_of_improvement_is_rliables_mann_whitney_definition():
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, y = rng.integers(0, 5, size=6).astype(float), rng.integers(0, 5, size=4).astype(float)
        u = scipy.stats.mannwhitneyu(x, y, alternative="greater").statistic
        assert ct.probability_of_improvement(x, y) == pytest.approx(u / (len(x) * len(y)))


def test_bootstrap_intervals():
    assert ct.bootstrap_ci(ct.iqm, [[4.0] * 5], reps=50, seed=0) == (4.0, 4.0)
    x, y = [1.0, 2.0, 3.0, 4.0, 5.0], [0.0, 2.0, 2.0, 3.0, 9.0]
    low, high = ct.bootstrap_ci(ct.iqm, [x], reps=500, seed=3)
    assert 1.0 <= low <= ct.iqm(x) <= high <= 5.0
    assert ct.bootstrap_ci(ct.iqm, [x], reps=500, seed=3) == (low, high)
    assert ct.bootstrap_ci(ct.iqm, [x], reps=500, seed=4) != (low, high)
    low, high = ct.bootstrap_ci(ct.probability_of_improvement, [x, y], reps=500, seed=0)
    assert 0.0 <= low <= ct.probability_of_improvement(x, y) <= high <= 1.0


def test_bootstrap_intervals_match_rliable():
    """rliable seeded by numpy.random.seed(s) draws the resamples that RandomState(s) draws here."""
    rly = pytest.importorskip("rliable.library")
    metrics = pytest.importorskip("rliable.metrics")
    x, y = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 8.0]), np.array([0.0, 2.0, 2.0, 3.0, 9.0])
    np.random.seed(7)
    _, ci = rly.get_interval_estimates({"x": x[:, None]},
                                       lambda m: np.array([metrics.aggregate_iqm(m)]), reps=300)
    np.testing.assert_allclose(ci["x"][:, 0], ct.bootstrap_ci(ct.iqm, [x], 300, 7), rtol=1e-12)
    np.random.seed(7)
    _, ci = rly.get_interval_estimates({"xy": (x[:, None], y[:, None])},
                                       metrics.probability_of_improvement, reps=300)
    ours = ct.bootstrap_ci(ct.probability_of_improvement, [x, y], 300, 7)
    np.testing.assert_allclose(ci["xy"][:, 0], ours, rtol=1e-12)


# ----------------------------------------------------------------------------------------------
# The tables
# ----------------------------------------------------------------------------------------------
def plant_cell(runs, task, variant, finals, seeds=None):
    for seed, f in zip(seeds or range(0, 5 * len(finals), 5), finals):
        plant(runs, task, f"{variant}_seed{seed}", [f / 2, f, f], final=f)


def test_a_five_seed_cell_gets_a_verdict(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "out"
    plant_cell(runs, "idp", "defaults", [100, 110, 120, 130, 140])
    plant_cell(runs, "idp", "no-shaping", [10, 20, 30, 40, 50])
    assert build(runs, out) == 0
    rows = read_csv(out / "idp_shaping.csv")
    assert [(r["variant"], r["seed"]) for r in rows][:2] == [("defaults", "0"), ("defaults", "5")]
    assert rows[0] == {"variant": "defaults", "seed": "0", "env_steps": "3000", "final": "100",
                       "late": "83.3333", "auc": "83.3333", "best": "100", "n_evals": "3"}
    summary = read_csv(out / "summary.csv")
    assert [(s["env"], s["variant"]) for s in summary] == [("idp", "defaults"),
                                                            ("idp", "no-shaping")]
    assert summary[0]["final_iqm"] == "120" and summary[1]["final_iqm"] == "30"
    assert summary[0]["p_improvement_vs_defaults"] == ""  # the defaults row itself
    assert (summary[1]["p_improvement_vs_defaults"], summary[1]["p_ci_low"],
            summary[1]["p_ci_high"]) == ("1", "1", "1")
    md = (out / "results.md").read_text()
    assert "| 1.00 [1.00, 1.00] | defaults > no-shaping |" in md
    assert "best IQM (max over N evaluations)" in md and "(N = 3)" in md
    assert read_csv(out / "hopper_shaping.csv") == []  # an absent task: header only


def test_a_four_seed_cell_gets_no_verdict(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "out"
    plant_cell(runs, "idp", "defaults", [100, 110, 120, 130, 140])
    plant_cell(runs, "idp", "no-shaping", [10, 20, 30, 40])
    assert build(runs, out) == 0
    cell = read_csv(out / "summary.csv")[1]
    assert (cell["variant"], cell["n_seeds"]) == ("no-shaping", "4")
    assert cell["p_improvement_vs_defaults"] == cell["p_ci_low"] == cell["p_ci_high"] == ""
    md = (out / "results.md").read_text()
    assert ct.NO_VERDICT == "n < 5: no verdict" and ct.NO_VERDICT in md
    assert "defaults > no-shaping" not in md
    assert "| no-shaping | 15 | 3000 | 40.0 |" in md  # the runs are shown


def test_variants_come_from_the_folders_and_are_ordered_by_final(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "out"
    plant_cell(runs, "hopper", "defaults", [10, 20, 30, 40, 50])
    plant_cell(runs, "hopper", "no-model", [60, 70, 80, 90, 95])
    plant_cell(runs, "walker", "defaults", [1.0])
    assert build(runs, out) == 0
    summary = read_csv(out / "summary.csv")
    assert [(s["env"], s["variant"]) for s in summary] == [
        ("hopper", "no-model"), ("hopper", "defaults"), ("walker", "defaults")]
    assert summary[0]["p_improvement_vs_defaults"] == "0"
    md = (out / "results.md").read_text()
    assert "no-model > defaults" in md and (out / "walker_shaping.csv").is_file()
    assert md.index("| no-model | 5 |") < md.index("| defaults | 5 |")


def test_an_incomplete_run_is_listed_and_left_out(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "out"
    plant_cell(runs, "idp", "defaults", [100, 110])
    plant(runs, "idp", "defaults_seed20", [5, 6, 7, 8], final=None)
    assert build(runs, out) == 0
    assert [r["seed"] for r in read_csv(out / "idp_shaping.csv")] == ["0", "5"]
    assert read_csv(out / "summary.csv")[0]["n_seeds"] == "2"
    md = " ".join((out / "results.md").read_text().split())
    assert "Incomplete (no final.json; left out of the CSVs and the statistics): defaults_seed20 " \
           "(evaluated up to step 4000)." in md


def test_no_runs_give_headed_empty_tables(tmp_path):
    (tmp_path / "runs").mkdir()
    assert build(tmp_path / "runs", tmp_path / "out") == 0
    for name in ["idp_shaping.csv", "hopper_shaping.csv"]:
        assert (tmp_path / "out" / name).read_text() == ",".join(ct.RUN_FIELDS) + "\n"
    assert (tmp_path / "out" / "summary.csv").read_text() == ",".join(ct.SUMMARY_FIELDS) + "\n"
    assert "No finished run yet." in (tmp_path / "out" / "results.md").read_text()


def test_two_builds_are_byte_identical(tmp_path):
    runs = tmp_path / "runs"
    plant_cell(runs, "idp", "defaults", [100, 105, 120, 130, 90])
    plant_cell(runs, "idp", "no-shaping", [95, 125, 100, 135, 80])
    assert build(runs, tmp_path / "a") == 0 and build(runs, tmp_path / "b") == 0
    for name in OUTPUTS:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert build(runs, tmp_path / "c", "--seed", "1") == 0
    other_seed = (tmp_path / "c" / "summary.csv").read_text()
    assert (tmp_path / "a" / "summary.csv").read_text() != other_seed


@pytest.mark.parametrize("mistake", ["missing-runs", "out-is-a-file", "reps-0"])
def test_a_mistake_is_one_line_and_exit_2_and_changes_nothing(tmp_path, capsys, mistake):
    runs, out = tmp_path / "runs", tmp_path / "out"
    plant_cell(runs, "idp", "defaults", [100])
    out.mkdir()
    (out / "summary.csv").write_text("kept\n")
    argv = {"missing-runs": ["--runs", str(tmp_path / "nothing"), "--out", str(out)],
            "out-is-a-file": ["--runs", str(runs), "--out", str(out / "summary.csv")],
            "reps-0": ["--runs", str(runs), "--out", str(out), "--reps", "0"]}[mistake]
    assert ct.cli(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert sorted(p.name for p in out.iterdir()) == ["summary.csv"]
    assert (out / "summary.csv").read_text() == "kept\n"


def test_the_committed_tables_rebuild_from_the_committed_runs(tmp_path):
    committed = ROOT / "results" / "claims"
    has_runs = any(ct.DEFAULT_RUNS.glob("*/*_seed*"))
    if not has_runs and not any((committed / name).is_file() for name in OUTPUTS):
        pytest.skip("no runs and no tables committed yet")
    runs = ["--runs", str(ct.DEFAULT_RUNS)] if ct.DEFAULT_RUNS.is_dir() else []
    assert ct.cli([*runs, "--out", str(tmp_path)]) == 0
    for name in OUTPUTS:
        assert (committed / name).is_file(), f"results/claims/{name} is missing: run " \
                                             "python scripts/claims_table.py"
        assert (tmp_path / name).read_bytes() == (committed / name).read_bytes(), \
            f"results/claims/{name} is out of date: run python scripts/claims_table.py"
