"""Table of the model-component ablation of docs/meirl_mujoco.md (seed 0).

    python studies/mujoco/components/component_table.py  # reads the CSVs beside it, prints markdown

Which of ME-IRL's three uses of the model makes it worse than DAC on the stochastic pendulums? Each
CSV is the eval.csv of one `python variants/mujoco_variants.py --env-id <env> --seed 0 --noise-std
0.5` run with the flags in RUNS (copied from runs/ablation/ and runs/probe/; the bench_learning.py
method names are given where a run came from `scripts/bench_learning.py --methods ...`).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
from bench_learning import read_eval  # noqa: E402  (the learning benchmark's eval.csv reader)
from studies.mujoco import tables  # noqa: E402

DIR = Path(__file__).resolve().parent
# file stem -> (what differs from the defaults, flags)
RUNS = {
    "InvertedDoublePendulum-v4_ME-IRL": ("ME-IRL, paper defaults (H = 4)", ""),
    "InvertedDoublePendulum-v4_no-rollouts": ("no synthetic data in SAC batches",
                                              "--no-model-rollouts"),
    "InvertedDoublePendulum-v4_no-shaping": ("DAC reward R(s,a), rollouts and mixing kept",
                                             "--reward-shaping none"),
    "InvertedDoublePendulum-v4_h1": ("1-step rollouts", "--horizon 1"),
    "InvertedDoublePendulum-v4_ratio01": ("synthetic share up to 0.1, not 0.5",
                                          "--max-synthetic-ratio 0.1"),
    "InvertedDoublePendulum-v4_mean": ("rollouts on the elite mean, no sampled noise",
                                       "--rollout-sampling mean"),
    "InvertedPendulum-v4_no-rollouts": ("no synthetic data in SAC batches", "--no-model-rollouts"),
}


def summarise(path: Path) -> dict:
    rows = read_eval(path)
    best = max(rows, key=lambda r: r["return_mean"])
    at = {int(r["step"]): r for r in rows}
    finite = [r["alpha"] for r in rows if math.isfinite(r["alpha"])]
    return {"steps": int(rows[-1]["step"]), "best": best["return_mean"],
            "best_step": int(best["step"]), "r10k": at[10000]["return_mean"] if 10000 in at
            else float("nan"), "last": rows[-1]["return_mean"],
            "alpha_max": max(finite), "ent": rows[-1]["entropy_real"]}


HEADER = ["| env | run | flags | steps | best (at step) | return at 10k | last | max alpha | "
          "last entropy (real s) |",
          "|---|---|---|---:|---:|---:|---:|---:|---:|"]


def row(stem: str, entry: tuple[str, str], s: dict) -> str:
    """One run's row: its environment, RUNS entry (what differs, flags) and summary."""
    what, flags = entry
    env = stem.split("_")[0].replace("-v4", "")
    return (f"| {env} | {what} | `{flags}` | {s['steps']} | {s['best']:.1f} "
            f"({s['best_step']}) | {s['r10k']:.1f} | {s['last']:.1f} | "
            f"{s['alpha_max']:.2f} | {s['ent']:.2f} |")


def main() -> int:
    return tables.print_table(DIR, RUNS, summarise, HEADER, row)


if __name__ == "__main__":
    sys.exit(tables.cli(__doc__, main))
