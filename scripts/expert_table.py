"""Markdown table of the shipped MuJoCo experts (experts/manifest.json) next to the paper's Expert column.

    python scripts/expert_table.py            # prints the table that docs/mujoco_experts.md shows

The paper's stochastic expert returns differ with the number of demonstrations (they are the
returns of the sampled trajectories); the table shows the 10-trajectory row for std 0.5 and the
1000-trajectory row of the deterministic table, the only one the paper gives.
"""

import csv
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "results" / "paper" / "results.csv"
ENVS = ["InvertedPendulum-v4", "InvertedDoublePendulum-v4", "Hopper-v4", "HalfCheetah-v4", "Walker2d-v4"]


def paper_expert() -> dict:
    out = {}
    if not PAPER.is_file():
        return out
    for row in csv.DictReader(open(PAPER)):
        if row["method"] != "Expert":
            continue
        if row["table"] == "stochastic_main" and row["num_expert_trajs"] == "10":
            out[(row["env_id"], 0.5)] = (float(row["mean"]), float(row["std"]))
        if row["table"] == "deterministic_main":
            out[(row["env_id"], 0.0)] = (float(row["mean"]), float(row["std"]))
    return out


def main() -> None:
    manifest = json.loads((ROOT / "experts" / "manifest.json").read_text()) if (ROOT / "experts" / "manifest.json").is_file() else {}
    paper = paper_expert()
    print("| env | noise std | SAC steps | return (50 ep.) | paper expert | ratio |")
    print("|---|---|---|---|---|---|")
    for env in ENVS:
        for std in (0.5, 0.0):
            e = manifest.get(f"{env}__std{std:g}.pt")
            p = paper.get((env, std))
            ptxt = f"{p[0]:.1f} +- {p[1]:.1f}" if p else "n/a"
            if e is None:
                print(f"| {env} | {std:g} | not trained | - | {ptxt} | - |")
                continue
            ratio = f"{e['eval_return_mean'] / p[0]:.2f}" if p and p[0] else "-"
            print(f"| {env} | {std:g} | {e['trained_steps']:,} | {e['eval_return_mean']:.1f} +- "
                  f"{e['eval_return_std']:.1f} | {ptxt} | {ratio} |")


if __name__ == "__main__":
    main()
