"""Smoke runs of the MuJoCo benchmark scripts with tiny budgets (their figures come from real runs, not tests)."""

import csv
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import bench_speed  # noqa: E402


def test_bench_speed_tiny_run_writes_both_ratios(tmp_path):
    names = (bench_speed.EXPERT_SAC, bench_speed.SMALL_SAC, "ME-IRL (paper settings)")
    rc = bench_speed.main(bench_speed.Bench(env_id="InvertedPendulum-v4", steps=30, starting_step=20,
                                            variants=names, out=str(tmp_path / "speed")))
    assert rc == 0
    rows = list(csv.DictReader(open(tmp_path / "speed.csv")))
    assert [r["variant"] for r in rows] == list(names)
    assert all(int(r["timed_steps"]) == 30 and float(r["sps"]) > 0 for r in rows)
    assert float(rows[0]["cost_vs_expert_sac"]) == 1.0 and float(rows[1]["cost_vs_small_sac"]) == 1.0
    assert "vs --plain-sac SAC" in (tmp_path / "speed.md").read_text()


def test_bench_speed_rejects_unknown_variant(tmp_path, capsys):
    assert bench_speed.main(bench_speed.Bench(variants=("no such variant",), out=str(tmp_path / "x"))) == 2
    assert "unknown variants" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def write_eval(path, returns):
    path.mkdir(parents=True)
    with open(path / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "return_mean", "reward_corr"])
        for i, r in enumerate(returns):
            w.writerow([1000 * (i + 1), r, 0.5])


def test_bench_learning_aggregates_across_roots_first_root_wins(tmp_path):
    import bench_learning

    a, b = tmp_path / "a", tmp_path / "b"
    write_eval(a / "InvertedPendulum-v4" / "ME-IRL-H1" / "seed0", [10, 30, 20])
    write_eval(b / "InvertedPendulum-v4" / "ME-IRL-H1" / "seed0", [999, 999, 999])  # shadowed by root a
    write_eval(b / "InvertedPendulum-v4" / "DAC" / "seed0", [5, 1000, 1000])
    rc = bench_learning.main(bench_learning.Bench(envs=("InvertedPendulum-v4",), methods=("ME-IRL-H1", "DAC"),
                                                  seeds=(0,), total_timesteps=3000, aggregate_only=True,
                                                  runs_root=str(a), extra_runs_roots=(str(b),), out_dir=str(tmp_path / "o")))
    assert rc == 0
    rows = {r["method"]: r for r in csv.DictReader(open(tmp_path / "o" / "learning.csv"))}
    assert float(rows["ME-IRL-H1"]["best_return_mean"]) == 30 and float(rows["ME-IRL-H1"]["last_return_mean"]) == 20
    assert float(rows["DAC"]["best_return_mean"]) == 1000
    assert (tmp_path / "o" / "learning_InvertedPendulum-v4.png").is_file()


def test_component_table_reads_the_committed_logs(capsys):
    import component_table

    assert component_table.main() == 0
    out = capsys.readouterr()
    assert "missing" not in out.err
    assert out.out.count("\n| Inverted") == len(component_table.RUNS)
