"""Does SAC's critic loss in meirl_atari.py runs follow the scale of the reward it is trained on?

    python studies/atari/critic_loss_scale/atari_critic_loss.py \
        --progress studies/atari/spaceinvaders_100k_cnn16/*_progress.csv \
        --out studies/atari/critic_loss_scale/critic_loss.csv

For each progress.csv (the rows logged every 100 agent steps) and its rows after --after-step, the
median and the largest critic loss (`q_loss`, the mean squared TD error of both Q heads), the mean
of |reward_mean| (the batch mean of the reward SAC is trained on) and the Pearson correlation
between log q_loss and log |reward_mean| over the rows. A critic whose loss grows with the reward's
magnitude is fitting larger targets (Q ~ r / (1 - gamma)), not diverging: a divergence would grow
the loss at a fixed reward scale. Reads only the CSVs; the numbers are exact for the committed logs.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
from atari_results import write_csv  # noqa: E402
from runfiles import UsageError, run_cli  # noqa: E402

COLUMNS = ("q_loss", "reward_mean")


@dataclasses.dataclass
class Args:
    progress: tuple[str, ...]
    """progress.csv files of meirl_atari.py runs"""
    after_step: int = 20_000
    """use the rows after this agent step (the first updates fit the critic from scratch)"""
    out: str | None = None
    """CSV to write, one row per file (refused if it exists, unless --force)"""
    force: bool = False
    """overwrite --out"""


def scale_rows(path: Path, after_step: int) -> tuple[np.ndarray, np.ndarray]:
    """(q_loss, |reward_mean|) of the rows of one progress.csv after `after_step` with both
    logged."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in ("global_step", *COLUMNS) if c not in (reader.fieldnames or [])]
        if missing:
            raise UsageError(f"{path}: no column {missing[0]} (not a meirl_atari.py progress.csv)")
        rows = [r for r in reader
                if r["q_loss"] and r["reward_mean"] and int(r["global_step"]) > after_step]
    q = np.array([float(r["q_loss"]) for r in rows])
    r = np.abs(np.array([float(r["reward_mean"]) for r in rows]))
    keep = (q > 0) & (r > 0) & np.isfinite(q) & np.isfinite(r)
    return q[keep], r[keep]


def summarise(q: np.ndarray, r: np.ndarray) -> dict:
    """Median and largest critic loss, mean |reward|, and corr(log q_loss, log |reward|)."""
    return {"rows": int(q.size), "q_loss_median": float(np.median(q)), "q_loss_max": float(q.max()),
            "abs_reward_mean": float(r.mean()),
            "corr_log_q_log_reward": float(np.corrcoef(np.log(q), np.log(r))[0, 1])}


def main(a: Args) -> int:
    paths = [Path(p) for p in a.progress]
    if not paths:
        raise UsageError("give at least one progress.csv")
    for p in paths:
        if not p.is_file():
            raise UsageError(f"{p}: no such file")
    out = Path(a.out) if a.out else None
    if out is not None and out.exists() and not a.force:
        raise UsageError(f"{out} exists (pass --force to overwrite it)")
    rows = []
    for p in paths:
        q, r = scale_rows(p, a.after_step)
        if q.size < 3:
            raise UsageError(f"{p}: fewer than 3 rows after step {a.after_step}")
        rows.append({"file": f"{p.parent.name}/{p.name}", **summarise(q, r)})
    for row in rows:
        print(f"{row['file'][-70:]:70s} q_loss median {row['q_loss_median']:7.1f} "
              f"max {row['q_loss_max']:7.0f}"
              f"  mean |r| {row['abs_reward_mean']:6.2f}  corr {row['corr_log_q_log_reward']:5.2f}")
    if out is not None:
        write_csv(out, [{k: (f"{v:.6g}" if isinstance(v, float) and math.isfinite(v) else v)
                         for k, v in row.items()}
                        for row in rows])
    return 0


def cli(argv: list[str] | None = None) -> int:
    return run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
