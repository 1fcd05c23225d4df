"""Tabular comparison of the paper's reward forms: return fraction, reward correlation,
f vs the expert's soft advantage and reward transfer, against the number of demonstrations and
the degree of stochasticity, on random Dirichlet MDPs (reward R(s, a), or R(s) in random_state)
and on the slippery gridworld (docs/tabular_irl.md has the findings).

    python -m tabular.experiments                 # default run, writes runs/tabular_experiments/
    python -m tabular.experiments --quick --out-dir /tmp/tab_quick
    python -m tabular.experiments --force         # replace an earlier run's outputs

Outputs: results.csv (one row per run), summary.csv and summary.md (mean and std over seeds, and
paired differences transition-aware minus each baseline, also in paired.csv), state_only_check.csv
(is the expert an equilibrium of f = R(s)?), tabular_irl.png (return fraction vs demos and vs
stochasticity, reward and advantage correlation vs demos, transfer vs stochasticity; one curve per
reward form, band = std over seeds), run_info.json (arguments, wall and CPU time, load).
Every number depends only on (--seed, seed index, setting), not on --workers or run order.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import sys
import time

# one BLAS thread per worker: the runs are tiny and the pool already uses the cores
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from runfiles import UsageError, check_writable_dir, run_cli
from tabular.irl import (
    REWARD_FORMS,
    IRLConfig,
    evaluate,
    reward_table,
    run_irl,
    sample_trajectories,
    state_only_equilibrium_check,
    transfer_return_fraction,
)
from tabular.mdp import TabularMDP, gridworld, random_mdp, random_transition
from tabular.solvers import policy_entropy, soft_value_iteration

METRICS = ("return_fraction", "reward_corr", "adv_corr", "adv_rmse", "transfer_fraction",
           "final_loss")
FORM_LABELS = {
    "transition_aware": "transition-aware (ours)",
    "state_action": "state-action (DAC-like)",
    "state_only": "state-only R(s)",
    "sampled_shaping": "sampled s' shaping",
    "airl_state_only": "AIRL state-only R(s)+sampled s'",
    "transition_aware_state_only": "transition-aware state-only R(s)",
}
TABLE_FORMS = REWARD_FORMS[:4]  # the paper's Table 1 rows
# the two shaped state-only forms only make sense where the true reward is state-only
FORMS_BY_ENV = {"random": TABLE_FORMS, "gridworld": REWARD_FORMS, "random_state": REWARD_FORMS}
ENVS = tuple(FORMS_BY_ENV)


@dataclasses.dataclass
class Args:
    out_dir: str = "runs/tabular_experiments"
    """where the table, plots and per-run CSV go"""
    quick: bool = False
    """tiny budget for tests (2 seeds, 2 values per sweep, 10-state MDPs, 5 iterations); flags
    given keep their value"""
    force: bool = False
    """replace the outputs of an earlier run in out_dir (refused otherwise)"""
    plots: bool = True
    """write the PNG plots (--no-plots skips them)"""
    seed: int = 0
    """base seed; MDPs, demos and generator samples derive from (seed, seed index)"""
    n_seeds: int = 5
    """MDP instances (seeds) per setting"""
    workers: int = 2
    """worker processes (results do not depend on it)"""
    n_iterations: int = 100
    """generator updates per IRL run"""
    disc_steps: int = 5
    """Adam steps on L_disc per generator update"""
    lr: float = 0.05
    """Adam step size of the discriminator"""
    gen_trajs: int = 20
    """generator trajectories per iteration"""
    horizon: int = 25
    """steps per trajectory (expert and generator)"""
    n_states: int = 30
    """states of the random MDPs (the gridworld is 5 x 5)"""
    n_actions: int = 4
    """actions of the random MDPs"""
    gamma: float = 0.9
    """discount"""
    reward_scale: float = 2.0
    """true reward of the random MDPs ~ U[-scale, scale]"""
    state_reward_branching: int = 4
    """successors per (s, a) in random_state MDPs (with all S successors and a state-only reward,
    near-uniform T makes every policy equally good and the return fraction meaningless)"""
    grid_reward: float = 3.0
    """true reward per step at the gridworld goal"""
    demos: tuple[int, ...] = (1, 3, 10, 30, 100, 300, 1000)
    """numbers of expert trajectories for the demonstration sweep"""
    demos_stoch_sweep: int = 3
    """expert trajectories for the stochasticity sweep"""
    random_concentrations: tuple[float, ...] = (0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 100.0)
    """Dirichlet concentrations of the random-MDP stochasticity sweep (0 = deterministic)"""
    random_concentration: float = 1.0
    """concentration of the random MDPs in the demonstration sweep"""
    grid_slips: tuple[float, ...] = (0.0, 0.1, 0.2, 0.4, 0.6)
    """slip probabilities of the gridworld stochasticity sweep"""
    grid_slip: float = 0.2
    """slip of the gridworld in the demonstration sweep"""
    ablation_demos: int = 10
    """expert trajectories for the generator-reward ablation (f vs f - log pi)"""


QUICK = dict(
    n_seeds=2, n_iterations=5, demos=(1, 30), random_concentrations=(0.0, 1.0),
    grid_slips=(0.0, 0.4), n_states=10, gen_trajs=5, horizon=10, ablation_demos=3,
)


def apply_quick(args: Args, explicit: set[str]) -> Args:
    """--quick's small budget for every field the user did not give explicitly."""
    return dataclasses.replace(args, **{k: v for k, v in QUICK.items() if k not in explicit})


