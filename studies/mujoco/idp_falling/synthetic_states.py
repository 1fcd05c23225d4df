"""Do a run's synthetic model states stay where the real ones are? Reads checkpoints, no training.

    python studies/mujoco/idp_falling/synthetic_states.py runs/idp/idp_unitscale_seed0 \
        runs/h15/gail_gp10_seed5

For each run folder (a meirl_mujoco.py or variants/mujoco_variants.py run with checkpoint.pt),
prints one row: the share of the synthetic next states stored in D_gen that leave the box of the
real ones in D_env (each coordinate's [min, max], widened by --margin of its width on both sides),
the coordinates that leave it most often, and the largest |s| of each buffer. A model whose rollouts
compound their errors shows up as a share near 1 and synthetic states far larger than any real one;
synthetic states outside the data carry a reward and a critic value that nothing trained on.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
from runfiles import UsageError, load_checkpoint, run_cli  # noqa: E402


@dataclasses.dataclass
class Cli:
    run_dirs: tyro.conf.Positional[list[Path]]
    """meirl_mujoco.py run folders holding checkpoint.pt"""
    margin: float = 0.1
    """widening of the real box on each side, as a fraction of its width"""


def outside_share(real: np.ndarray, synthetic: np.ndarray, margin: float):
    """Share of synthetic rows outside the real rows' per-coordinate box widened by margin * width,
    the same share counting only the coordinates that vary in the real data (a constant one has a
    box of width 0, so any error there counts), and the share per coordinate."""
    lo, hi = real.min(0), real.max(0)
    pad = margin * (hi - lo)
    out = (synthetic < lo - pad) | (synthetic > hi + pad)
    varying = hi > lo
    return float(out.any(1).mean()), float(out[:, varying].any(1).mean()), out.mean(0)


def main(cli: Cli) -> int:
    missing = [str(d) for d in cli.run_dirs if not (d / "checkpoint.pt").is_file()]
    if missing:
        raise UsageError(f"no checkpoint.pt in {', '.join(missing)}")
    if cli.margin < 0:
        raise UsageError(f"--margin must be >= 0, got {cli.margin}")
    print("| run | step | D_env rows | D_gen rows | synthetic s' outside the real box "
          f"(+{cli.margin:.0%}) | the same, varying coordinates only | coordinates most often "
          "outside (share) | max abs s, real | max abs s', synthetic |")
    print("|---|---:|---:|---:|---:|---:|---|---:|---:|")
    for run in cli.run_dirs:
        ck = load_checkpoint(run / "checkpoint.pt")
        rb, gen = ck["rb"], ck["gen"]
        real = np.concatenate([rb["obs"][:rb["size"]], rb["next_obs"][:rb["size"]]])
        synthetic = gen["next_obs"][:gen["size"]]
        if len(synthetic) == 0:
            print(f"| {run} | {ck['step']} | {rb['size']} | 0 | (no synthetic data) | | | "
                  f"{np.abs(real).max():.3g} | |")
            continue
        share, share_varying, per = outside_share(real, synthetic, cli.margin)
        top = np.argsort(-per)[:3]
        coords = ", ".join(f"{i} ({per[i]:.3f})" for i in top if per[i] > 0) or "none"
        print(f"| {run} | {ck['step']} | {rb['size']} | {gen['size']} | {share:.4f} | "
              f"{share_varying:.4f} | {coords} | {np.abs(real).max():.3g} | "
              f"{np.abs(synthetic).max():.3g} |")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main, Cli))
