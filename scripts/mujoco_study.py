"""Table and learning-curve figure of a MuJoCo study, rebuilt from the runs' eval.csv logs.

    python scripts/mujoco_study.py --env-id Hopper-v4 \
        --group "ME-IRL=results/mujoco/hopper_estimators/runs/gail_gp10_seed*" \
                "DAC=results/mujoco/hopper_estimators/runs/dac_seed*" \
        --out results/mujoco/hopper_estimators/hopper

--group takes one or more LABEL=GLOB of run folders (one seed each). The table gives, over seeds,
mean +- std of the best evaluation return (the paper's "best performance"), of the last one and of
the mean of the last three, the discriminator's state at the last evaluation, and the paper's number
for the label where it has one. The figure shows the mean over seeds with a min-max band and the
paper's numbers as dashed lines.
"""

from __future__ import annotations

import csv
import dataclasses
import glob
import sys
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "results" / "paper" / "results.csv"


@dataclasses.dataclass
class Cli:
    group: tuple[str, ...]
    """LABEL=GLOB of run folders, one seed per folder"""
    env_id: str = "Hopper-v4"
    """task of the runs (for the paper's numbers)"""
    num_expert_trajs: int = 10
    """demonstrations of the runs (for the paper's numbers)"""
    out: str | None = None
    """write OUT.md and OUT.png (else print the table only)"""
    max_step: int | None = None
    """use only the evaluations up to this step (runs extended beyond a common budget)"""


def read_eval(run: Path, max_step: int | None = None) -> dict[str, np.ndarray]:
    with open(run / "eval.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if max_step is None or int(r["step"]) <= max_step]
    return {k: np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows])
            for k in rows[0]}


def paper_numbers(env_id: str, n: int) -> dict[str, float]:
    if not PAPER.exists():
        return {}
    with open(PAPER, newline="") as f:
        # the paper calls its method "Ours"
        return {("ME-IRL" if r["method"] == "Ours" else r["method"]): float(r["mean"])
                for r in csv.DictReader(f)
                if r["table"] == "stochastic_main" and r["env_id"] == env_id
                and int(r["num_expert_trajs"]) == n}


def summary(label: str, runs: list[Path], max_step: int | None = None) -> dict:
    logs = [read_eval(r, max_step) for r in runs]
    best = [np.nanmax(g["return_mean"]) for g in logs]
    last = [g["return_mean"][-1] for g in logs]
    last3 = [np.mean(g["return_mean"][-3:]) for g in logs]
    steps = sorted({int(g["step"][-1]) for g in logs})
    fmt = lambda v: f"{np.mean(v):.1f} +- {np.std(v):.1f}"  # noqa: E731
    at_end = lambda k: (f"{np.mean([g[k][-1] for g in logs]):.3g}"  # noqa: E731
                        if k in logs[0] else "nan")
    return {"label": label, "seeds": " ".join(r.name.rsplit("seed", 1)[-1] for r in runs),
            "steps": "/".join(map(str, steps)), "best": fmt(best), "last": fmt(last),
            "last3": fmt(last3), "disc_loss": at_end("disc_loss"), "expert_D": at_end("expert_D"),
            "policy_D": at_end("policy_D"), "absorbing_logit": at_end("absorbing_logit"),
            "alpha": at_end("alpha"), "logs": logs}


def main(cli: Cli) -> int:
    groups = []
    for g in cli.group:
        if "=" not in g:
            print(f"error: --group must be LABEL=GLOB, got {g!r}", file=sys.stderr)
            return 2
        label, pattern = g.split("=", 1)
        runs = sorted((Path(p) for p in glob.glob(pattern) if (Path(p) / "eval.csv").exists()),
                      key=lambda p: int(p.name.rsplit("seed", 1)[-1])
                      if p.name.rsplit("seed", 1)[-1].isdigit() else 0)
        if not runs:
            print(f"error: no run folder with an eval.csv matches {pattern!r}", file=sys.stderr)
            return 2
        groups.append(summary(label, runs, cli.max_step))
    paper = paper_numbers(cli.env_id, cli.num_expert_trajs)
    lines = [f"{cli.env_id}, noise std 0.5, {cli.num_expert_trajs} demonstrations; mean +- std "
             "over seeds.", "",
             "| method | seeds | env steps | best return | last return | mean of last 3 evals | "
             "disc_loss | expert_D | policy_D | absorbing logit | alpha | paper (its budget) |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for s in groups:
        ref = paper.get(s["label"].split()[0], float("nan"))
        lines.append(f"| {s['label']} | {s['seeds']} | {s['steps']} | {s['best']} | {s['last']} | "
                     f"{s['last3']} | {s['disc_loss']} | {s['expert_D']} | {s['policy_D']} | "
                     f"{s['absorbing_logit']} | {s['alpha']} | {ref:.1f} |")
    if "Expert" in paper:
        lines += ["", f"The paper's expert on this task: {paper['Expert']:.1f}."]
    text = "\n".join(lines) + "\n"
    if cli.out:  # the files first: a closed stdout (a pipe into head) must not leave them unwritten
        out = Path(cli.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".md").write_text(text)
        plot(groups, paper, cli.env_id, out.with_suffix(".png"))
    print(text)
    return 0


def plot(groups, paper, env_id, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.2), dpi=100)
    for i, s in enumerate(groups):
        n = min(len(g["step"]) for g in s["logs"])
        steps = s["logs"][0]["step"][:n] / 1000
        r = np.stack([g["return_mean"][:n] for g in s["logs"]])
        color = f"C{i}"
        ax.plot(steps, np.nanmean(r, 0), color=color,
                label=f"{s['label']} ({len(s['logs'])} seeds)")
        if len(r) > 1:
            ax.fill_between(steps, np.nanmin(r, 0), np.nanmax(r, 0), color=color, alpha=0.2)
    for method, style in (("ME-IRL", "--"), ("DAC", ":"), ("Expert", "-.")):
        if method in paper:
            ax.axhline(paper[method], color="k", ls=style, lw=1,
                       label=f"paper {method} ({paper[method]:.0f})")
    ax.set_xlabel("environment steps (thousands)")
    ax.set_ylabel("evaluation return (10 episodes)")
    ax.set_title(f"{env_id}, noise std 0.5: mean over seeds, band = min-max")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Cli)))