def explicit_fields(argv: list[str]) -> set[str]:
    """Field names of the flags on a command line (`--n-seeds 5`, `--n-seeds=5`, `--no-plots`)."""
    names = set()
    for token in argv:
        if token.startswith("--"):
            name = token[2:].split("=", 1)[0].replace("-", "_")
            names.add(name[3:] if name.startswith("no_") else name)
    return names


def memory_estimate(args: Args) -> int:
    """Bytes of the dense transition tensors [S, A, S] (true, estimated and a solver copy) per
    worker."""
    return 3 * 8 * args.n_states * args.n_actions * args.n_states * args.workers


def validate_args(args: Args) -> None:
    if args.n_seeds < 1 or args.workers < 1:
        raise ValueError(f"--n-seeds and --workers must be >= 1, got {args.n_seeds} and "
                         f"{args.workers}")
    cores = max(os.cpu_count() or 1, 2)
    if args.workers > cores:
        raise ValueError(f"--workers {args.workers} exceeds the {cores} CPU cores of this machine")
    if not 0 <= args.seed < 2**32:
        raise ValueError(f"--seed must be in [0, 2^32), got {args.seed}")
    for name in ("lr", "reward_scale", "grid_reward"):
        if not (np.isfinite(getattr(args, name)) and getattr(args, name) > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be a finite number > 0, got "
                             f"{getattr(args, name)}")
    if args.state_reward_branching < 1:
        raise ValueError(f"state_reward_branching must be >= 1, got {args.state_reward_branching}")
    if args.n_states < 2 or args.n_actions < 2:
        raise ValueError(f"need n_states >= 2 and n_actions >= 2, got {args.n_states}, "
                         f"{args.n_actions}")
    if not 0.0 <= args.gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {args.gamma}")
    if (not args.demos or min(args.demos) < 1 or args.demos_stoch_sweep < 1
            or args.ablation_demos < 1):
        raise ValueError("numbers of demonstrations must be >= 1")
    if any(not (np.isfinite(c) and c >= 0)
           for c in args.random_concentrations + (args.random_concentration,)):
        raise ValueError("concentrations must be >= 0 (0 = deterministic)")
    if any(not 0.0 <= p < 0.75 for p in args.grid_slips + (args.grid_slip,)):
        # at slip 0.75 every action moves uniformly at random: the expert equals the uniform policy
        raise ValueError("gridworld slips must be in [0, 0.75)")
    IRLConfig(n_iterations=args.n_iterations, disc_steps=args.disc_steps, lr=args.lr,
              gen_trajs=args.gen_trajs, horizon=args.horizon).validate()
    need, have = memory_estimate(args), available_memory()
    if have is not None and need > have:
        raise ValueError(f"--n-states {args.n_states} and --n-actions {args.n_actions} with "
                         f"{args.workers} workers need about {need / 2**30:.1f} GiB for the "
                         f"transition tensors, {have / 2**30:.1f} GiB is available; lower them")
    try:
        check_writable_dir(args.out_dir, "--out-dir")
    except UsageError as e:
        raise ValueError(str(e)) from None


def available_memory() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def seed_int(*key) -> int:
    """A 32-bit seed from an integer key, stable across runs and processes."""
    return int(np.random.SeedSequence(list(key)).generate_state(1)[0])


def branching(args: Args, env: str):
    """Successors per (s, a) of the random MDPs: all states, except random_state (see Args)."""
    return min(args.state_reward_branching, args.n_states) if env == "random_state" else None


