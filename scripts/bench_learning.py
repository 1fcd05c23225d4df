"""ME-IRL vs the DAC flag on stochastic MuJoCo: runs, a table next to the paper's numbers, and
plots.

    python scripts/bench_learning.py                   # the paper budget: 100k steps, seeds 0 5 10
    nohup python scripts/bench_learning.py --total-timesteps 5000 --seeds 0 5 \
        --envs InvertedPendulum-v4 InvertedDoublePendulum-v4 > runs/bench_learning.log 2>&1 &
    python scripts/bench_learning.py --aggregate-only  # only rebuild table and plots

Runs go one after another (two CPU cores), each in its own process (`python meirl_mujoco.py` where a
method's flags are all that file's, else `python variants/mujoco_variants.py`, the engine) under
--runs-root/<env>/<method>/seed<k>/; rerunning the command resumes unfinished runs from their
checkpoints and skips finished ones, so it can be stopped and restarted at any time. A task whose
shipped expert is missing is skipped with a message. Methods:
  ME-IRL: the defaults of meirl_mujoco.py (transition-aware shaping, model rollouts, action mixing);
  DAC:    --reward-shaping none --no-model-rollouts --model-action-ratio 0 (R(s,a) only, plain SAC);
  no-rollouts / no-shaping / no-mixing: ME-IRL without one of its model uses (component ablation);
  ME-IRL-H1, ME-IRL-GP10, ME-IRL-H1-GP10, DAC-GP10: deviations from the paper's table (see METHODS).
Table: best evaluation return (the paper's "best performance") and last evaluation return, mean and
std over seeds, next to the paper's stochastic_main rows (10 expert trajectories) of results.csv.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
import meirl_mujoco as mm  # noqa: E402
import mujoco_demos as md  # noqa: E402

PAPER_CSV = ROOT / "results" / "paper" / "results.csv"
DAC_FLAGS = ["--reward-shaping", "none", "--no-model-rollouts", "--model-action-ratio", "0"]
METHODS = {
    "ME-IRL": [],
    "DAC": DAC_FLAGS,
    # component ablations: ME-IRL with one of its three model uses removed
    # the paper's mbirl_sac: no synthetic data in the SAC batch
    "no-rollouts": ["--no-model-rollouts"],
    # DAC's reward R(s,a), with rollouts and action mixing
    "no-shaping": ["--reward-shaping", "none"],
    "no-mixing": ["--model-action-ratio", "0"],  # no Section 4.2 action mixing
    # settings that deviate from the paper's table (docs/meirl_mujoco.md, "Learning")
    "ME-IRL-H1": ["--horizon", "1"],  # 1-step synthetic rollouts instead of H = 4
    # DAC's gradient penalty (lambda 10) on the discriminator
    "ME-IRL-GP10": ["--grad-penalty", "10"],
    "ME-IRL-H1-GP10": ["--horizon", "1", "--grad-penalty", "10"],
    # DAC with its own paper's gradient penalty (lambda 10)
    "DAC-GP10": [*DAC_FLAGS, "--grad-penalty", "10"],
}
PAPER_NAME = {"ME-IRL": "Ours", "DAC": "DAC", "ME-IRL-H1": "Ours", "ME-IRL-GP10": "Ours",
              "ME-IRL-H1-GP10": "Ours", "DAC-GP10": "DAC"}


@dataclasses.dataclass
class Bench:
    envs: tuple[str, ...] = ("InvertedPendulum-v4", "InvertedDoublePendulum-v4", "Hopper-v4")
    """tasks, run in this order"""
    methods: tuple[str, ...] = ("ME-IRL", "DAC")
    """methods (see METHODS)"""
    seeds: tuple[int, ...] = (0, 5, 10)
    """seeds (the paper's table: 0, 5, 10)"""
    total_timesteps: int = 100_000
    """env steps per run for the pendulums (paper: 100k)"""
    hopper_timesteps: int = 100_000
    """env steps per run for Hopper-v4 (paper: 1M)"""
    noise_std: float = 0.5
    """dynamics noise of the stochastic setting"""
    num_expert_trajs: int = 10
    """expert trajectories"""
    eval_episodes: int = 10
    """episodes per evaluation"""
    eval_every: int | None = None
    """steps between evaluations (default: meirl_mujoco's, the paper's 1k pendulums / 10k others)"""
    runs_root: str = "runs/bench_learning"
    """where the runs go"""
    extra_runs_roots: tuple[str, ...] = ()
    """read-only roots searched after runs_root when aggregating (e.g. committed logs under
    results/)"""
    out_dir: str = "results/mujoco"
    """where learning.csv, learning.md and learning.png go"""
    aggregate_only: bool = False
    """skip training, only rebuild table and plots from existing runs"""


def steps_for(b: Bench, env_id: str) -> int:
    return b.hopper_timesteps if env_id == "Hopper-v4" else b.total_timesteps


def run_dir(b: Bench, env_id: str, method: str, seed: int, root: Path | None = None) -> Path:
    """A run's directory under root (default: the runs_root that training writes to)."""
    return (root or ROOT / b.runs_root) / env_id / method / f"seed{seed}"


def trainer(method: str) -> str:
    """The file that runs a method: meirl_mujoco.py where its flags are all that file's, else the
    engine variants/mujoco_variants.py (whose Args extends meirl_mujoco's)."""
    own = {"--" + f.name.replace("_", "-") for f in dataclasses.fields(mm.Args)}
    flags = {f for f in METHODS[method] if f.startswith("--")}
    return "meirl_mujoco.py" if flags <= own else "variants/mujoco_variants.py"


def in_repo(path: Path) -> str:
    """A run folder as the trainer is given it (its working directory is the repository):
    relative to the repository when inside it, so its args.json and run_info.json hold no machine
    paths."""
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def read_eval(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def train(b: Bench) -> None:
    envs = []
    for env_id in b.envs:
        try:
            md.shipped_expert(env_id, b.noise_std)
            envs.append(env_id)
        except md.DemoError as e:
            print(f"skip {env_id}: {e}", flush=True)
    # seed-major order: a stopped benchmark leaves whole seeds (every task and method), not a
    # missing task
    for seed in b.seeds:
        for env_id in envs:
            for method in b.methods:
                d = run_dir(b, env_id, method, seed)
                total = steps_for(b, env_id)
                rows = read_eval(d / "eval.csv")
                if rows and rows[-1]["step"] >= total:
                    print(f"done already: {d}", flush=True)
                    continue
                resume = ["--resume"] if (d / "checkpoint.pt").is_file() else []
                if not resume and d.exists():
                    print(f"skip {d}: exists without a checkpoint (remove it to rerun)", flush=True)
                    continue
                cmd = [sys.executable, str(ROOT / trainer(method)), "--env-id", env_id,
                       "--seed", str(seed),
                       "--noise-std", str(b.noise_std), "--num-expert-trajs",
                       str(b.num_expert_trajs), "--total-timesteps", str(total), "--eval-episodes",
                       str(b.eval_episodes), "--checkpoint-every",
                       "1000" if env_id != "Hopper-v4" else "10000", "--run-dir", in_repo(d),
                       *METHODS[method], *resume,
                       *(["--eval-every", str(b.eval_every)] if b.eval_every else [])]
                print("run:", " ".join(cmd[1:]), flush=True)
                r = subprocess.run(cmd, cwd=ROOT)
                if r.returncode != 0:
                    print(f"run failed with exit code {r.returncode}: {d}", flush=True)


def paper_numbers(num_trajs: int) -> dict:
    out = {}
    if PAPER_CSV.is_file():
        with open(PAPER_CSV, newline="") as f:
            for r in csv.DictReader(f):
                if r["table"] == "stochastic_main" and int(r["num_expert_trajs"]) == num_trajs:
                    out[(r["env_id"], r["method"])] = (float(r["mean"]), float(r["std"]),
                                                       r["env_steps"])
    return out


def aggregate(b: Bench) -> None:
    paper = paper_numbers(b.num_expert_trajs)
    roots = [ROOT / b.runs_root, *(ROOT / r for r in b.extra_runs_roots)]
    out = ROOT / b.out_dir
    out.mkdir(parents=True, exist_ok=True)
    table = []
    curves = {}
    for env_id in b.envs:
        for method in b.methods:
            runs = {s: next((r for r in (read_eval(run_dir(b, env_id, method, s, d) / "eval.csv")
                                         for d in roots) if r),
                            []) for s in b.seeds}
            runs = {s: r for s, r in runs.items() if r}
            if not runs:
                continue
            # compare seeds at the same budget
            common = int(min(r[-1]["step"] for r in runs.values()))
            best = [max(x["return_mean"] for x in r if x["step"] <= common) for r in runs.values()]
            final = [next(x["return_mean"] for x in r if x["step"] == common)
                     for r in runs.values()]
            corr = [next(x["reward_corr"] for x in r if x["step"] == common) for r in runs.values()]
            p = paper.get((env_id, PAPER_NAME.get(method, "")), (float("nan"), float("nan"), ""))
            e = paper.get((env_id, "Expert"), (float("nan"), float("nan"), ""))
            shipped = shipped_expert(env_id, b.noise_std)
            table.append({"env_id": env_id, "method": method, "seeds": " ".join(map(str, runs)),
                          "env_steps": common, "best_return_mean": np.mean(best),
                          "best_return_std": np.std(best), "last_return_mean": np.mean(final),
                          "last_return_std": np.std(final), "reward_corr_last": np.nanmean(corr)
                          if np.isfinite(corr).any() else float("nan"),
                          "paper_mean": p[0], "paper_std": p[1], "paper_env_steps": p[2],
                          "expert_mean": shipped[0], "expert_std": shipped[1],
                          "paper_expert_mean": e[0], "paper_expert_std": e[1]})
            steps = [x["step"] for x in next(iter(runs.values())) if x["step"] <= common]
            ys = np.array([[x["return_mean"] for x in r if x["step"] <= common][: len(steps)]
                           for r in runs.values()])
            curves.setdefault(env_id, {})[method] = (np.array(steps), ys.mean(0), ys.std(0), p[0],
                                                     len(runs))
    if not table:
        print("no runs to aggregate yet")
        return
    with open(out / "learning.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items()}
                    for r in table)
    lines = [f"Stochastic MuJoCo (noise std {b.noise_std:g}), {b.num_expert_trajs} expert "
             "trajectories; mean +- std over seeds; measured on 2 CPU cores, no GPU.", "",
             "| env | method | seeds | env steps | best return | last return | reward corr | paper "
             "(steps) | expert (shipped) | paper expert |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in table:
        lines.append(f"| {r['env_id']} | {r['method']} | {r['seeds']} | {r['env_steps']} | "
                     f"{r['best_return_mean']:.1f} +- {r['best_return_std']:.1f} | "
                     f"{r['last_return_mean']:.1f} +- {r['last_return_std']:.1f} | "
                     f"{r['reward_corr_last']:.2f} | {r['paper_mean']:.1f} +- {r['paper_std']:.1f} "
                     f"({r['paper_env_steps']}) | {r['expert_mean']:.1f} +- {r['expert_std']:.1f} "
                     f"| {r['paper_expert_mean']:.1f} +- {r['paper_expert_std']:.1f} |")
    (out / "learning.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    plot_curves(curves, b, out / "learning.png")


def shipped_expert(env_id: str, noise_std: float) -> tuple[float, float]:
    """Mean and std of the 50-episode return of the expert whose demonstrations the runs imitate
    (experts/manifest.json)."""
    manifest = ROOT / "experts" / "manifest.json"
    entry = json.loads(manifest.read_text()).get(
        f"{env_id}__std{noise_std:g}.pt") if manifest.is_file() else None
    return (entry["eval_return_mean"], entry["eval_return_std"]) if entry else (float("nan"),
                                                                                float("nan"))


def plot_curves(curves: dict, b: Bench, path: Path) -> None:
    """One panel per task: mean +- std over seeds of each method, the paper's best as dashed lines,
    the shipped expert's return dotted; one legend under the panels."""
    from plot_style import COLOURS, band, figure, reference_line, save

    fig, axes = figure(len(curves), height_in=3.6)
    legend = {}
    for ax, (env_id, by_method) in zip(axes, curves.items()):
        drawn = set()
        for method, (x, m, s, paper_best, _) in by_method.items():
            colour = band(ax, x / 1000, m, s, method, COLOURS.get(method))
            name = PAPER_NAME.get(method)
            if np.isfinite(paper_best) and name not in drawn:  # one line per paper row
                drawn.add(name)
                reference_line(ax, paper_best,
                               f"paper {'ME-IRL' if name == 'Ours' else name} (best)", colour)
        expert = shipped_expert(env_id, b.noise_std)[0]
        if np.isfinite(expert):
            reference_line(ax, expert, "shipped expert", "grey", kind="expert")
        counts = {n for (*_, n) in by_method.values()}
        seeds = " / ".join(f"{n}" for n in sorted(counts, reverse=True))
        ax.set_title(f"{env_id} ({seeds} seed{'s' if max(counts) > 1 else ''})")
        ax.set_xlabel("env steps (thousands)")
        legend.update(zip(*reversed(ax.get_legend_handles_labels())))
    axes[0].set_ylabel("return (mean of 10 eval episodes)")
    fig.legend(list(legend.values()), list(legend), loc="lower center", ncol=min(len(legend), 5),
               frameon=False)
    fig.suptitle(f"noise std {b.noise_std:g}, {b.num_expert_trajs} expert trajectories; band: +-1 "
                 "std over seeds",
                 fontsize=9)
    fig.tight_layout(rect=(0, 0.06 * (1 + (len(legend) - 1) // 5), 1, 1))
    save(fig, path)


def main(b: Bench) -> int:
    unknown = [m for m in b.methods if m not in METHODS]
    if unknown or b.total_timesteps <= 0 or b.hopper_timesteps <= 0 or not b.seeds:
        print(f"error: unknown methods {unknown} or empty seeds / non-positive budget",
              file=sys.stderr)
        return 2
    try:
        for env_id in b.envs:
            md.check_env_id(env_id)
    except md.DemoError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not b.aggregate_only:
        train(b)
    aggregate(b)
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Bench)))
