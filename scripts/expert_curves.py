"""Periodic evaluations of the SAC expert trainings logged in results/mujoco/expert_training/: one
panel per expert, with the paper's expert and 0.9x of it, and the mean evaluation per block of steps
(the table that folder's README quotes to judge whether a curve still rises).

    python scripts/expert_curves.py                  # prints the block means of every expert
    python scripts/expert_curves.py --plot results/mujoco/expert_training/expert_curves.png

A folder is named <env>_std<s>_<part>; every folder of one env and std is one curve: the parts of a
chain trained across sittings (halfcheetah_std0_part1, _part2, ...) hold their own steps only, and a
run extended in a copy of its folder (walker2d_std0_450k) repeats the steps of the one before, which
the later folder's rows replace.
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from expert_table import paper_expert  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LOGS = ROOT / "results" / "mujoco" / "expert_training"
ENVS = {"hopper": "Hopper-v4", "walker2d": "Walker2d-v4", "halfcheetah": "HalfCheetah-v4"}
FOLDER = re.compile(r"^(?P<env>[a-z0-9]+)_std(?P<std>[0-9.]+)_(?P<part>.+)$")


def part_order(part: str) -> tuple:
    """part1 < part2 < part10; 300k < 450k: the number in the name, then the name."""
    digits = re.findall(r"\d+", part)
    return (int(digits[0]) if digits else 0, part)


def curves(logs: Path = LOGS) -> dict:
    """{(env_id, std): [(step, eval return), ...] in step order}, later folders replacing repeated
    steps."""
    folders = {}
    for d in sorted(p for p in logs.iterdir() if (p / "progress.csv").is_file()):
        m = FOLDER.match(d.name)
        if m is None or m["env"] not in ENVS:
            continue
        folders.setdefault((ENVS[m["env"]], float(m["std"])), []).append((part_order(m["part"]), d))
    out = {}
    for key, parts in folders.items():
        evals = {}
        for _, d in sorted(parts):
            for row in csv.DictReader(open(d / "progress.csv")):
                if row["kind"] == "eval":
                    evals[int(row["step"])] = float(row["return_mean"])
        out[key] = sorted(evals.items())
    return out


def block_means(curve: list, block: int) -> list:
    """[(start, end, n, mean)] of the evaluations at steps in (start, end], for every block that has
    one."""
    blocks = {}
    for step, ret in curve:
        blocks.setdefault((step - 1) // block, []).append(ret)
    return [(b * block, (b + 1) * block, len(r), sum(r) / len(r))
            for b, r in sorted(blocks.items())]


def table(all_curves: dict, block: int) -> str:
    lines = []
    for (env, std), curve in sorted(all_curves.items()):
        lines += [f"{env}, noise std {std:g}: mean evaluation per {block // 1000}k steps", "",
                  "| steps | evaluations | mean |", "|---|---:|---:|"]
        lines += [f"| {a // 1000}k-{b // 1000}k | {n} | {mean:.0f} |"
                  for a, b, n, mean in block_means(curve, block)]
        lines.append("")
    return "\n".join(lines)


def plot(all_curves: dict, out: Path) -> None:
    from plot_style import figure, reference_line, save

    paper = paper_expert()
    keys = sorted(all_curves)
    fig, axes = figure(len(keys))
    for ax, key in zip(axes, keys):
        steps, rets = zip(*all_curves[key])
        ax.plot([s / 1000 for s in steps], rets, lw=1.2, color="tab:red",
                label="periodic evaluation (10 ep.)")
        if key in paper:
            reference_line(ax, paper[key][0], "paper's expert")
            reference_line(ax, 0.9 * paper[key][0], "0.9x the paper's", colour="tab:gray")
        ax.set_title(f"{key[0].split('-')[0]}, noise std {key[1]:g}")
        ax.set_xlabel("SAC steps (thousands)")
    axes[0].set_ylabel("return")
    axes[-1].legend(loc="lower right")
    fig.tight_layout()
    save(fig, out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--logs", type=Path, default=LOGS, help="folder of the expert training logs")
    p.add_argument("--block", type=int, default=50_000, help="steps per block of the block means")
    p.add_argument("--plot", type=Path, default=None, help="also write the curves to this PNG")
    p.add_argument("--force", action="store_true", help="overwrite an existing --plot file")
    a = p.parse_args(argv)
    if not a.logs.is_dir():
        print(f"error: no folder {a.logs}", file=sys.stderr)
        return 2
    if a.block <= 0:
        print(f"error: --block must be positive, got {a.block}", file=sys.stderr)
        return 2
    if a.plot is not None and a.plot.exists() and not a.force:
        print(f"error: {a.plot} exists; pass --force to overwrite it", file=sys.stderr)
        return 2
    all_curves = curves(a.logs)
    if not all_curves:
        print(f"error: no <env>_std<s>_<part>/progress.csv with evaluations in {a.logs}",
              file=sys.stderr)
        return 2
    print(table(all_curves, a.block))
    if a.plot is not None:
        plot(all_curves, a.plot)
        print(f"wrote {a.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
