"""Does a meirl_atari.py policy see the game? Two measures from a finished run's checkpoint.

    python studies/atari/frame_information/atari_frame_information.py \
        --run-dir runs/meirl_atari/SIpool_meirl_small_100k_seed1 \
        --out studies/atari/frame_information/meirl_seed1.csv

1. The world model's image NLL on the demonstrations (16-step windows, as in training) next to two
   baselines that use no latent state at all: the mean frame of those demonstrations and the
   previous frame. A model whose reconstruction is no better than the mean frame has learned nothing
   about where the sprites are. It also gives the posterior's KL to the prior at each window
   position: an upper bound, in nats, on what z adds about the frame beyond h.
2. The policy's dependence on the frames: along episodes played by the sampled policy on real
   frames, a shadow copy of the agent gets the same action history but a constant frame (the
   episode's first). The mean total-variation distance between the two action distributions is 0
   for a policy that ignores the frames; the score of the shadow playing on its own (sampled, the
   same episode seeds) is the score of play without sight. ME-IRL runs see the frames through the
   RSSM; CNN-AIRL runs through their frame stack. With --greedy the greedy policy's scores on real
   and on frozen frames are added.

The checkpoint is only read (checkpoints are not committed: rerun the run's training command first).
One CSV row per measure; the numbers are seeded (--seed) and reproducible on one machine.
"""

from __future__ import annotations

import csv
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
import atari_nets as an  # noqa: E402
from runfiles import run_cli  # noqa: E402
from studies.atari.common import (action_probs, av, load_run, ma, refuse_existing,  # noqa: E402
                                  seeded)


@dataclasses.dataclass
class Args:
    run_dir: str
    """a meirl_atari.py run directory (reads checkpoint.pt only)"""
    out: str = "runs/frame_information.csv"
    """CSV to write (refused if it exists, unless --force)"""
    episodes: int = 5
    """episodes of each evaluation"""
    windows: int = 64
    """16-step demonstration windows for the image NLL (method meirl)"""
    max_steps: int = 27_000
    """agent steps per episode at most"""
    seed: int = 0
    """seed of torch and numpy; episode seeds are 3_000_000 + seed + i"""
    greedy: bool = False
    """also play the greedy policy on real frames and on the first frame only (same seeds)"""
    force: bool = False
    """overwrite --out"""


def mean_frame_nll(frames: np.ndarray) -> float:
    """Image NLL (meirl_atari's unit Gaussian on x / 255 - 0.5, summed over pixels) of predicting
    every frame by the mean frame."""
    x = frames.astype(np.float64) / 255.0 - 0.5
    return float(0.5 * ((x - x.mean(0)) ** 2).sum((1, 2)).mean())


def previous_frame_nll(episodes: list[np.ndarray]) -> float:
    """The same NLL when each frame is predicted by the frame before it (episodes' first frames
    left out)."""
    d = np.concatenate([np.diff(f.astype(np.float64) / 255.0, axis=0) for f in episodes])
    return float(0.5 * (d ** 2).sum((1, 2)).mean())


@torch.no_grad()
def reconstruction(wm, demos, a, n_actions: int, windows: int, rng) -> dict:
    """World-model image NLL and per-position KL(post || prior) on `windows` demonstration
    windows."""
    batch = {k: torch.as_tensor(v)
             for k, v in demos.sample_sequences(windows, a.sequence_length, rng).items()}
    h, z, post, prior = ma.filter_sequences(wm, batch, n_actions)
    kl = ma.categorical_kl(post, prior).mean(1)  # (T,)
    return dict(image_nll=float(ma.image_nll_of(wm.decoder, torch.cat([h, z], -1), batch["obs"])),
                kl_first=float(kl[0]), kl_rest=float(kl[1:].mean()))


