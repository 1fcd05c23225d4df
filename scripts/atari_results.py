"""Collect the Atari results from run directories into a study's folder (--out-dir,
studies/atari/<study>/ for a study, results/atari/expert_training/ for the expert) and print
markdown tables.

    python scripts/atari_results.py --throughput RUN_DIR [RUN_DIR ...] \\
        --returns RUN_DIR [RUN_DIR ...]

--throughput: run dirs with a summary.json (meirl_atari.py); their learning-phase SPS are
tabulated.
--returns: run dirs with an eval.csv; the last evaluation is put next to the paper's atari rows
(results/paper/results.csv or --paper-csv) and the shipped expert (experts/atari/manifest.json).
--seed-table: METHOD=EVAL_CSV entries (eval.csv files or their committed copies); per method, the
mean and std over runs of the last evaluation's mean return and of the mean of the last three
evaluations; and the curves (mean +- std over runs) next to the paper's rows, the expert and random
play, as <seed-table-name>.png.
--train-returns: atari_expert.py progress.csv files; mean and median training-episode return per
--train-window agent steps.
--kl-table: progress.csv files of meirl_atari.py runs; per --kl-window agent steps, the median of
the posterior's KL to the prior and of the world-model loss, and how many logged updates gave the
prior no gradient (prior_grad_norm 0).
--disc-bce: progress.csv files (meirl_atari.py logs, or their copies under studies/atari/); the mean
and median discriminator cross-entropy (chance 2 ln 2 = 1.386) and policy entropy per window of
agent steps.
--episode-table: progress.csv files of meirl_atari.py runs; per --episode-window agent steps, the
training episodes that ended there (their mean length and return) and the mean learned reward of
the logged updates.
--run-summary: LABEL=EVAL_CSV entries, one per run; per run, the sampled and the greedy evaluations'
mean over all evaluations, best and last, and the policy entropy of the progress.csv beside it (the
same name with progress for eval) over the logged rows after --entropy-after agent steps.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
from pathlib import Path

import tyro

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass
class Args:
    throughput: list[str] = dataclasses.field(default_factory=list)
    """run directories holding summary.json"""
    returns: list[str] = dataclasses.field(default_factory=list)
    """run directories holding eval.csv and args.json"""
    seed_table: list[str] = dataclasses.field(default_factory=list)
    """METHOD=EVAL_CSV entries, one per run (seed), aggregated per METHOD into seed_table.csv"""
    seed_table_name: str = "seed_table.csv"
    """file name of the --seed-table output inside --out-dir"""
    train_returns: list[str] = dataclasses.field(default_factory=list)
    """atari_expert.py progress.csv files whose episode returns are summarised per --train-window"""
    train_window: int = 200_000
    """window in agent steps for --train-returns (a window is [lo, lo + window))"""
    disc_bce: list[str] = dataclasses.field(default_factory=list)
    """progress.csv files whose discriminator loss is summarised per --bce-windows"""
    bce_windows: tuple[int, ...] = (0, 10_000, 20_000, 40_000, 60_000, 80_000, 100_000)
    """window edges in agent steps for --disc-bce (a window is (lo, hi])"""
    kl_table: list[str] = dataclasses.field(default_factory=list)
    """progress.csv files of meirl runs, tabulated into kl_table.csv"""
    kl_window: int = 10_000
    """agent steps per row of --kl-table"""
    episode_table: list[str] = dataclasses.field(default_factory=list)
    """progress.csv files of meirl_atari.py runs, tabulated into episode_table.csv"""
    episode_window: int = 20_000
    """agent steps per row of --episode-table"""
    run_summary: list[str] = dataclasses.field(default_factory=list)
    """LABEL=EVAL_CSV entries, one per run, summarised into --run-summary-name"""
    run_summary_name: str = "run_summary.csv"
    """file name of the --run-summary output inside --out-dir"""
    best_at_games: int = 0
    """--run-summary/--seed-table: also the best sampled evaluation at this many games (0: off)"""
    entropy_after: int = 90_000
    """--run-summary's entropy is the mean of the logged rows after this many agent steps"""
    game: str = "SpaceInvaders"
    """game of the --seed-table runs, whose paper rows and expert the figure marks"""
    expert_return: float | None = None
    """expert return marked on the --seed-table figure (default: experts/atari/manifest.json's)"""
    paper_csv: str = "results/paper/results.csv"
    """the paper's numbers"""
    random_csv: str = "results/atari/random_play/random_baseline.csv"
    """uniform-random play (scripts/atari_random.py), marked on the --seed-table figure"""
    out_dir: str = "studies/atari"
    """where the tables are written (a study's folder, studies/atari/<study>, for committed ones)"""


def fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    sys.exit(2)


def read_log(path: Path) -> list[dict]:
    """The rows of a CSV log; a missing file is the user's mistake."""
    if not path.exists():
        fail(f"{path} does not exist")
    with open(path) as f:
        return list(csv.DictReader(f))


def write_csv(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)  # only once there is something to write
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def print_table(header: list[str], align: str, rows: list[list]) -> None:
    """A markdown table: align holds one letter per column, l (left) or r (right)."""
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---:" if c == "r" else "---" for c in align) + "|")
    for cells in rows:
        print("| " + " | ".join(str(c) for c in cells) + " |")


def paper_rows(paper_csv: Path) -> dict:
    """(env_id, method) -> (mean, std, env_steps) of the paper's Atari table."""
    with open(paper_csv) as f:
        return {(r["env_id"], r["method"]): (float(r["mean"]), float(r["std"]), r["env_steps"])
                for r in csv.DictReader(f) if r["table"] == "atari"}


def reference_returns(a: Args) -> list[tuple[float, str, str, str]]:
    """(return, label, colour, kind) for the figure: the paper's rows, the expert, uniform-random
    play."""
    env_id = f"ALE/{a.game}-v5"
    paper = paper_rows(ROOT / a.paper_csv) if (ROOT / a.paper_csv).is_file() else {}
    methods = (("Ours", "ME-IRL", "tab:red"), ("CNN-AIRL", "CNN-AIRL", "tab:blue"))
    refs = [(paper[(env_id, name)][0], f"paper {label}", colour, "paper")
            for name, label, colour in methods if (env_id, name) in paper]
    expert = a.expert_return
    manifest_path = ROOT / "experts" / "atari" / "manifest.json"
    if expert is None and manifest_path.is_file():
        expert = json.loads(manifest_path.read_text()).get(a.game, {}).get("return_mean")
    if expert is not None:
        refs.append((expert, "expert (demonstrations)", "black", "expert"))
    if (ROOT / a.random_csv).is_file():
        with open(ROOT / a.random_csv) as f:
            refs += [(float(r["mean"]), "uniform-random play", "grey", "expert")
                     for r in csv.DictReader(f) if r["env_id"] == env_id]
    return refs


