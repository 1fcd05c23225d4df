"""How much history do meirl_atari.py's training windows miss? The feature gap that --burn-in
closes.

    python studies/atari/burn_in_gap/atari_burn_in_gap.py \
        --run-dir runs/meirl_atari/SIpool_meirl_cnn16_small_100k_seed1 \
        --out studies/atari/burn_in_gap/meirl_cnn16_seed1.csv

Acting filters the RSSM over the whole episode; training filters each sampled window from a zero
state (h = 0, z = 0), so a window's first features know nothing of what came before it. On the
demonstrations, for windows at random offsets, this compares the features of the window's k-th step
(filtered from the window's start) with those of the same step filtered from the episode's start,
for k = 0 .. --positions - 1:
- tv: the total-variation distance between the policy's action distributions at the two features;
- h_gap: ||h_window - h_episode|| / ||h_episode||, the recurrent state's relative distance.
The floor row repeats both measures between two filterings from the episode's start that differ only
in the sampled z: no burn-in can take the gap below it. A burn-in of B steps uses positions B .. B +
sequence_length - 1 of a window; the summary lines give the gap averaged over those positions for
several B. The checkpoint is only read; numbers are seeded (--seed) and reproducible on one machine.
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
from runfiles import run_cli  # noqa: E402
from studies.atari.common import load_run, ma, refuse_existing, seeded  # noqa: E402


@dataclasses.dataclass
class Args:
    run_dir: str
    """a meirl_atari.py run directory of --method meirl (reads checkpoint.pt only)"""
    out: str = "runs/burn_in_gap.csv"
    """CSV to write (refused if it exists, unless --force)"""
    windows: int = 8
    """windows per demonstration episode"""
    positions: int = 48
    """window positions k measured (burn-in B is read off positions B .. B + sequence_length - 1)"""
    seed: int = 0
    """seed of torch and numpy (window offsets and z samples)"""
    force: bool = False
    """overwrite --out"""


@torch.no_grad()
def filter_episode(wm, frames: torch.Tensor, prev_actions: torch.Tensor, n_actions: int) -> tuple:
    """(h, z) of each step of one sequence filtered from a zero state, its first step flagged
    first."""
    is_first = torch.zeros(len(frames), 1, dtype=torch.bool)
    is_first[0] = True
    h, z, _, _ = ma.filter_sequences(wm, dict(obs=frames[:, None],
                                               prev_action=prev_actions[:, None],
                                               is_first=is_first), n_actions)
    return h[:, 0], z[:, 0]


@torch.no_grad()
def gaps(sac, h_a, z_a, h_b, z_b) -> tuple[np.ndarray, np.ndarray]:
    """Per-step TV between the policy's action distributions and relative distance of h, a
    against b."""
    p_a = sac.policy(torch.cat([h_a, z_a], -1))[0]
    p_b = sac.policy(torch.cat([h_b, z_b], -1))[0]
    tv = 0.5 * (p_a - p_b).abs().sum(-1)
    h_gap = (h_a - h_b).norm(dim=-1) / h_b.norm(dim=-1).clamp_min(1e-8)
    return tv.numpy(), h_gap.numpy()


def main(args: Args) -> int:
    out = Path(args.out)
    refuse_existing([out], args.force)
    if args.windows < 1 or args.positions < 1:
        raise ma.UsageError("--windows and --positions must be >= 1")
    rng = seeded(args.seed)
    a, wm, sac, n_actions, ck = load_run(Path(args.run_dir))
    if wm is None:
        raise ma.UsageError(f"{args.run_dir} is a {a.method} run; the burn-in gap needs "
                            "--method meirl")
    demo_dir = ma.demo_dir_of(a.demo_dir, a.game)
    trajs = ma.read_demos(ma.demo_files(demo_dir, a.num_expert_trajs), a.game, n_actions)
    K = args.positions
    tv, hg, tv_floor, hg_floor = [], [], [], []
    for frames, actions, *_ in trajs:
        frames = torch.as_tensor(frames)
        prev = torch.as_tensor(np.concatenate([[0], actions]), dtype=torch.long)
        if len(frames) <= K:
            continue
        h_ep, z_ep = filter_episode(wm, frames, prev, n_actions)
        h_ep2, z_ep2 = filter_episode(wm, frames, prev, n_actions)
        t, g = gaps(sac, h_ep2, z_ep2, h_ep, z_ep)
        tv_floor.append(t[1:]), hg_floor.append(g[1:])
        for s in rng.integers(1, len(frames) - K + 1, size=args.windows):
            h_w, z_w = filter_episode(wm, frames[s:s + K], prev[s:s + K], n_actions)
            t, g = gaps(sac, h_w, z_w, h_ep[s:s + K], z_ep[s:s + K])
            tv.append(t), hg.append(g)
    if not tv:
        raise ma.UsageError(f"no demonstration in {demo_dir} is longer than --positions {K}")
    tv, hg = np.mean(tv, 0), np.mean(hg, 0)
    floor_tv, floor_hg = (float(np.concatenate(tv_floor).mean()),
                          float(np.concatenate(hg_floor).mean()))
    rows = [dict(position=k, tv=float(tv[k]), h_gap=float(hg[k])) for k in range(K)]
    rows.append(dict(position="floor", tv=floor_tv, h_gap=floor_hg))
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["position", "tv", "h_gap"])
        w.writeheader()
        w.writerows(rows)
    L = a.sequence_length
    print(f"{a.game} {a.method} seed {a.seed}, step {ck['global_step']}: {len(tv_floor)} episodes, "
          f"{args.windows} windows each; floor tv {floor_tv:.4f} h_gap {floor_hg:.4f}")
    for b in [0, 4, 8, 16, 32]:
        if b + L <= K:
            print(f"burn-in {b:2d}: tv {tv[b:b + L].mean():.4f}  h_gap {hg[b:b + L].mean():.4f}  "
                  f"(first position {tv[b]:.4f} / {hg[b]:.4f})")
    return 0


def cli(argv: list[str] | None = None) -> int:
    return run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
