"""Table of the InvertedPendulum-v4 estimator ablation of docs/meirl_mujoco.md (DAC path, seed 0).

    # reads the CSVs beside it, prints markdown
    python studies/mujoco/estimator_ablation/ablation_table.py

Each CSV is the eval.csv of one `python variants/mujoco_variants.py --env-id InvertedPendulum-v4
--seed 0 --reward-shaping none --no-model-rollouts --model-action-ratio 0 ...` run with the flags
listed in RUNS (copied from runs/ablate/).
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
from bench_learning import read_eval  # noqa: E402  (the learning benchmark's eval.csv reader)
from studies.mujoco import tables  # noqa: E402

DIAG = Path(__file__).resolve().parent
# file stem -> (--disc-negatives, --absorbing-lr, --grad-penalty, --policy-reward)
RUNS = {
    "InvertedPendulum-v4_dac_replay_abs3e-2": ("replay", "3e-2", "0", "logit"),
    "InvertedPendulum-v4_dac_gp10": ("replay", "3e-4", "10", "logit"),
    "InvertedPendulum-v4_dac_gp10_abs3e-2": ("replay", "3e-2", "10", "logit"),
    "InvertedPendulum-v4_dac_gp1_abs3e-2": ("replay", "3e-2", "1", "logit"),
    "InvertedPendulum-v4_dac_pa_abs3e-4": ("policy-actions", "3e-4", "0", "logit"),
    "InvertedPendulum-v4_dac_pa_abs3e-2_logit": ("policy-actions", "3e-2", "0", "logit"),
    "InvertedPendulum-v4_dac_pa_abs3e-2_gp1": ("policy-actions", "3e-2", "1", "logit"),
    "InvertedPendulum-v4_dac_pa_abs3e-2_gp10": ("policy-actions", "3e-2", "10", "logit"),
    "InvertedPendulum-v4_dac_pa_abs3e-2_f": ("policy-actions", "3e-2", "0", "f"),
    "InvertedPendulum-v4_dac_pa_abs3e-2_softlogit": ("policy-actions", "3e-2", "0", "soft-logit"),
    "InvertedPendulum-v4_dac_replay_abs3e-2_softlogit": ("replay", "3e-2", "0", "soft-logit"),
    "InvertedPendulum-v4_dac_pa_abs3e-4_softlogit": ("policy-actions", "3e-4", "0", "soft-logit"),
}


def summarise(path: Path) -> dict:
    rows = read_eval(path)
    best = max(rows, key=lambda r: r["return_mean"])
    first_1000 = next((int(r["step"]) for r in rows if r["return_mean"] >= 1000), None)
    return {"steps": int(rows[-1]["step"]), "best": best["return_mean"],
            "best_step": int(best["step"]), "last": rows[-1]["return_mean"],
            "first_1000": first_1000, "policy_D": rows[-1]["policy_D"],
            "abs": rows[-1]["absorbing_logit"]}


HEADER = ["| --disc-negatives | --absorbing-lr | --grad-penalty | --policy-reward | steps | "
          "best (at step) | last | first step at 1000 | last policy D | last absorbing logit |",
          "|---|---|---|---|---:|---:|---:|---:|---:|---:|"]


def row(stem: str, flags: tuple[str, ...], s: dict) -> str:
    """One run's row: its RUNS entry (the four flags) and summary."""
    return (f"| {' | '.join(flags)} | {s['steps']} | {s['best']:.1f} ({s['best_step']}) | "
            f"{s['last']:.1f} | {s['first_1000'] or 'never'} | {s['policy_D']:.3g} | "
            f"{s['abs']:.2f} |")


def main() -> int:
    return tables.print_table(DIAG, RUNS, summarise, HEADER, row)


if __name__ == "__main__":
    sys.exit(tables.cli(__doc__, main))
