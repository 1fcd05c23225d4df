"""Markdown tables of the shipped experts (experts/manifest.json, experts/atari/manifest.json)
next to the paper's Expert column.

    python scripts/expert_table.py                  # prints the tables results/README.md shows
    python scripts/expert_table.py --write results/README.md  # rewrites its block between markers

The paper's stochastic expert returns differ with the number of demonstrations (they are the
returns of the sampled trajectories); the table shows the 10-trajectory row for std 0.5 and the
1000-trajectory row of the deterministic table, the only one the paper gives.
"""

import argparse
import csv
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "results" / "paper" / "results.csv"
BEGIN, END = "<!-- expert-table: begin -->", "<!-- expert-table: end -->"
ENVS = ["InvertedPendulum-v4", "InvertedDoublePendulum-v4", "Hopper-v4", "HalfCheetah-v4",
        "Walker2d-v4"]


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
        if row["table"] == "atari":
            out[row["env_id"]] = (float(row["mean"]), float(row["std"]))
    return out


def read_manifest(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def ratio(mean: float, paper: tuple | None) -> str:
    return f"{mean / paper[0]:.2f}" if paper and paper[0] else "-"


def tables() -> str:
    """The MuJoCo table (SAC, 50 evaluation episodes) and the Atari table (PPO, the 10
    demonstration games)."""
    manifest, atari = read_manifest(ROOT / "experts" / "manifest.json"), read_manifest(
        ROOT / "experts" / "atari" / "manifest.json")
    paper = paper_expert()
    lines = ["| env | noise std | SAC steps | return (50 ep.) | paper expert | ratio |",
             "|---|---|---|---|---|---|"]
    for env in ENVS:
        for std in (0.5, 0.0):
            e = manifest.get(f"{env}__std{std:g}.pt")
            p = paper.get((env, std))
            ptxt = f"{p[0]:.1f} +- {p[1]:.1f}" if p else "n/a"
            if e is None:
                lines.append(f"| {env} | {std:g} | not trained | - | {ptxt} | - |")
                continue
            lines.append(f"| {env} | {std:g} | {e['trained_steps']:,} | "
                         f"{e['eval_return_mean']:.1f} +- {e['eval_return_std']:.1f} | {ptxt} | "
                         f"{ratio(e['eval_return_mean'], p)} |")
    lines += ["", "| game | PPO agent steps (policy) | return (10 demo games) | paper expert "
                  "(Dreamer-v2) | ratio |",
              "|---|---|---|---|---|"]
    for game, e in atari.items():
        p = paper.get(e["env_id"])
        ptxt = f"{p[0]:.1f} +- {p[1]:.1f}" if p else "n/a"
        policy = (e.get("evaluated_policy") or {}).get("global_step")
        steps = f"{e['agent_steps']:,}" + (f" ({policy:,})" if policy is not None else "")
        lines.append(f"| {e['env_id']} | {steps} | {e['return_mean']:.1f} +- {e['return_std']:.1f} "
                     f"| {ptxt} | {ratio(e['return_mean'], p)} |")
    return "\n".join(lines) + "\n"


def write_block(path: Path, text: str) -> None:
    """Replace what lies between the BEGIN and END markers of `path` with `text`."""
    doc = path.read_text()
    if doc.count(BEGIN) != 1 or doc.count(END) != 1 or doc.index(BEGIN) > doc.index(END):
        print(f"error: {path} needs one {BEGIN!r} line followed by one {END!r} line",
              file=sys.stderr)
        sys.exit(2)
    head, rest = doc.split(BEGIN)
    path.write_text(head + BEGIN + "\n" + text + END + rest.split(END, 1)[1])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write", type=Path,
                   help="a markdown file whose marked block the tables replace")
    a = p.parse_args(argv)
    if a.write is None:
        print(tables(), end="")
    else:
        write_block(a.write, tables())


if __name__ == "__main__":
    main()
