"""The tables of results/claims/README.md: each run scored four ways, each cell summed over seeds.

    python scripts/claims_table.py [--runs results/claims/runs] [--out results/claims] \
        [--reps 2000] [--seed 0]

A run is a folder <runs>/<task>/<variant>_seed<k>/ that meirl_mujoco.py wrote; tasks and variants
are whatever folders exist (the tasks idp and hopper always get a table, empty until runs land).
One run's scores, all returns of the deterministic policy:
- final: final.json's return_mean, the policy at the end of the run on fresh episodes whose seeds
  no evaluation used;
- late: the mean of the last 3 periodic evaluations (eval.csv's return_mean);
- auc: the mean over all periodic evaluations;
- best: the max over the N periodic evaluations (eval.csv's best_return on its last row, the running
  max), always shown with its N.
A run without final.json (still running, or stopped) is incomplete: results.md lists it, the CSVs
and the statistics leave it out.

Each (task, variant) cell: the interquartile mean (IQM) of its seeds' final scores with a 95%
percentile bootstrap interval, and the probability of improvement P(defaults > variant), the chance
that a random defaults run beats a random variant run (ties count half), with its interval, each
sample resampled on its own. A verdict needs 5 finished seeds in both cells; with fewer the runs
are shown and the verdict reads "n < 5: no verdict". Every interval draws from
numpy.random.RandomState(--seed) afresh, so a cell's numbers do not depend on which other cells
exist, and two builds are byte-identical.

These are the estimators of rliable 1.2.0 (metrics.aggregate_iqm,
metrics.probability_of_improvement, library.get_interval_estimates with percentile intervals), in
numpy and scipy: rliable seeded with numpy.random.seed(s) draws the same resamples as
RandomState(s) here. tests/test_claims_table.py checks that when rliable is installed (pip install
rliable==1.2.0 pandas==2.3.3; it is not in requirements.txt: it brings arch, statsmodels, pandas
and seaborn, and arch 7.2 fails to import beside pandas 3).

Written to --out: <task>_shaping.csv (one row per finished run), summary.csv (one row per cell) and
results.md (the tables, cells ordered by final IQM).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import re
import sys
import textwrap
from pathlib import Path

import numpy as np
import scipy.stats

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from runfiles import UsageError, check_writable_dir, run_cli  # noqa: E402

DEFAULT_RUNS = ROOT / "results" / "claims" / "runs"
TASKS = ("idp", "hopper")  # always tabulated; any other task folder is added
QUESTION = "shaping"  # <task>_shaping.csv
BASELINE = "defaults"
MIN_SEEDS = 5  # seeds a verdict needs in each of the two cells
LATE_EVALS = 3
CI_SIZE = 0.95
RUN_NAME = re.compile(r"(?P<variant>.+)_seed(?P<seed>\d+)")
RUN_FIELDS = ["variant", "seed", "env_steps", "final", "late", "auc", "best", "n_evals"]
SUMMARY_FIELDS = ["env", "variant", "n_seeds", "final_iqm", "final_ci_low", "final_ci_high",
                  "p_improvement_vs_defaults", "p_ci_low", "p_ci_high"]
NO_VERDICT = f"n < {MIN_SEEDS}: no verdict"
INTRO = (
    "Written by `python scripts/claims_table.py` from the run folders (results/claims/runs/ by "
    "default); do not edit by hand.\n\n"
    "Scores of one run: *final*, the final policy on fresh episodes whose seeds no evaluation "
    f"used; *late*, the mean of the last {LATE_EVALS} periodic evaluations; *AUC*, the mean over "
    "all periodic evaluations; *best*, the max over the run's N periodic evaluations (the measure "
    "of the paper's tables). A cell is the IQM over its seeds; intervals are 95% percentile "
    "bootstrap intervals ({reps} resamples, seed {seed}); "
    f"P({BASELINE} > variant) is the chance that a random {BASELINE} run beats a random variant "
    f"run on *final*, ties counting half. A verdict needs {MIN_SEEDS} finished seeds in both "
    "cells. Cells are ordered by final IQM.")


@dataclasses.dataclass
class Args:
    runs: str | None = None
    """folder of <task>/<variant>_seed<k>/ runs (default results/claims/runs; while that does not
    exist the tables are empty)"""
    out: str = "results/claims"
    """folder for the CSVs and results.md (files of the same names are replaced)"""
    reps: int = 2000
    """bootstrap resamples per interval"""
    seed: int = 0
    """seed of each interval's numpy.random.RandomState"""