def plot_seed_curves(a: Args, curves: dict, path: Path) -> None:
    """Evaluation return against agent steps, mean +- std over the runs of each method."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import numpy as np
    from plot_style import COLOURS, band, figure, reference_line, save

    fig, (ax,) = figure(1, height_in=3.4)
    for method, runs in curves.items():
        n = min(len(r) for r in runs)  # runs compared at the evaluations they all reached
        x = np.array([s for s, _ in runs[0][:n]]) / 1000
        y = np.array([[m for _, m in r[:n]] for r in runs])
        band(ax, x, y.mean(0), y.std(0), f"{method} ({len(runs)} runs)", COLOURS.get(method))
    for value, label, colour, kind in reference_returns(a):
        reference_line(ax, value, label, colour, kind)
    ax.set_xlabel("agent steps (thousands; 1 step = 4 frames)")
    ax.set_ylabel("game score (mean of the eval episodes)")
    ax.set_title(f"{a.game}, sticky actions; band: +-1 std over runs; paper: 400k frames")
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    fig.tight_layout()
    save(fig, path)


def median(values: list[float]) -> float:
    v = sorted(values)
    return (v[(len(v) - 1) // 2] + v[len(v) // 2]) / 2


def mean_std(v: list[float]) -> tuple[float, float]:
    """Mean and population std, both rounded to 0.1."""
    mu = sum(v) / len(v)
    return round(mu, 1), round((sum((x - mu) ** 2 for x in v) / len(v)) ** 0.5, 1)


def progress_beside(eval_csv: Path) -> Path:
    """run_dir/eval.csv -> run_dir/progress.csv; a committed copy PREFIX_eval.csv ->
    PREFIX_progress.csv."""
    if not eval_csv.name.endswith("eval.csv"):
        fail(f"{eval_csv} is not an eval.csv")
    return eval_csv.with_name(eval_csv.name[: -len("eval.csv")] + "progress.csv")


def best_at_games(games: list[list[float]], n: int) -> float:
    """The best evaluation of a run had each evaluation played n games. The max over evaluations of
    noisier means is higher, so runs evaluated on different numbers of games compare only at the
    same n: each evaluation's logged games are cut into consecutive blocks of n (each block is a
    real n-game evaluation), the best over evaluations is taken per block, and the blocks' bests
    are averaged."""
    blocks = min(len(g) for g in games) // n
    if blocks == 0:
        fail(f"an evaluation holds fewer than {n} games")
    return sum(max(sum(g[b * n:(b + 1) * n]) / n for g in games) for b in range(blocks)) / blocks


def logged_games(evals: list[dict]) -> list[list[float]]:
    """Each evaluation's games, as eval.csv's `returns` column logs them."""
    return [[float(x) for x in r["returns"].split()] for r in evals]


def run_summary(label: str, eval_csv: Path, entropy_after: int, best_at: int = 0) -> dict:
    """One run's sampled and greedy evaluations (mean over all, best with its step, last) and late
    entropy."""
    evals = read_log(eval_csv)
    if not evals or not evals[-1].get("greedy_return_mean"):
        fail(f"{eval_csv} holds no evaluation with a greedy return")
    late = [float(r["entropy"]) for r in read_log(progress_beside(eval_csv))
            if r.get("entropy") and int(r["global_step"]) > entropy_after]
    row = dict(run=label, evaluations=len(evals), last_step=int(evals[-1]["global_step"]))
    for kind, col in (("sampled", "return_mean"), ("greedy", "greedy_return_mean")):
        v = [(float(r[col]), int(r["global_step"])) for r in evals]
        best = max(v, key=lambda x: x[0])  # the first of equal bests
        row.update({f"{kind}_mean": round(sum(x for x, _ in v) / len(v), 1),
                    f"{kind}_best": round(best[0], 1), f"{kind}_best_step": best[1],
                    f"{kind}_last": round(v[-1][0], 1)})
    row["entropy_late"] = round(sum(late) / len(late), 2) if late else ""
    if best_at:
        games = logged_games(evals)
        row["games_per_evaluation"] = " ".join(sorted({str(len(g)) for g in games}))
        row[f"sampled_best_at_{best_at}_games"] = round(best_at_games(games, best_at), 1)
    return row


def check_inputs(a: Args) -> None:
    """Every named input exists before anything is written, so a mistyped path leaves --out-dir as
    it was."""
    for d in map(Path, a.throughput):
        if not (d / "summary.json").exists():
            fail(f"{d} has no summary.json")
    for d in map(Path, a.returns):
        if not (d / "eval.csv").exists() or not (d / "args.json").exists():
            fail(f"{d} has no eval.csv / args.json")
    for entry in a.seed_table:
        method, sep, path = entry.partition("=")
        if not sep or not Path(path).exists():
            fail(f"--seed-table entry {entry!r} is not METHOD=EXISTING_EVAL_CSV")
    for entry in a.run_summary:
        label, sep, path = entry.partition("=")
        if not sep or not label:
            fail(f"--run-summary entry {entry!r} is not LABEL=EVAL_CSV")
        for log in (Path(path), progress_beside(Path(path))):
            if not log.exists():
                fail(f"{log} does not exist")
    for log in map(Path, a.train_returns + a.disc_bce + a.kl_table + a.episode_table):
        if not log.exists():
            fail(f"{log} does not exist")
    if a.best_at_games < 0:
        fail(f"--best-at-games must be >= 0, got {a.best_at_games}")
    if (ROOT / a.out_dir).exists() and not (ROOT / a.out_dir).is_dir():
        fail(f"--out-dir {a.out_dir} is a file")


# ---------------------------------------------------------------- one table per flag
def throughput_table(a: Args, out: Path) -> None:
    """--throughput: the learning phase's steps per second of each run."""
    rows = []
    for d in map(Path, a.throughput):
        s = json.loads((d / "summary.json").read_text())
        rows.append(dict(preset=s["preset"], method=s["method"], device=s["device"],
                         threads=s["threads"], learning_steps=s["learning_steps"],
                         learning_updates=s["learning_updates"],
                         sps_wall=round(s["learning_sps_wall"], 3),
                         sps_per_cpu_second=round(s["learning_sps_cpu"], 3)))
    write_csv(out / "throughput.csv", rows)
    print_table(["preset", "method", "learning steps (updates)", "SPS (wall)",
                 "SPS per CPU second"], "lllll",
                [[r["preset"], r["method"], f"{r['learning_steps']} ({r['learning_updates']})",
                  r["sps_wall"], r["sps_per_cpu_second"]] for r in rows])