def make_mdp(args: Args, env: str, knob: float, seed_index: int) -> TabularMDP:
    """The MDP of one setting. knob: Dirichlet concentration (random, random_state; 0 =
    deterministic) or slip probability (gridworld). random_state keeps the random MDP's
    generator with `state_reward_branching` successors per (s, a) and pays a state-only reward
    R(s) = R(s, 0)."""
    mdp_seed = seed_int(args.seed, seed_index, 0)
    if env in ("random", "random_state"):
        m = random_mdp(args.n_states, args.n_actions, gamma=args.gamma,
                       branching=branching(args, env), concentration=knob if knob > 0 else 1.0,
                       deterministic=knob == 0, seed=mdp_seed, reward_scale=args.reward_scale)
        if env == "random":
            return m
        R = np.repeat(m.R[:, :1], args.n_actions, axis=1)
        return TabularMDP(P=m.P, R=R, gamma=m.gamma, rho0=m.rho0).validate()
    g = gridworld(5, slip=knob, gamma=args.gamma, seed=mdp_seed)
    return TabularMDP(P=g.P, R=args.grid_reward * g.R, gamma=g.gamma, rho0=g.rho0).validate()


def make_transfer_mdp(args: Args, env: str, knob: float, seed_index: int,
                      mdp: TabularMDP) -> TabularMDP:
    """Same true reward, other dynamics. Random MDPs: fresh transitions with the same
    concentration. Gridworld: every action moves as the next one clockwise did (up -> right,
    ...); its reward is state-only, so a reward that encodes where to go (not which button to
    press) transfers exactly."""
    if env in ("random", "random_state"):
        rng = np.random.default_rng(seed_int(args.seed, seed_index, 3))
        P = random_transition(args.n_states, args.n_actions, branching(args, env),
                              knob if knob > 0 else 1.0, rng, knob == 0)
    else:
        P = mdp.P[:, (np.arange(mdp.n_actions) + 1) % mdp.n_actions, :]
    return TabularMDP(P=P, R=mdp.R, gamma=mdp.gamma, rho0=mdp.rho0).validate()


def mean_transition_entropy(mdp: TabularMDP) -> float:
    """Average entropy (nats) of T(.|s, a) over (s, a): the x axis of the stochasticity sweep."""
    return float(policy_entropy(mdp.P).mean())


def run_one(task: dict) -> dict:
    """One IRL run; a pure function of the task dict (picklable for the worker pool)."""
    args = Args(**task["args"])
    mdp = make_mdp(args, task["env"], task["knob"], task["seed_index"])
    expert = soft_value_iteration(mdp.P, mdp.R, mdp.gamma)  # soft-optimal expert, temperature 1
    demo_rng = np.random.default_rng(seed_int(args.seed, task["seed_index"], 1))
    demos = sample_trajectories(mdp.P, expert.pi, mdp.rho0, task["n_demos"], args.horizon, demo_rng)
    cfg = IRLConfig(form=task["form"], policy_reward=task["policy_reward"],
                    n_iterations=args.n_iterations, disc_steps=args.disc_steps, lr=args.lr,
                    gen_trajs=args.gen_trajs, horizon=args.horizon,
                    seed=seed_int(args.seed, task["seed_index"], 2))
    result = run_irl(mdp, demos, cfg)
    row = {k: task[k]
           for k in ("sweep", "env", "knob", "n_demos", "form", "policy_reward", "seed_index")}
    row["T_entropy"] = mean_transition_entropy(mdp)
    row.update(evaluate(mdp, result, task["form"], expert.pi, expert.A))
    new_mdp = make_transfer_mdp(args, task["env"], task["knob"], task["seed_index"], mdp)
    row["transfer_fraction"] = transfer_return_fraction(
        new_mdp, reward_table(result.params, task["form"], mdp.n_actions))
    return row


def timed_run(task: dict) -> tuple[dict, float]:
    """run_one and the CPU seconds it took (kept out of the CSV, which must be reproducible)."""
    t = time.process_time()
    row = run_one(task)
    return row, time.process_time() - t


