"""Which actions does a meirl_atari.py policy take, sampled and greedy? From a finished run's
checkpoint.

    python studies/atari/greedy_actions/atari_action_mass.py \
        --run-dir runs/reproduce_atari_battlezone/atari/BattleZone-v5/n10/Ours/seed1 \
        --out studies/atari/greedy_actions/meirl_seed1.csv --episodes 3 --max-steps 10000 --demos

Plays --episodes games with the sampled policy and the same games with the greedy (arg-max) policy.
Per action it writes the sampled policy's mean probability, how often that action is the arg-max
along sampled play, how often sampled play takes it, how often greedy play takes it, and with
--demos its share of the demonstrations' actions. An action "fires" when its ALE name contains
FIRE. It prints one markdown row per run (scores and the firing actions' totals), and writes the
same numbers to a JSON beside the CSV. With --scripted it also plays greedy's most taken action held
at every step, and the same action with the button released (its twin without FIRE) every k-th
step, on the same episode seeds: does holding the button fire once only?

The checkpoint is only read (checkpoints are not committed: rerun the run's training command first).
Seeded (--seed); reproducible on one machine.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
from runfiles import run_cli  # noqa: E402
from studies.atari.common import (action_probs, av, load_run, ma, refuse_existing,  # noqa: E402
                                  seeded)


@dataclasses.dataclass
class Args:
    run_dir: str
    """a meirl_atari.py run directory (reads checkpoint.pt only)"""
    out: str = "runs/action_mass.csv"
    """CSV to write and a JSON of the totals beside it (refused if either exists, unless --force)"""
    episodes: int = 3
    """games of each policy (sampled, greedy), on the same episode seeds"""
    max_steps: int = 10_000
    """agent steps per game at most (the runs' evaluation cap)"""
    seed: int = 0
    """seed of torch; episode seeds are 4_000_000 + seed + i"""
    demos: bool = False
    """add each action's share of the run's demonstrations"""
    marginal_games: int = 0
    """with --demos: games of a policy that ignores the state and draws each action from the
    demonstrations' action shares (episode seeds as above)"""
    scripted: bool = False
    """also play greedy's top action held, and released every --release-every steps (same seeds)"""
    release_every: tuple[int, ...] = (2, 20)
    """with --scripted: every k-th step takes the action's twin without FIRE (NOOP for FIRE)"""
    force: bool = False
    """overwrite --out and its JSON"""


@dataclasses.dataclass
class Play:
    """One game: the score, the length, and per step the policy's probabilities and the action
    taken."""
    score: float
    probs: np.ndarray  # (T, A)
    actions: np.ndarray  # (T,)


@torch.no_grad()
def play(player: ma.Player, env, seed: int, max_steps: int, greedy: bool) -> Play:
    """One game of the sampled or greedy policy, recording the action distribution at every step."""
    frame, _ = env.reset(seed=seed)
    f = ma.preprocess(frame)
    player.reset(f)
    ret, done, probs, actions = 0.0, False, [], []
    while not done and len(actions) < max_steps:
        p = action_probs(player, f)
        action = int(p.argmax()) if greedy else int(torch.multinomial(p, 1))
        player.prev_action = action
        probs.append(p.numpy())
        actions.append(action)
        frame, r, term, trunc, _ = env.step(action)
        f, ret, done = ma.preprocess(frame), ret + r, term or trunc
    return Play(ret, np.array(probs), np.array(actions, dtype=np.int64))


def shares(actions: np.ndarray, n_actions: int) -> np.ndarray:
    """How often each action occurs in `actions` (sums to 1)."""
    return np.bincount(actions, minlength=n_actions) / max(len(actions), 1)


def fires(meanings: list[str]) -> np.ndarray:
    """Which actions press the button (ALE names with FIRE)."""
    return np.array(["FIRE" in m for m in meanings])


def demo_shares(a: ma.Args, n_actions: int) -> np.ndarray:
    """Each action's share of the actions in the run's demonstrations."""
    files = ma.demo_files(ma.demo_dir_of(a.demo_dir, a.game), a.num_expert_trajs)
    acts = np.concatenate([np.load(p)["actions"] for p in files])
    return shares(acts.astype(np.int64), n_actions)


def released(meanings: list[str], action: int) -> int:
    """The action's twin with the button up: UPFIRE -> UP, FIRE -> NOOP, a non-firing action
    itself."""
    return meanings.index(meanings[action].replace("FIRE", "") or "NOOP")


def blind_game(env, seed: int, max_steps: int, action_at) -> tuple[float, int]:
    """(score, length) of one game whose action at step t = 1, 2, ... is action_at(t), whatever the
    screen shows."""
    env.reset(seed=seed)
    ret, done, t = 0.0, False, 0
    while not done and t < max_steps:
        t += 1
        _, r, term, trunc, _ = env.step(action_at(t))
        ret, done = ret + r, term or trunc
    return ret, t


def marginal_game(env, seed: int, max_steps: int, p: np.ndarray) -> tuple[float, int]:
    """A game whose actions are drawn independently from p (a generator seeded by the episode
    seed)."""
    rng = np.random.default_rng(seed)
    return blind_game(env, seed, max_steps, lambda t: int(rng.choice(len(p), p=p)))


def scripted_score(env, seed: int, max_steps: int, action: int, twin: int, every: int) -> float:
    """Score of `action` at every step, `twin` at every `every`-th (0: never)."""
    return blind_game(env, seed, max_steps,
                      lambda t: twin if every and t % every == 0 else action)[0]


def main(args: Args) -> int:
    out = Path(args.out)
    side = out.with_suffix(".json")
    refuse_existing([out, side], args.force)
    if args.episodes < 1 or args.max_steps < 1:
        raise ma.UsageError("--episodes and --max-steps must be >= 1")
    if args.marginal_games < 0 or (args.marginal_games and not args.demos):
        raise ma.UsageError("--marginal-games needs --demos and must be >= 0")
    if any(k < 2 for k in args.release_every):
        raise ma.UsageError("--release-every values must be >= 2")
    seeded(args.seed)
    a, wm, sac, n_actions, ck = load_run(Path(args.run_dir))
    env = ma.make_env(a.game, 0)
    meanings = env.unwrapped.get_action_meanings()
    fire = fires(meanings)
    episode_seed = lambda i: 4_000_000 + args.seed + i  # noqa: E731
    seeds = [episode_seed(i) for i in range(args.episodes)]
    make = lambda: av.player_for(a, wm, sac, n_actions, "cpu")  # noqa: E731
    sampled = [play(make(), env, s, args.max_steps, greedy=False) for s in seeds]
    greedy = [play(make(), env, s, args.max_steps, greedy=True) for s in seeds]
    greedy_actions = np.concatenate([p.actions for p in greedy])
    greedy_share = shares(greedy_actions, n_actions)
    top = int(np.argmax(greedy_share))
    scripted = {}
    if args.scripted:
        twin = released(meanings, top)
        scripted[f"{meanings[top]} held"] = [scripted_score(env, s, args.max_steps, top, top, 0)
                                             for s in seeds]
        for k in args.release_every:
            scripted[f"{meanings[top]}, {meanings[twin]} every {k} steps"] = [
                scripted_score(env, s, args.max_steps, top, twin, k) for s in seeds]
    p_demo = demo_shares(a, n_actions) if args.demos else None
    marginal = [marginal_game(env, episode_seed(i), args.max_steps, p_demo)
                for i in range(args.marginal_games)]
    env.close()
    probs = np.concatenate([p.probs for p in sampled])
    cols = dict(sampled_prob_mean=probs.mean(0),
                sampled_argmax_share=shares(probs.argmax(1), n_actions),
                sampled_taken_share=shares(np.concatenate([p.actions for p in sampled]), n_actions),
                greedy_taken_share=greedy_share)
    if args.demos:
        cols["demo_share"] = p_demo
    totals = {"run": f"{a.method} {a.game} seed {a.seed}, step {ck['global_step']}",
              "episode_seeds": seeds,
              "sampled_scores": [p.score for p in sampled],
              "sampled_lengths": [len(p.actions) for p in sampled],
              "greedy_scores": [p.score for p in greedy],
              "greedy_lengths": [len(p.actions) for p in greedy],
              "greedy_distinct_actions": int(len(np.unique(greedy_actions))),
              "greedy_top_action": meanings[top], "greedy_top_share": float(greedy_share[top]),
              **{f"firing_{k}": float(v[fire].sum()) for k, v in cols.items()},
              "sampled_max_firing_argmax_share": float(cols["sampled_argmax_share"][fire].max()),
              "scripted_scores": scripted,
              "marginal_scores": [m[0] for m in marginal],
              "marginal_lengths": [m[1] for m in marginal]}
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["action", "meaning", "fires", *cols])
        for i in range(n_actions):
            w.writerow([i, meanings[i], int(fire[i]), *(f"{v[i]:.4f}" for v in cols.values())])
    side.write_text(json.dumps(totals, indent=1) + "\n")
    t = totals
    print("| run | sampled score | greedy score | firing: sampled mass | arg-max share (sampled) "
          "| taken (sampled) | taken (greedy) | greedy's top action | demos |")
    demo_cell = f"{t['firing_demo_share']:.3f}" if args.demos else "-"
    print(f"| {t['run']} | {np.mean(t['sampled_scores']):.0f} | {np.mean(t['greedy_scores']):.0f} "
          f"| {t['firing_sampled_prob_mean']:.3f} | {t['firing_sampled_argmax_share']:.3f} "
          f"| {t['firing_sampled_taken_share']:.3f} | {t['firing_greedy_taken_share']:.3f} "
          f"| {t['greedy_top_action']} ({t['greedy_top_share']:.3f}) | {demo_cell} |")
    if marginal:
        print(f"the demonstrations' action shares, state ignored: "
              f"{np.mean(t['marginal_scores']):.0f} "
              f"({' '.join(f'{x:g}' for x in t['marginal_scores'])})")
    for name, scores in scripted.items():
        print(f"scripted, {name}: {np.mean(scores):.0f} ({' '.join(f'{x:g}' for x in scores)})")
    return 0


def cli(argv: list[str] | None = None) -> int:
    return run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