# ----------------------------------------------------------------------------------------------
# One run's scores
# ----------------------------------------------------------------------------------------------
def read_eval(run: Path) -> list[dict]:
    """eval.csv's rows as floats ([] while it is missing)."""
    path = Path(run) / "eval.csv"
    if not path.is_file():
        return []
    try:
        with open(path, newline="") as f:
            return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    except (ValueError, TypeError) as e:
        raise UsageError(f"{path} is not an eval.csv of meirl_mujoco.py ({e})") from None


def read_final(run: Path) -> dict | None:
    """final.json, or None while the run has not finished."""
    path = Path(run) / "final.json"
    if not path.is_file():
        return None
    try:
        final = json.loads(path.read_text())
        float(final["return_mean"])
    except (ValueError, KeyError, TypeError) as e:
        raise UsageError(f"{path} is not a final.json of meirl_mujoco.py ({e!r})") from None
    return final


def returns(run: Path) -> np.ndarray:
    rows = read_eval(run)
    if not rows:
        raise UsageError(f"{Path(run) / 'eval.csv'} is missing or has no rows")
    return np.array([r["return_mean"] for r in rows])


def final_score(run: Path) -> float | None:
    """Mean return of the final policy on final.json's fresh episodes; None without final.json."""
    final = read_final(run)
    return None if final is None else float(final["return_mean"])


def late_score(run: Path, k: int = LATE_EVALS) -> float:
    """Mean of the last k periodic evaluations (all of them if there are fewer)."""
    return float(returns(run)[-k:].mean())


def auc_score(run: Path) -> float:
    """Mean over all periodic evaluations: the area under the learning curve per evaluation."""
    return float(returns(run).mean())


def best_score(run: Path) -> tuple[float, int]:
    """(max over the periodic evaluations, their number N): eval.csv's last best_return."""
    rows = read_eval(run)
    if not rows:
        raise UsageError(f"{Path(run) / 'eval.csv'} is missing or has no rows")
    return rows[-1]["best_return"], len(rows)


def score_run(run: Path) -> dict:
    """The RUN_FIELDS of one finished run."""
    m = RUN_NAME.fullmatch(run.name)
    best, n = best_score(run)
    return {"variant": m["variant"], "seed": int(m["seed"]),
            "env_steps": int(read_final(run)["step"]), "final": final_score(run),
            "late": late_score(run), "auc": auc_score(run), "best": best, "n_evals": n}


# ----------------------------------------------------------------------------------------------
# Statistics: rliable's estimators
# ----------------------------------------------------------------------------------------------
def iqm(x) -> float:
    """Interquartile mean: the mean of what is left after a quarter is cut from each end."""
    return float(scipy.stats.trim_mean(np.asarray(x, dtype=float), proportiontocut=0.25, axis=None))


def probability_of_improvement(x, y) -> float:
    """P(X > Y) for X drawn from x and Y from y, a tie counting half."""
    x, y = np.asarray(x, dtype=float)[:, None], np.asarray(y, dtype=float)[None, :]
    return float(np.mean(x > y) + 0.5 * np.mean(x == y))


def bootstrap_ci(stat, samples: list, reps: int, seed: int, size: float = CI_SIZE):
    """(low, high) percentile interval of stat(*samples), each sample resampled with replacement on
    its own (one cell's seeds, one stratum), drawn in rliable's order from RandomState(seed)."""
    rs = np.random.RandomState(seed)
    samples = [np.asarray(s, dtype=float) for s in samples]
    values = np.empty(reps)
    for r in range(reps):
        values[r] = stat(*(s[rs.choice(len(s), len(s), replace=True)] for s in samples))
    alpha = (1.0 - size) / 2
    low, high = np.percentile(values, [100 * alpha, 100 * (1.0 - alpha)])
    return float(low), float(high)