class _Serial:
    """Stand-in for the process pool when --workers 1 (same interface, runs in-process)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def map(self, fn, items, chunksize=1):
        return map(fn, items)


def build_tasks(args: Args) -> list[dict]:
    """Every (sweep, env, knob, n_demos, form, policy_reward, seed index) to run, in order."""
    settings = []
    for env, knob in (("random", args.random_concentration), ("gridworld", args.grid_slip)):
        settings += [("demos", env, knob, n, "f") for n in args.demos]
    for env in ("random", "random_state"):
        settings += [("stochasticity", env, c, args.demos_stoch_sweep, "f")
                     for c in args.random_concentrations]
    settings += [("stochasticity", "gridworld", p, args.demos_stoch_sweep, "f")
                 for p in args.grid_slips]
    for env, knob in (("random", args.random_concentration), ("gridworld", args.grid_slip)):
        settings += [("ablation", env, knob, args.ablation_demos, pr) for pr in ("f", "logit")]
    arg_dict = dataclasses.asdict(args)
    tasks = []
    for sweep, env, knob, n_demos, policy_reward in settings:
        forms = FORMS_BY_ENV[env] if sweep != "ablation" else ("transition_aware", "state_action")
        for form in forms:
            for i in range(args.n_seeds):
                tasks.append(dict(args=arg_dict, sweep=sweep, env=env, knob=float(knob),
                                  n_demos=int(n_demos), form=form, policy_reward=policy_reward,
                                  seed_index=i))
    return tasks


def state_only_checks(args: Args) -> list[dict]:
    """For every MDP of the stochasticity sweeps: does f = R(s) have an equilibrium at the expert?
    (tabular.irl.state_only_equilibrium_check; exact, no data involved.)"""
    out = []
    for env, knobs in (("random", args.random_concentrations),
                       ("random_state", args.random_concentrations),
                       ("gridworld", args.grid_slips)):
        for knob in knobs:
            for i in range(args.n_seeds):
                mdp = make_mdp(args, env, knob, i)
                check = state_only_equilibrium_check(
                    mdp, soft_value_iteration(mdp.P, mdp.R, mdp.gamma).pi)
                out.append(dict(env=env, knob=float(knob), seed_index=i,
                                tv_to_expert=check["tv_to_expert"],
                                return_fraction=check["return_fraction"]))
    return out


def state_only_markdown(checks: list[dict]) -> str:
    lines = ["**State-only f = R(s): the R(s) that zeroes the discriminator gradient at pi = pi_E, "
             "and its soft-optimal policy** (mean ± std over seeds; an equilibrium at the expert "
             "would give TV 0 and fraction 1)", "", "| env | knob | TV to expert (expert-visited "
                                                    "states) | return fraction |",
             "|---|---|---|---|"]
    for env, knob in dict.fromkeys((c["env"], c["knob"]) for c in checks):
        cs = [c for c in checks if (c["env"], c["knob"]) == (env, knob)]
        tv, fr = np.array([c["tv_to_expert"] for c in cs]), np.array(
            [c["return_fraction"] for c in cs])
        lines.append(f"| {env} | {knob:g} | {tv.mean():.3f} ± {tv.std():.3f} | {fr.mean():.3f} ± "
                     f"{fr.std():.3f} |")
    return "\n".join(lines) + "\n"


def summarise(rows: list[dict]) -> list[dict]:
    """Mean and std (population, over seeds) of every metric per setting and form."""
    keys = ("sweep", "env", "knob", "n_demos", "form", "policy_reward")
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in keys), []).append(r)
    out = []
    for key, rs in groups.items():
        s = dict(zip(keys, key))
        s["n_seeds"] = len(rs)
        s["T_entropy"] = float(np.mean([r["T_entropy"] for r in rs]))
        for m in METRICS:
            v = np.array([r[m] for r in rs])
            s[f"{m}_mean"], s[f"{m}_std"] = float(v.mean()), float(v.std())
        out.append(s)
    return out


PAIRS = (  # (ours, baselines) of the paired comparisons
    ("transition_aware", ("state_action", "state_only", "sampled_shaping")),
    ("transition_aware_state_only", ("airl_state_only", "state_only")),
)


def paired_differences(rows: list[dict], metric: str, ours: str, baselines) -> list[dict]:
    """Per setting and baseline: ours minus baseline on the same MDP, demos and seed (a paired
    comparison, far less noisy than comparing the per-form means): mean, std, wins out of n."""
    keys = ("sweep", "env", "knob", "n_demos", "policy_reward")
    by_run = {(tuple(r[k] for k in keys), r["form"], r["seed_index"]): r[metric] for r in rows}
    out = []
    for setting in dict.fromkeys(tuple(r[k] for k in keys) for r in rows):
        seeds = sorted(i for (st, f, i) in by_run if st == setting and f == ours)
        for base in baselines:
            if not seeds or (setting, base, seeds[0]) not in by_run:
                continue
            d = np.array([by_run[(setting, ours, i)] - by_run[(setting, base, i)] for i in seeds])
            out.append(dict(zip(keys, setting), metric=metric, ours=ours, baseline=base,
                            diff_mean=float(d.mean()), diff_std=float(d.std()),
                            wins=int((d > 0).sum()), n=len(d)))
    return out


def paired_markdown(paired: list[dict]) -> str:
    lines = []
    for ours, metric in dict.fromkeys((p["ours"], p["metric"]) for p in paired):
        rows = [p for p in paired if p["ours"] == ours and p["metric"] == metric
                and p["sweep"] != "ablation"]
        if not rows:
            continue
        bases = [b for b in REWARD_FORMS if any(p["baseline"] == b for p in rows)]
        lines += [f"**Paired difference, {FORM_LABELS[ours]} minus baseline, `{metric}`** "
                  "(mean ± std over seeds, wins / seeds)", ""]
        lines.append("| sweep | env | knob | demos | "
                     + " | ".join(f"vs {FORM_LABELS[b]}" for b in bases) + " |")
        lines.append("|" + "---|" * (4 + len(bases)))
        for setting in dict.fromkeys((p["sweep"], p["env"], p["knob"], p["n_demos"]) for p in rows):
            cells = {p["baseline"]: p for p in rows
                     if (p["sweep"], p["env"], p["knob"], p["n_demos"]) == setting}
            vals = [f"{cells[b]['diff_mean']:+.3f} ± {cells[b]['diff_std']:.3f} "
                    f"({cells[b]['wins']}/{cells[b]['n']})"
                    if b in cells else "—" for b in bases]
            lines.append(f"| {setting[0]} | {setting[1]} | {setting[2]:g} | {setting[3]} | "
                         + " | ".join(vals) + " |")
        lines.append("")
    return "\n".join(lines)


def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def markdown_tables(summary: list[dict]) -> str:
    """One markdown table per (sweep, metric shown): rows = settings, columns = reward forms."""
    lines = []
    for sweep, metric, title in (
        ("demos", "return_fraction", "Return fraction vs number of expert trajectories"),
        ("stochasticity", "return_fraction", "Return fraction vs stochasticity"),
        ("demos", "reward_corr", "Correlation of learned R with the true reward vs demos"),
        ("demos", "adv_corr",
         "Correlation of f with the expert soft advantage (expert-visited states) vs demos"),
        ("stochasticity", "reward_corr",
         "Correlation of learned R with the true reward vs stochasticity"),
        ("demos", "transfer_fraction",
         "Reward transfer: learned R re-optimised under new dynamics, vs demos"),
        ("stochasticity", "transfer_fraction", "Reward transfer vs stochasticity"),
        ("ablation", "return_fraction", "Generator reward: f vs log D - log(1 - D) = f - log pi"),
    ):
        rows = [s for s in summary if s["sweep"] == sweep]
        if not rows:
            continue
        forms = [f for f in REWARD_FORMS if any(s["form"] == f for s in rows)]
        settings = sorted({(s["env"], s["knob"], s["n_demos"], s["policy_reward"]) for s in rows},
                          key=lambda k: (ENVS.index(k[0]), k[1], k[2], k[3]))
        lines += [f"**{title}** (`{metric}`, mean ± std over seeds)", ""]
        lines.append("| env | knob | demos | T entropy | gen. reward | "
                     + " | ".join(FORM_LABELS[f] for f in forms) + " |")
        lines.append("|" + "---|" * (5 + len(forms)))
        for env, knob, n, pr in settings:
            cell = {s["form"]: s for s in rows if (s["env"], s["knob"], s["n_demos"],
                                                   s["policy_reward"]) == (env, knob, n, pr)}
            best = max(c[f"{metric}_mean"] for c in cell.values())
            vals = []
            for f in forms:
                if f not in cell:
                    vals.append("—")
                    continue
                m, sd = cell[f][f"{metric}_mean"], cell[f][f"{metric}_std"]
                txt = f"{m:.3f} ± {sd:.3f}"
                vals.append(f"**{txt}**" if m == best else txt)
            ent = next(iter(cell.values()))["T_entropy"]
            lines.append(f"| {env} | {knob:g} | {n} | {ent:.2f} | {pr} | " + " | ".join(vals)
                         + " |")
        lines.append("")
    return "\n".join(lines)


def plot(summary: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def panel(ax, rows, x_key, metric, xlabel, logx):
        for form in REWARD_FORMS:
            rs = sorted((s for s in rows if s["form"] == form), key=lambda s: s[x_key])
            if not rs:
                continue
            x = np.array([s[x_key] for s in rs])
            m = np.array([s[f"{metric}_mean"] for s in rs])
            sd = np.array([s[f"{metric}_std"] for s in rs])
            ax.plot(x, m, marker="o", label=FORM_LABELS[form])
            ax.fill_between(x, m - sd, m + sd, alpha=0.15)
        if logx:
            ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)

    # one figure, one savefig: drawing is the slowest part of a --quick run
    rows_spec = (
        ("demos", "n_demos", "expert trajectories", True, "return_fraction"),
        ("stochasticity", "T_entropy", "mean entropy of T(.|s,a) (nats)", False, "return_fraction"),
        ("demos", "n_demos", "expert trajectories", True, "reward_corr"),
        ("demos", "n_demos", "expert trajectories", True, "adv_corr"),
        ("stochasticity", "T_entropy", "mean entropy of T(.|s,a) (nats)", False,
         "transfer_fraction"),
    )
    fig, axes = plt.subplots(len(rows_spec), len(ENVS), figsize=(16, 3.2 * len(rows_spec)),
                             squeeze=False)
    for i, (sweep, x_key, xlabel, logx, metric) in enumerate(rows_spec):
        for j, env in enumerate(ENVS):
            rows = [s for s in summary if s["sweep"] == sweep and s["env"] == env]
            if not rows:
                axes[i, j].axis("off")
                continue
            panel(axes[i, j], rows, x_key, metric, xlabel, logx)
            axes[i, j].set_title(f"{env}: {metric} vs {sweep}", fontsize=10)
    axes[0, 1].legend(fontsize=7)  # the gridworld panel has all six forms
    fig.subplots_adjust(left=0.05, right=0.99, bottom=0.05, top=0.97, hspace=0.45, wspace=0.2)
    fig.savefig(out / "tabular_irl.png", dpi=50)
    plt.close(fig)


def main(args: Args, explicit: set[str] | None = None) -> int:
    """Run the sweep. explicit: the fields given on the command line (default: those that differ
    from their defaults), which --quick leaves as given."""
    if args.quick:
        if explicit is None:
            defaults = Args()
            explicit = {f.name for f in dataclasses.fields(Args)
                        if getattr(args, f.name) != getattr(defaults, f.name)}
        args = apply_quick(args, explicit)
    try:
        validate_args(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out_dir)
    if (out / "results.csv").exists() and not args.force:
        print(f"error: {out / 'results.csv'} exists; pass --force or another --out-dir",
              file=sys.stderr)
        return 2
    tasks = build_tasks(args)
    t0 = time.time()
    timed = []
    with ProcessPoolExecutor(max_workers=args.workers) if args.workers > 1 else _Serial() as pool:
        for i, item in enumerate(pool.map(timed_run, tasks, chunksize=4)):
            timed.append(item)
            if (i + 1) % max(1, len(tasks) // 10) == 0:
                print(f"{i + 1}/{len(tasks)} runs, {time.time() - t0:.0f} s", file=sys.stderr,
                      flush=True)
    wall = time.time() - t0
    rows = [row for row, _ in timed]
    cpu = sum(c for _, c in timed)
    summary = summarise(rows)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "results.csv", rows)
    write_csv(out / "summary.csv", summary)
    paired = [p for ours, bases in PAIRS
              for m in ("return_fraction", "reward_corr", "transfer_fraction")
              for p in paired_differences(rows, m, ours, bases)]
    write_csv(out / "paired.csv", paired)
    checks = state_only_checks(args)
    write_csv(out / "state_only_check.csv", checks)
    report = markdown_tables(summary) + "\n" + paired_markdown(paired) + "\n" + state_only_markdown(
        checks)
    (out / "summary.md").write_text(report)
    if args.plots:
        plot(summary, out)
    info = dict(args=dataclasses.asdict(args), runs=len(rows), wall_seconds=round(wall, 1),
                cpu_seconds_in_runs=round(cpu, 1), cpu_count=os.cpu_count(),
                load_average_1min=os.getloadavg()[0])
    (out / "run_info.json").write_text(json.dumps(info, indent=2))
    print(report)
    print(f"{len(rows)} runs in {wall:.1f} s wall ({cpu:.1f} s CPU in the runs) with "
          f"{args.workers} workers; outputs in {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(lambda args: main(args, explicit_fields(sys.argv[1:])), Args))
