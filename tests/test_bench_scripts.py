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
