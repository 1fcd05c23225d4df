"""Uniform-random play on the sticky-action Atari tasks: the floor that the Atari returns are read
against.

    python scripts/atari_random.py --games SpaceInvaders BattleZone --episodes 30 \
        --out results/atari/random_play/random_baseline.csv \
        --force   # --force: replace the committed table

The same emulator steps as meirl_atari.py and atari_expert.py (ALE/<Game>-v5, 4 frames per agent
step, sticky actions 0.25, full action set of the v5 id; their max-pooling of the last two frames
changes what is observed, not the score), one uniform-random action per agent step, raw game scores,
each episode capped at --max-steps agent steps (ALE's own cap is 27k = 108k frames). Seeded: episode
i of a game resets with seed + i and draws actions from numpy's generator seeded with seed.
"""

from __future__ import annotations

import csv
import dataclasses
import sys
from pathlib import Path

import ale_py
import gymnasium as gym
import numpy as np
import tyro

gym.register_envs(ale_py)
GAMES = ("SpaceInvaders", "BattleZone")


@dataclasses.dataclass
class Args:
    games: tuple[str, ...] = GAMES
    """games to play (SpaceInvaders, BattleZone)"""
    episodes: int = 30
    """episodes per game"""
    seed: int = 0
    """first episode's reset seed and the action generator's seed"""
    max_steps: int = 27_000
    """cap on an episode in agent steps"""
    out: str = "results/atari/random_play/random_baseline.csv"
    """CSV of one row per game (mean, std, median, min, max, the returns)"""
    force: bool = False
    """replace --out if it exists"""


def play(game: str, episodes: int, seed: int, max_steps: int) -> list[float]:
    env = gym.make(f"ALE/{game}-v5")
    rng = np.random.default_rng(seed)
    returns = []
    for i in range(episodes):
        env.reset(seed=seed + i)
        total, done, t = 0.0, False, 0
        while not done and t < max_steps:
            _, r, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
            total, done, t = total + float(r), terminated or truncated, t + 1
        returns.append(total)
    env.close()
    return returns


def main(args: Args) -> list[dict]:
    bad = [g for g in args.games if g not in GAMES]
    if bad or args.episodes < 1 or args.max_steps < 1:
        print(f"error: need games among {', '.join(GAMES)} (got {', '.join(bad) or 'ok'}), "
              "--episodes >= 1, --max-steps >= 1", file=sys.stderr)
        sys.exit(2)
    if not 0 <= args.seed < 2**31:
        print(f"error: --seed must be in [0, 2^31), got {args.seed}", file=sys.stderr)
        sys.exit(2)
    if Path(args.out).exists() and not args.force:
        print(f"error: {args.out} exists: pass --force to replace it or choose another --out",
              file=sys.stderr)
        sys.exit(2)
    rows = []
    for game in args.games:
        r = np.array(play(game, args.episodes, args.seed, args.max_steps))
        rows.append(dict(env_id=f"ALE/{game}-v5", episodes=len(r), seed=args.seed,
                         mean=round(float(r.mean()), 1), std=round(float(r.std()), 1),
                         median=float(np.median(r)), min=float(r.min()), max=float(r.max()),
                         returns=" ".join(f"{x:g}" for x in r)))
        print(f"{game}: {r.mean():.1f} +- {r.std():.1f} over {len(r)} uniform-random episodes",
              flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