def read_seed_runs(a: Args) -> tuple[dict, dict, dict, dict]:
    """Per method of --seed-table, over its runs: (last, mean of the last three, steps) of the
    sampled evaluations; the last greedy evaluation where the logs have one; the best sampled
    evaluation at --best-at-games games; the curves of (step, mean return)."""
    runs: dict[str, list[tuple[float, float, int]]] = {}
    greedy: dict[str, list[float]] = {}
    bests: dict[str, list[float]] = {}
    curves: dict[str, list[list[tuple[int, float]]]] = {}
    for entry in a.seed_table:
        method, _, path = entry.partition("=")
        with open(path) as f:
            evals = list(csv.DictReader(f))
        means = [(int(r["global_step"]), float(r["return_mean"])) for r in evals]
        if evals and evals[-1].get("greedy_return_mean"):
            greedy.setdefault(method, []).append(float(evals[-1]["greedy_return_mean"]))
        if len(means) < 3:
            fail(f"{path} holds fewer than 3 evaluations")
        runs.setdefault(method, []).append((means[-1][1], sum(m for _, m in means[-3:]) / 3,
                                            means[-1][0]))
        if a.best_at_games:
            bests.setdefault(method, []).append(best_at_games(logged_games(evals),
                                                              a.best_at_games))
        curves.setdefault(method, []).append(means)
    return runs, greedy, bests, curves


def seed_rows(runs: dict, greedy: dict, bests: dict, n: int) -> list[dict]:
    """One row per method: mean and std over runs, and the runs' values."""
    rows = []
    for method, rs in runs.items():
        last = [r[0] for r in rs]
        three = [r[1] for r in rs]
        rows.append(dict(method=method, runs=len(rs),
                         agent_steps=" ".join(sorted({str(r[2]) for r in rs})),
                         last_mean=mean_std(last)[0], last_std_over_runs=mean_std(last)[1],
                         last_three_mean=mean_std(three)[0],
                         last_three_std_over_runs=mean_std(three)[1],
                         last_per_run=" ".join(f"{x:g}" for x in last),
                         last_three_per_run=" ".join(f"{x:.1f}" for x in three)))
        # only logs with greedy evaluations
        if all(len(greedy.get(m, [])) == len(r) for m, r in runs.items()):
            g = greedy[method]
            rows[-1].update(greedy_last_mean=mean_std(g)[0],
                            greedy_last_std_over_runs=mean_std(g)[1],
                            greedy_last_per_run=" ".join(f"{x:g}" for x in g))
        if n:
            b = bests[method]
            rows[-1].update({f"best_at_{n}_games_mean": mean_std(b)[0],
                             f"best_at_{n}_games_std_over_runs": mean_std(b)[1],
                             f"best_at_{n}_games_per_run": " ".join(f"{x:.1f}" for x in b)})
    return rows