def verdict(p_low: float, p_high: float, variant: str) -> str:
    if p_low > 0.5:
        return f"{BASELINE} > {variant}"
    if p_high < 0.5:
        return f"{variant} > {BASELINE}"
    return "no difference shown (interval holds 0.5)"


# ----------------------------------------------------------------------------------------------
# The tables
# ----------------------------------------------------------------------------------------------
def find_runs(task_dir: Path) -> tuple[list[Path], list[Path]]:
    """(finished, incomplete) run folders of one task, sorted by variant and seed."""
    runs = [p for p in task_dir.iterdir() if p.is_dir() and RUN_NAME.fullmatch(p.name)] \
        if task_dir.is_dir() else []
    runs.sort(key=lambda p: (RUN_NAME.fullmatch(p.name)["variant"],
                             int(RUN_NAME.fullmatch(p.name)["seed"])))
    done = [p for p in runs if (p / "final.json").is_file()]
    return done, [p for p in runs if p not in done]


def summarise_task(task: str, rows: list[dict], reps: int, seed: int) -> list[dict]:
    """SUMMARY_FIELDS of each variant of one task, ordered by final IQM (best first)."""
    finals = {}
    for r in rows:
        finals.setdefault(r["variant"], []).append(r["final"])
    base = finals.get(BASELINE)
    out = []
    for variant, x in finals.items():
        low, high = bootstrap_ci(iqm, [x], reps, seed)
        s = {"env": task, "variant": variant, "n_seeds": len(x), "final_iqm": iqm(x),
             "final_ci_low": low, "final_ci_high": high, "p_improvement_vs_defaults": None,
             "p_ci_low": None, "p_ci_high": None}
        if variant != BASELINE and base is not None and min(len(base), len(x)) >= MIN_SEEDS:
            s["p_improvement_vs_defaults"] = probability_of_improvement(base, x)
            s["p_ci_low"], s["p_ci_high"] = bootstrap_ci(probability_of_improvement, [base, x],
                                                         reps, seed)
        out.append(s)
    return sorted(out, key=lambda s: (-s["final_iqm"], s["variant"]))


def wrap(text: str) -> list[str]:
    """Markdown prose in lines of at most 100 characters, paragraphs kept."""
    paragraphs = [textwrap.fill(p, 100, break_on_hyphens=False, break_long_words=False)
                  for p in text.split("\n\n")]
    return "\n\n".join(paragraphs).splitlines()


