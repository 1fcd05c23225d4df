"""Real vs synthetic transitions of an InvertedPendulum-v4 run, read from its checkpoint: how often
does the model's s' end the episode, compared with the environment from similar states?

    python studies/mujoco/synthetic_terminals/synthetic_terminals.py RUN_DIR [--last 100000]

Prints, for D_env and for the newest --last rows of D_gen: the share of terminal transitions, the
mean |pole angle| change per step, and the share of terminal transitions among states with
|angle| > 0.15 (the episode ends at |angle| > 0.2). The question and the measured shares: this
folder's README.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch


def stats(buf: dict, last: int | None = None) -> dict:
    n = buf["size"]
    lo = max(0, n - last) if last else 0
    o, o2 = np.asarray(buf["obs"][lo:n]), np.asarray(buf["next_obs"][lo:n])
    d = np.asarray(buf["terminated"][lo:n]).reshape(-1).astype(bool)
    near = np.abs(o[:, 1]) > 0.15
    return {"rows": n - lo, "terminal": d.mean(), "dangle": np.abs(o2[:, 1] - o[:, 1]).mean(),
            "near": near.mean(), "terminal_near": d[near].mean() if near.any() else float("nan")}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--last", type=int, default=100_000, help="newest D_gen rows to use")
    a = p.parse_args()
    ck_path = Path(a.run_dir) / "checkpoint.pt"
    if not ck_path.is_file():
        print(f"error: {ck_path} does not exist", file=sys.stderr)
        return 2
    ck = torch.load(ck_path, weights_only=False)
    if ck["args"]["env_id"] != "InvertedPendulum-v4":
        print(f"error: {ck_path} is a {ck['args']['env_id']} run; this check reads "
              "InvertedPendulum-v4's pole angle",
              file=sys.stderr)
        return 2
    print(f"step {ck['step']}, absorbing logit {float(ck['absorbing']['logit']):.2f}")
    print("| buffer | rows | terminal share | mean abs angle change | share with abs angle > 0.15 "
          "| terminal share there |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, buf, last in (("D_env", ck["rb"], None), ("D_gen (newest)", ck["gen"], a.last)):
        if buf["size"] == 0:
            print(f"| {name} | 0 | | | | |")
            continue
        s = stats(buf, last)
        print(f"| {name} | {s['rows']} | {s['terminal']:.4f} | {s['dangle']:.4f} | {s['near']:.4f} "
              f"| {s['terminal_near']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