def seed_table(a: Args, out: Path) -> None:
    """--seed-table: per method, the last evaluations over runs, and their curves' figure."""
    runs, greedy, bests, curves = read_seed_runs(a)
    rows = seed_rows(runs, greedy, bests, a.best_at_games)
    write_csv(out / a.seed_table_name, rows)
    with_greedy, n = "greedy_last_mean" in rows[0], a.best_at_games
    header = ["method", "runs", "last evaluation (mean +- std over runs)", "mean of the last three",
              "per run (last)"]
    header += (["greedy, last evaluation", "greedy per run"] if with_greedy else [])
    header += ([f"best at {n} games", "per run (best)"] if n else [])
    cells = []
    for r in rows:
        c = [r["method"], r["runs"], f"{r['last_mean']} +- {r['last_std_over_runs']}",
             f"{r['last_three_mean']} +- {r['last_three_std_over_runs']}", r["last_per_run"]]
        if with_greedy:
            c += [f"{r['greedy_last_mean']} +- {r['greedy_last_std_over_runs']}",
                  r["greedy_last_per_run"]]
        if n:
            c += [f"{r[f'best_at_{n}_games_mean']} +- {r[f'best_at_{n}_games_std_over_runs']}",
                  r[f"best_at_{n}_games_per_run"]]
        cells.append(c)
    print_table(header, "lrrrl" + ("rl" if with_greedy else "") + ("rl" if n else ""), cells)
    plot_seed_curves(a, curves, out / (Path(a.seed_table_name).stem + ".png"))