def fmt(value) -> str:
    """A CSV field: ints as they are, floats to 6 significant digits, None and nan empty."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def csv_text(fields: list[str], rows: list[dict]) -> str:
    f = io.StringIO()
    w = csv.writer(f, lineterminator="\n")
    w.writerow(fields)
    w.writerows([[fmt(r[k]) for k in fields] for r in rows])
    return f.getvalue()


def span(values) -> str:
    """'a' if all values are a, else 'lo-hi'."""
    lo, hi = min(values), max(values)
    return f"{lo}" if lo == hi else f"{lo}-{hi}"


def env_id(runs: list[Path]) -> str:
    ids = set()
    for p in runs:
        if (p / "args.json").is_file():
            ids.add(json.loads((p / "args.json").read_text()).get("env_id"))
    return ", ".join(sorted(i for i in ids if i))


def last_step(run: Path) -> int:
    rows = read_eval(run)
    return int(rows[-1]["step"]) if rows else 0


def task_markdown(task: str, done: list[Path], incomplete: list[Path], rows: list[dict],
                  summary: list[dict]) -> list[str]:
    name = env_id(done + incomplete)
    lines = [f"## {task}" + (f": {name}" if name else ""), ""]
    if not rows:
        lines += ["No finished run yet.", ""]
    else:
        finals = [read_final(p) for p in done]
        lines += [*wrap(f"final: {span([f['episodes'] for f in finals])} episodes per run, seeds "
                        f"from {span([f['seeds_from'] for f in finals])}; environment steps per "
                        f"run: {span([r['env_steps'] for r in rows])}."), "",
                  "| variant | seeds | final IQM [95% CI] | late IQM | AUC IQM "
                  f"| best IQM (max over N evaluations) | P({BASELINE} > variant) [95% CI] "
                  "| verdict |",
                  "|---|---:|---:|---:|---:|---:|---:|---|"]
        n_base = sum(r["variant"] == BASELINE for r in rows)
        for s in summary:
            cell = [r for r in rows if r["variant"] == s["variant"]]
            if s["variant"] == BASELINE:
                p, v = "", "(reference)"
            elif n_base == 0:
                p, v = "", f"no {BASELINE} run"
            elif s["p_improvement_vs_defaults"] is None:
                p, v = "", NO_VERDICT
            else:
                p = (f"{s['p_improvement_vs_defaults']:.2f} "
                     f"[{s['p_ci_low']:.2f}, {s['p_ci_high']:.2f}]")
                v = verdict(s["p_ci_low"], s["p_ci_high"], s["variant"])
            lines.append(
                f"| {s['variant']} | {s['n_seeds']} | {s['final_iqm']:.1f} "
                f"[{s['final_ci_low']:.1f}, {s['final_ci_high']:.1f}] "
                f"| {iqm([r['late'] for r in cell]):.1f} | {iqm([r['auc'] for r in cell]):.1f} "
                f"| {iqm([r['best'] for r in cell]):.1f} "
                f"(N = {span([r['n_evals'] for r in cell])}) "
                f"| {p} | {v} |")
        lines += ["", "Runs:", "",
                  "| variant | seed | env steps | final | late | AUC "
                  "| best (max over N evaluations) | N |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {r['variant']} | {r['seed']} | {r['env_steps']} | {r['final']:.1f} "
                  f"| {r['late']:.1f} | {r['auc']:.1f} | {r['best']:.1f} | {r['n_evals']} |"
                  for r in rows]
        lines.append("")
    if incomplete:
        listed = [f"{p.name} (evaluated up to step {last_step(p)})" for p in incomplete]
        lines += wrap("Incomplete (no final.json; left out of the CSVs and the statistics): "
                      + ", ".join(listed) + ".") + [""]
    return lines


def build(runs_dir: Path | None, reps: int, seed: int) -> dict[str, str]:
    """{file name: text} of everything written to --out."""
    tasks = list(TASKS)
    if runs_dir is not None and runs_dir.is_dir():
        tasks += sorted(p.name for p in runs_dir.iterdir()
                        if p.is_dir() and p.name not in TASKS and not p.name.startswith("."))
    files, summary = {}, []
    md = ["# The claims: results", "", *wrap(INTRO.format(reps=reps, seed=seed)), ""]
    for task in tasks:
        done, incomplete = find_runs(runs_dir / task) if runs_dir is not None else ([], [])
        rows = [score_run(p) for p in done]
        cells = summarise_task(task, rows, reps, seed)
        files[f"{task}_{QUESTION}.csv"] = csv_text(RUN_FIELDS, rows)
        summary += cells
        md += task_markdown(task, done, incomplete, rows, cells)
    files["summary.csv"] = csv_text(SUMMARY_FIELDS, summary)
    files["results.md"] = "\n".join(md).rstrip("\n") + "\n"
    return files


def main(args: Args) -> int:
    if args.runs is not None and not Path(args.runs).is_dir():
        raise UsageError(f"--runs {args.runs} is not a folder; give the folder of <task>/ run dirs")
    if args.reps < 1:
        raise UsageError(f"--reps must be at least 1, got {args.reps}")
    if not 0 <= args.seed < 2**32:
        raise UsageError(f"--seed must be in [0, 2^32), got {args.seed}")
    out = check_writable_dir(args.out, "--out")
    runs_dir = Path(args.runs) if args.runs is not None else DEFAULT_RUNS
    files = build(runs_dir if runs_dir.is_dir() else None, args.reps, args.seed)
    out.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (out / name).write_text(text)
    print(f"wrote {', '.join(files)} to {out}")
    return 0


def cli(argv: list[str] | None = None) -> int:
    return run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
