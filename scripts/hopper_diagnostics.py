"""The discriminator's state over a run, from its eval.csv: does dying pay, does the temperature
collapse?

    python scripts/hopper_diagnostics.py results/mujoco/hopper_estimators/runs/*/ \
        results/mujoco/reduced_budget/runs/Hopper-v4/*/seed0/

For every evaluation after STARTING_STEP it reads the policy side's mean D and turns it into a logit
(the logit of the mean D, an approximation of the mean per-step logit), and compares it with the
absorbing state's logit: while the per-step logit lies below the absorbing one, a policy whose
reward is that logit earns more by ending the episode. Also the range of returns, of expert_D and
the last alpha.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path


def diagnose(run: Path, after: int = 15000) -> str:
    with open(run / "eval.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) >= after
                and r["policy_D"] not in ("", "nan")]
    if not rows:
        return f"| {run} | no evaluation after step {after} | | | | | |"
    logit = [math.log(float(r["policy_D"]) / (1 - float(r["policy_D"]))) for r in rows]
    absorbing = [float(r["absorbing_logit"]) for r in rows]
    below = sum(lg < ab for lg, ab in zip(logit, absorbing))
    ret = [float(r["return_mean"]) for r in rows]
    expert_d = [float(r["expert_D"]) for r in rows]
    return (f"| {run} | {min(logit):.1f} .. {max(logit):.1f} | {min(absorbing):.1f} .. "
            f"{max(absorbing):.1f} | {below}/{len(rows)} | {min(ret):.0f} .. {max(ret):.0f} | "
            f"{min(expert_d):.2f} .. {max(expert_d):.2f} | {float(rows[-1]['alpha']):.2g} |")


def main(paths: list[str]) -> int:
    runs = [Path(p) for p in paths]
    missing = [str(r) for r in runs if not (r / "eval.csv").is_file()]
    if not runs or missing:
        print("error: give run folders holding an eval.csv (missing: "
              f"{', '.join(missing) or 'none given'})",
              file=sys.stderr)
        return 2
    print("| run | policy-side logit | absorbing logit | evaluations with dying paying | return | "
          "expert_D | last alpha |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in runs:
        print(diagnose(r))
    return 0


def parse_args(argv: list[str] | None = None) -> list[str]:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="*", metavar="RUN_DIR",
                   help="run folders, each holding an eval.csv")
    return p.parse_args(argv).runs


if __name__ == "__main__":
    sys.exit(main(parse_args()))