def train_returns_table(a: Args, out: Path) -> None:
    """--train-returns: training-episode returns of atari_expert.py per --train-window."""
    rows = []
    for path in map(Path, a.train_returns):
        eps = [(int(r["global_step"]), float(r["episode_return"])) for r in read_log(path)]
        for lo in range(0, max(s for s, _ in eps) + 1, a.train_window):
            ret = sorted(r for s, r in eps if lo <= s < lo + a.train_window)
            if ret:
                rows.append(dict(log=str(path), steps=f"{lo}-{lo + a.train_window}",
                                 episodes=len(ret), return_mean=round(sum(ret) / len(ret), 1),
                                 return_median=ret[len(ret) // 2]))
    write_csv(out / "train_returns.csv", rows)
    print_table(["log", "agent steps", "episodes", "return mean", "return median"], "llrrr",
                [[Path(r["log"]).name, r["steps"], r["episodes"], r["return_mean"],
                  r["return_median"]] for r in rows])


def disc_bce_table(a: Args, out: Path) -> None:
    """--disc-bce: discriminator cross-entropy and policy entropy per --bce-windows window."""
    rows = []
    for path in map(Path, a.disc_bce):
        logged = [r for r in read_log(path) if r.get("disc_loss")]
        for lo, hi in zip(a.bce_windows[:-1], a.bce_windows[1:]):
            win = [r for r in logged if lo < int(r["global_step"]) <= hi]
            if win:
                bce = sorted(float(r["disc_loss"]) for r in win)
                entropy = sum(float(r["entropy"]) for r in win) / len(win)
                rows.append(dict(log=str(path), steps=f"{lo}-{hi}", rows=len(win),
                                 bce_mean=round(sum(bce) / len(bce), 3),
                                 bce_median=round(bce[len(bce) // 2], 3),
                                 entropy_mean=round(entropy, 3)))
    if not rows:
        fail("no discriminator loss in the --disc-bce files")
    write_csv(out / "disc_bce.csv", rows)
    print_table(["log", "agent steps", "BCE mean", "BCE median", "policy entropy"], "llrrr",
                [[Path(r["log"]).name, r["steps"], r["bce_mean"], r["bce_median"],
                  r["entropy_mean"]] for r in rows])


def kl_table(a: Args, out: Path) -> None:
    """--kl-table: the posterior's KL, the world-model loss and the prior's zero gradients per
    --kl-window."""
    rows = []
    for path in map(Path, a.kl_table):
        logged = [r for r in read_log(path) if r.get("kl") and r.get("prior_grad_norm")]
        last = max((int(r["global_step"]) for r in logged), default=0)
        for lo in range(0, last, a.kl_window):
            win = [r for r in logged if lo <= int(r["global_step"]) < lo + a.kl_window]
            if win:
                kl = median([float(r["kl"]) for r in win])
                wm_loss = median([float(r["wm_loss"]) for r in win])
                zero = sum(float(r["prior_grad_norm"]) == 0 for r in win)
                rows.append(dict(log=str(path), steps=f"{lo}-{lo + a.kl_window}", rows=len(win),
                                 kl_median=float(f"{kl:.3g}"), wm_loss_median=round(wm_loss, 2),
                                 zero_prior_grad=zero))
    if not rows:
        fail("no logged KL and prior gradient in the --kl-table files")
    write_csv(out / "kl_table.csv", rows)
    print_table(["log", "agent steps", "logged updates", "KL median (nats)",
                 "world-model loss median", "zero prior gradient"], "llrrrr",
                [[Path(r["log"]).name, r["steps"], r["rows"], r["kl_median"], r["wm_loss_median"],
                  r["zero_prior_grad"]] for r in rows])


def finished_episodes(logged: list[dict]) -> list[tuple[int, float, float]]:
    """(step, return, length) of each training episode in a meirl_atari.py progress log: each row
    repeats the last finished episode, so a new (return, length) pair is a new episode."""
    episodes, prev = [], None
    for r in logged:
        key = (r.get("episode_return", ""), r.get("episode_length", ""))
        if key != prev and key[1] not in ("", "nan") and key[0] not in ("", "nan"):
            episodes.append((int(r["global_step"]), float(key[0]), float(key[1])))
        prev = key
    return episodes


def episode_table(a: Args, out: Path) -> None:
    """--episode-table: the training episodes and the learned reward per --episode-window."""
    rows, w = [], a.episode_window
    for path in map(Path, a.episode_table):
        logged = read_log(path)
        episodes = finished_episodes(logged)
        last = max((int(r["global_step"]) for r in logged), default=0)
        for lo in range(0, last, w):
            ep = [e for e in episodes if lo <= e[0] < lo + w]
            rew = [float(r["reward_mean"]) for r in logged
                   if lo <= int(r["global_step"]) < lo + w and r.get("reward_mean")]
            if ep:
                rows.append(dict(log=str(path), steps=f"{lo}-{lo + w}", episodes=len(ep),
                                 length_mean=round(sum(e[2] for e in ep) / len(ep), 1),
                                 return_mean=round(sum(e[1] for e in ep) / len(ep), 1),
                                 reward_mean=round(sum(rew) / len(rew), 3) if rew else ""))
    if not rows:
        fail("no finished episode in the --episode-table files")
    write_csv(out / "episode_table.csv", rows)
    print_table(["log", "agent steps", "episodes", "length mean", "return mean",
                 "learned reward mean"], "llrrrr",
                [[Path(r["log"]).name, r["steps"], r["episodes"], r["length_mean"],
                  r["return_mean"], r["reward_mean"]] for r in rows])


def run_summary_table(a: Args, out: Path) -> None:
    """--run-summary: one row per run (run_summary)."""
    rows = []
    for entry in a.run_summary:
        label, _, path = entry.partition("=")
        rows.append(run_summary(label, Path(path), a.entropy_after, a.best_at_games))
    write_csv(out / a.run_summary_name, rows)
    extra = (["games_per_evaluation", f"sampled_best_at_{a.best_at_games}_games"]
             if a.best_at_games else [])
    print_table(["run", "sampled: mean over evaluations", "best", "last", "greedy: mean", "best",
                 "last", f"entropy after {a.entropy_after // 1000}k"]
                + [c.replace("_", " ") for c in extra],
                "lrrrrrrr" + "r" * len(extra),
                [[r["run"], r["sampled_mean"],
                  f"{r['sampled_best']} ({r['sampled_best_step'] // 1000}k)", r["sampled_last"],
                  r["greedy_mean"], f"{r['greedy_best']} ({r['greedy_best_step'] // 1000}k)",
                  r["greedy_last"],
                  f"{r['entropy_late']:.2f}" if r["entropy_late"] != "" else "-"]
                 + [r[c] for c in extra] for r in rows])


def returns_table(a: Args, out: Path) -> None:
    """--returns: the shipped experts and each run's last evaluation next to the paper's rows."""
    paper = paper_rows(ROOT / a.paper_csv)
    manifest_path = ROOT / "experts" / "atari" / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    rows = []
    for game, m in manifest.items():
        env_id = f"ALE/{game}-v5"
        p = paper.get((env_id, "Expert"), (None, None, ""))
        rows.append(dict(env_id=env_id, method="Expert", algorithm=m["algorithm"].split(" ")[0],
                         frames=m["frames"], mean=round(m["return_mean"], 1),
                         std=round(m["return_std"], 1), episodes=len(m["returns"]),
                         paper_mean=p[0], paper_std=p[1], paper_frames=p[2]))
    for d in map(Path, a.returns):
        args = json.loads((d / "args.json").read_text())
        with open(d / "eval.csv") as f:
            evals = list(csv.DictReader(f))
        if not evals:
            fail(f"{d}/eval.csv holds no evaluation")
        last = evals[-1]
        env_id = f"ALE/{args['game']}-v5"
        name = args.get("method", "meirl")  # meirl_atari.py runs ME-IRL only; the engine names it
        method = "Ours" if name == "meirl" else "CNN-AIRL"
        p = paper.get((env_id, method), (None, None, ""))
        rows.append(dict(env_id=env_id, method=method, algorithm=f"{name} preset {args['preset']}",
                         frames=int(last["frames"]), mean=round(float(last["return_mean"]), 1),
                         std=round(float(last["return_std"]), 1),
                         episodes=len(last["returns"].split()),
                         paper_mean=p[0], paper_std=p[1], paper_frames=p[2]))
    write_csv(out / "returns.csv", rows)
    print()
    print_table(["env", "method", "this repo: return (episodes)", "frames", "paper",
                 "paper frames"], "llllll",
                [[r["env_id"], f"{r['method']} ({r['algorithm']})",
                  f"{r['mean']} +- {r['std']} ({r['episodes']})", r["frames"],
                  f"{r['paper_mean']} +- {r['paper_std']}", r["paper_frames"]] for r in rows])


def main(a: Args) -> None:
    check_inputs(a)
    out = ROOT / a.out_dir
    if a.throughput:
        throughput_table(a, out)
    if a.seed_table:
        seed_table(a, out)
    if a.train_returns:
        train_returns_table(a, out)
    if a.disc_bce:
        disc_bce_table(a, out)
    if a.kl_table:
        kl_table(a, out)
    if a.episode_table:
        episode_table(a, out)
    if a.run_summary:
        run_summary_table(a, out)
    if a.returns:
        returns_table(a, out)


if __name__ == "__main__":
    main(tyro.cli(Args))