@torch.no_grad()
def sight(player: ma.Player, shadow: ma.Player, env, seed: int,
          max_steps: int) -> tuple[float, float, int]:
    """One episode of the sampled policy on real frames: (score, mean TV distance to the shadow fed
    the episode's first frame with the same action history, length)."""
    frame, _ = env.reset(seed=seed)
    f = ma.preprocess(frame)
    first = f
    player.reset(f)
    shadow.reset(first)
    ret, done, t, tv = 0.0, False, 0, []
    while not done and t < max_steps:
        p_real, p_blind = action_probs(player, f), action_probs(shadow, first)
        tv.append(0.5 * float((p_real - p_blind).abs().sum()))
        action = int(torch.multinomial(p_real, 1))
        player.prev_action = shadow.prev_action = action
        frame, r, term, trunc, _ = env.step(action)
        f, ret, done, t = ma.preprocess(frame), ret + r, term or trunc, t + 1
    return ret, float(np.mean(tv)), t


class BlindPlayer:
    """A player that always receives the episode's first frame."""

    def __init__(self, player):
        self.player = player

    def reset(self, frame):
        self.first_frame = frame
        self.player.reset(frame)

    def act(self, frame, rng=None, greedy: bool = False) -> int:
        return self.player.act(self.first_frame, rng, greedy)


def main(args: Args) -> int:
    out = Path(args.out)
    refuse_existing([out], args.force)
    if args.episodes < 1 or args.windows < 1 or args.max_steps < 1:
        raise ma.UsageError("--episodes, --windows and --max-steps must be >= 1")
    rng = seeded(args.seed)
    a, wm, sac, n_actions, ck = load_run(Path(args.run_dir))
    rows = [dict(measure="run", value=a.method,
                 detail=f"{a.game} seed {a.seed}, step {ck['global_step']}")]
    if wm is not None:
        demo_dir = ma.demo_dir_of(a.demo_dir, a.game)
        demos = an.load_demos(demo_dir, a.game, n_actions, a.num_expert_trajs)
        episodes = [np.load(p)["frames"]
                    for p in sorted(demo_dir.glob("traj_*.npz"))[:a.num_expert_trajs]]
        rec = reconstruction(wm, demos, a, n_actions, args.windows, rng)
        rows += [dict(measure="image_nll_world_model", value=rec["image_nll"],
                      detail=f"{args.windows} windows"),
                 dict(measure="image_nll_mean_frame",
                      value=mean_frame_nll(np.concatenate(episodes)), detail="demos"),
                 dict(measure="image_nll_previous_frame", value=previous_frame_nll(episodes),
                      detail="demos"),
                 dict(measure="kl_window_first_step", value=rec["kl_first"], detail="nats, h = 0"),
                 dict(measure="kl_window_later_steps", value=rec["kl_rest"], detail="nats")]
    env = ma.make_env(a.game, 0)
    player = lambda: av.player_for(a, wm, sac, n_actions, "cpu")  # noqa: E731
    make = lambda cls: player() if cls is None else cls(player())  # noqa: E731
    seeds = [3_000_000 + args.seed + i for i in range(args.episodes)]
    played = [sight(make(None), make(None), env, s, args.max_steps) for s in seeds]
    blind = [ma.evaluate(make(BlindPlayer), env, s, 1, args.max_steps)[0][0] for s in seeds]
    rows += [dict(measure="score_real_frames", value=float(np.mean([p[0] for p in played])),
                  detail=" ".join(f"{p[0]:g}" for p in played)),
             dict(measure="score_first_frame_only", value=float(np.mean(blind)),
                  detail=" ".join(f"{b:g}" for b in blind)),
             dict(measure="tv_real_vs_first_frame", value=float(np.mean([p[1] for p in played])),
                  detail=" ".join(f"{p[1]:.4f}" for p in played))]
    if args.greedy:
        for measure, cls in (("greedy_score_real_frames", None),
                             ("greedy_score_first_frame_only", BlindPlayer)):
            scores = [ma.evaluate(make(cls), env, s, 1, args.max_steps, greedy=True)[0][0]
                      for s in seeds]
            rows.append(dict(measure=measure, value=float(np.mean(scores)),
                             detail=" ".join(f"{x:g}" for x in scores)))
    env.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["measure", "value", "detail"])
        w.writeheader()
        w.writerows(rows)
    for r in rows:
        v = r["value"]
        print(f"{r['measure']:28s} {v if isinstance(v, str) else f'{v:.4f}'}  ({r['detail']})")
    return 0


def cli(argv: list[str] | None = None) -> int:
    return run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
