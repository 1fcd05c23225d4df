"""Run every check of `tabular.checks`, print one table and write plots + a CSV of all records.

    python -m tabular.verify                       # default: seed 0, runs/tabular_verify/
    python -m tabular.verify --seed 1 --out-dir runs/tabular_verify_seed1
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from runfiles import UsageError, check_writable_dir, run_cli
from tabular import checks


@dataclass
class Args:
    seed: int = 0
    """seed of every random instance"""
    out_dir: str = "runs/tabular_verify"
    """where records.csv and the plots go"""
    force: bool = False
    """replace the outputs of an earlier run in out_dir (refused otherwise)"""
    n_thm1: int = 20
    """random MDPs for Theorem 1 (adversarial ones are added)"""
    n_prop1: int = 8
    """random finite-horizon MDPs for Proposition 1"""
    n_feasible: int = 30
    """random IRL problems for Theorems 2 and 3 (adversarial ones are added)"""
    search_trials: int = 300
    """random draws of the violation search (then a local hill climb of search_refine steps)"""
    search_refine: int = 150
    """hill-climb steps after the random draws of the violation search"""


# beyond these counts one run takes hours; a typo (an extra zero or three) should not start it
MAX_COUNT = 100_000


def validate_args(args: Args) -> None:
    for name in ("n_thm1", "n_prop1", "n_feasible", "search_trials", "search_refine"):
        if not 1 <= getattr(args, name) <= MAX_COUNT:
            raise ValueError(f"--{name.replace('_', '-')} must be in [1, {MAX_COUNT}], got "
                             f"{getattr(args, name)}")
    if not 0 <= args.seed < 2**32:
        raise ValueError(f"--seed must be in [0, 2^32), got {args.seed}")
    try:
        check_writable_dir(args.out_dir, "--out-dir")
    except UsageError as e:
        raise ValueError(str(e)) from None
    existing = os.path.join(args.out_dir, "records.csv")
    if os.path.exists(existing) and not args.force:
        raise ValueError(f"{existing} exists; pass --force to replace it or choose another "
                         "--out-dir")


def run_all(args: Args):
    """All records: (main records, eps-sweep records for the plots)."""
    s = args.seed
    records = []
    records += checks.theorem1_records(checks.theorem1_instances(args.n_thm1, s))
    records += checks.theorem1_contrast_records(seed=s)
    records += checks.proposition1_records(checks.proposition1_instances(args.n_prop1, s), seed=s)
    feasible = checks.feasible_instances(args.n_feasible, s)
    records += checks.theorem23_records(feasible)
    records += checks.theorem2_as_stated_records(feasible)
    records += checks.search_violations(args.search_trials, s, args.search_refine)
    sweeps = checks.eps_sweep_instances(s) + checks.eps_sweep_instances(s, off_support_only=True)
    sweep = checks.theorem23_records(sweeps) + checks.theorem2_as_stated_records(sweeps)
    return records, sweep


def summarise(records):
    """One row per sub-check: (check, kind, instances, worst ratio, verdict, worst instance)."""
    groups = OrderedDict()
    for r in records:
        groups.setdefault(r.check, []).append(r)
    rows = []
    for name, recs in groups.items():
        # among inf ratios, the largest error
        worst = max(recs, key=lambda r: (r.ratio, r.measured))
        if not recs[0].claim:
            verdict = "contrast"
        else:
            bad = sum(r.verdict == "VIOLATED" for r in recs)
            verdict = "holds" if bad == 0 else f"VIOLATED {bad}/{len(recs)}"
        rows.append(
            (name, "claim" if recs[0].claim else "contrast", len(recs), worst.ratio, verdict,
                     worst.instance, worst.measured, worst.bound))
    return rows


def format_table(rows) -> str:
    head = (f"{'check':44s} {'kind':8s} {'instances':>9s} {'worst ratio':>12s}  "
            f"{'(measured':>10s} {'/ bound)':>9s}  verdict")
    lines = [head, "-" * len(head)]
    for name, kind, n, ratio, verdict, _, measured, bound in rows:
        lines.append(f"{name:44s} {kind:8s} {n:9d} {ratio:12.4g}  {measured:10.3g} {bound:9.3g}  "
                     f"{verdict}")
    return "\n".join(lines)


def theorem2_table(records) -> str:
    """Theorem 2 as stated against the proof's construction: the two failure counts (Assumption 1's
    eps_T) and, for every instance where either fails, the LP minimum, the construction's distance
    and the bound."""
    stated = [r for r in records if r.check == "thm2/as_stated"]
    construction = {r.instance: r for r in records if r.check == "thm2/eps_assumption1"}
    n = len(stated)
    n_fail = sum(r.verdict == "VIOLATED" for r in stated)
    n_con = sum(construction[r.instance].verdict == "VIOLATED" for r in stated)
    head = (f"  {'instance':44s} {'LP minimum':>11s} {'construction':>12s} {'bound':>10s}  "
            f"theorem")
    title = "Theorem 2, eps_T of Assumption 1: min over the model's feasible set of ||R^E - Rhat||"
    lines = [title,
             f"  the proof's construction fails (thm2/eps_assumption1): {n_con}/{n}",
             f"  the theorem fails (thm2/as_stated, LP minimum > bound): {n_fail}/{n}", head]
    for r in stated:
        if r.verdict == "VIOLATED" or construction[r.instance].verdict == "VIOLATED":
            lines.append(f"  {r.instance:44s} {r.measured:11.4g} {r.extra['construction']:12.4g} "
                         f"{r.bound:10.4g}  {'fails' if r.verdict == 'VIOLATED' else 'holds'}")
    return "\n".join(lines)


def write_csv(path, records):
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["check", "instance", "measured", "bound", "ratio", "verdict", "claim", "eps_T",
                    "extra"])
        for r in records:
            w.writerow(
                [r.check, r.instance, repr(r.measured), repr(r.bound), repr(r.ratio), r.verdict,
                        r.claim, repr(r.eps_T), json.dumps(r.extra, sort_keys=True)])


def _save(fig, path):
    for ax in fig.axes:
        ax.minorticks_off()
    fig.savefig(path, dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)


SWEEP_YLABELS = {"thm2/": "||R^E - Rhat^E||_inf (reward units)",
                 "thm3/practical_gap_": "value gap (return units)",
                 "thm3/lemma_same_policy_": "value error (return units)"}


def _plot_sweeps(plt, sweep, path):
    checks_to_plot = [("thm2/", "Theorem 2: ||R^E - Rhat^E||"),
                      ("thm3/practical_gap_", "Theorem 3: practical gap (true-T value)"),
                      ("thm3/lemma_same_policy_", "Appendix C lemma (same policy)")]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.07, top=0.93, hspace=0.4, wspace=0.3)
    for row, family in enumerate(("sweep", "sweep_off_support")):
        for col, (prefix, title) in enumerate(checks_to_plot):
            ax = axes[row, col]
            recs = [r for r in sweep if r.extra.get("family") == family
                    and r.check.startswith(prefix)
                    and r.check[len(prefix):] in ("eps_assumption1", "eps_worst")]
            meas = [r for r in recs if r.check.endswith("eps_worst")]
            x = [r.eps_T for r in meas]
            ax.loglog(x, [r.measured for r in meas], "ko-",
                      label="the proof's construction" if prefix == "thm2/" else "measured")
            if prefix == "thm2/":
                lp = [r for r in sweep if r.extra.get("family") == family
                      and r.check == "thm2/as_stated"]
                # a minimum of 0 (R^E feasible under That, to round-off) is left out of the log axis
                ax.loglog([r.extra["eps_worst"] for r in lp],
                          [r.measured if r.measured > 1e-9 else np.nan for r in lp], "g^-",
                          label="min over the model's feasible set (LP)")
            for eps_name, style in (("eps_worst", "b--"), ("eps_assumption1", "r:")):
                rs = [r for r in recs if r.check.endswith(eps_name)]
                # a zero bound (eps_T = 0) has no place on a log axis: leave that point out
                ax.loglog(x, [r.bound if r.bound > 0 else np.nan for r in rs], style,
                          label=f"paper's bound, eps_T = {eps_name[4:]}")
            ax.set_xlabel("eps_T (worst case over (s, a))")
            ax.set_ylabel(SWEEP_YLABELS[prefix])
            ax.set_title(f"{title}\n{family}", fontsize=9)
            ax.legend(fontsize=7)
    _save(fig, path)


def _plot_scatter(plt, records, path):
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.12, top=0.95, wspace=0.3)
    for ax, eps_name in zip(axes, ("eps_worst", "eps_assumption1")):
        for prefix, marker in (("thm2/", "o"), ("thm3/practical_gap_", "s"),
                               ("thm3/lemma_same_policy_", "^")):
            rs = [r for r in records if r.check == prefix + eps_name and r.measured > 0]
            floor = 1e-6
            x = [max(r.eps_T, floor) for r in rs]
            ratio = [min(r.ratio, 1e6) for r in rs]
            colors = ["red" if r.verdict == "VIOLATED" else "tab:blue" for r in rs]
            ax.scatter(x, ratio, marker=marker, c=colors, s=18, label=prefix.rstrip("_/"))
        n_zero = sum(r.eps_T == 0 and r.verdict == "VIOLATED" for r in records
                     if r.check.endswith(eps_name))
        if n_zero:
            ax.annotate(f"{n_zero} violations with eps_T = 0 (ratio inf)", (1e-6, 1e6), fontsize=8,
                        color="red", xytext=(5, -12), textcoords="offset points")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"eps_T = {eps_name[4:]} (0 drawn at 1e-6)")
        ax.set_ylabel("measured / bound (inf drawn at 1e6; red = violation)")
        ax.legend(fontsize=8)
    _save(fig, path)


def _plot_thm1_prop1(plt, records, path):
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.13, top=0.88, wspace=0.25)
    wm = [r for r in records if r.check == "thm1/wrong_model_contrast"]
    axes[0].loglog([r.eps_T for r in wm], [r.measured for r in wm], "ko", ms=4, label="measured")
    axes[0].loglog([r.eps_T for r in wm], [r.bound for r in wm], "b_",
                   label="2 g TV span(phi)/(1-g)")
    axes[0].set_xlabel("TV(T, That) (max over (s, a))")
    axes[0].set_title("Thm 1 contrast: shaping with a wrong model\nmax |A_R - A_Rhat|", fontsize=9)
    axes[0].legend(fontsize=8)
    ss = [r for r in records if r.check == "thm1/sampled_successors_contrast"]
    axes[1].loglog([r.extra["n_samples"] for r in ss], [r.measured for r in ss], "ko", ms=4)
    axes[1].set_xlabel("sampled successors n per (s, a)")
    axes[1].set_title("Thm 1 contrast: sample-based shaping\nmax |A_R - A_Rhat|", fontsize=9)
    fd = [r for r in records if r.check == "prop1/finite_data"]
    axes[2].loglog([r.extra["n_traj"] for r in fd], [r.measured for r in fd], "ko", ms=4,
                   label="finite data (rel. error)")
    n = np.array(sorted({r.extra["n_traj"] for r in fd}), dtype=float)
    axes[2].loglog(n, np.median([r.measured for r in fd if r.extra["n_traj"] == n[0]])
                   * np.sqrt(n[0] / n),
                   "b--", label="1/sqrt(N)")
    pop = [r.measured for r in records if r.check == "prop1/population"]
    axes[2].axhline(max(max(pop), 1e-17), color="g", label="population (exact occupancy)")
    axes[2].set_xlabel("expert trajectories N")
    axes[2].set_title("Prop 1: ||grad L_IRL + 2 grad L_disc|| / ||grad L_IRL||", fontsize=9)
    axes[2].legend(fontsize=8)
    _save(fig, path)


def write_plots(out_dir, records, sweep):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # minor ticks over many log decades make up most of the drawing time; they carry no numbers
    plt.rcParams.update({"xtick.minor.visible": False, "ytick.minor.visible": False})
    _plot_sweeps(plt, sweep, os.path.join(out_dir, "thm23_eps_sweep.png"))
    _plot_scatter(plt, records + sweep, os.path.join(out_dir, "thm23_ratio_vs_eps.png"))
    _plot_thm1_prop1(plt, records, os.path.join(out_dir, "thm1_prop1.png"))


def main(args: Args) -> int:
    try:
        validate_args(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    records, sweep = run_all(args)
    rows = summarise(records + sweep)
    print(format_table(rows))
    print("\n" + theorem2_table(records + sweep))
    os.makedirs(args.out_dir, exist_ok=True)
    write_csv(os.path.join(args.out_dir, "records.csv"), records + sweep)
    write_plots(args.out_dir, records, sweep)
    violated = [r for r in rows if r[4].startswith("VIOLATED")]
    print(f"\n{len(records) + len(sweep)} records, {len(violated)} claimed sub-checks with "
          f"violations; seed {args.seed}; {time.perf_counter() - t0:.1f} s; outputs in "
          f"{args.out_dir}/")
    for name, _, _, ratio, verdict, inst, _, _ in violated:
        print(f"  {name}: {verdict} (worst ratio {ratio:.3g} on {inst})")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main, Args))
