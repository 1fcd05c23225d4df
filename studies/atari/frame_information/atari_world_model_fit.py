"""Can meirl_atari.py's world model learn the frames at all? A fresh RSSM fitted offline on
demonstrations.

    python studies/atari/frame_information/atari_world_model_fit.py --updates 3000 \
        --out studies/atari/frame_information/fit_small.csv
    python studies/atari/frame_information/atari_world_model_fit.py --updates 3000 \
        --cnn-multiplier 16 --out ...

The world model is meirl_atari.py's (the sizes of --preset, overridable here), trained with its own
loss and optimiser (world_model_loss, Adam with its clipping) on 16-step windows of 8 of the shipped
demonstrations; the other 2 are held out (--num-expert-trajs, --held-out). Every --log-every
updates it writes the image NLL on held-out windows, next to the NLL of predicting each held-out
frame by the mean frame of the training demonstrations (a model with no information about the
sprites does no better than that), and the posterior's KL to the prior (nats; an upper bound on
what z adds about the frame beyond h).
In a meirl_atari.py run the world model gets one such update every --train-every agent steps, on
--batch-size agent plus --batch-size expert windows: 6125 updates in 100k steps of the small preset.
"""

from __future__ import annotations

import csv
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
from runfiles import run_cli  # noqa: E402
from studies.atari.common import av, ma, refuse_existing, seeded  # noqa: E402


@dataclasses.dataclass
class Args:
    out: str
    """CSV to write (refused if it exists, unless --force)"""
    game: str = "SpaceInvaders"
    """the game whose demonstrations are fitted"""
    demo_dir: str | None = None
    """demonstrations (default: the shipped experts/atari/<game>-v5)"""
    num_expert_trajs: int = 10
    """demonstrations used, the last --held-out of them held out"""
    held_out: int = 2
    """demonstrations held out for the image NLL"""
    preset: str = "small"
    """meirl_atari.py's preset of the sizes"""
    updates: int = 3000
    """world-model gradient steps"""
    batch_size: int | None = None
    """windows per update (default: 2 x the preset's batch, agent plus expert in a run)"""
    cnn_multiplier: int | None = None
    """encoder and decoder width (default: the preset's)"""
    wm_lr: float | None = None
    """Adam learning rate (default: meirl_atari.py's)"""
    free_nats: float | None = None
    """free nats (default: meirl_atari.py's)"""
    kl_scale: float | None = None
    """KL scale (default: meirl_atari.py's)"""
    log_every: int = 250
    """updates between held-out measurements"""
    eval_windows: int = 64
    """held-out windows per measurement (the same windows every time)"""
    seed: int = 0
    """seed of torch and numpy"""
    force: bool = False
    """overwrite --out"""


def held_out_nll(wm, batch: dict, n_actions: int) -> tuple[float, float]:
    """(image NLL, mean KL(post || prior)) of the world model on one fixed batch of windows."""
    with torch.no_grad():
        h, z, post, prior = ma.filter_sequences(wm, batch, n_actions)
        nll = ma.image_nll_of(wm.decoder, torch.cat([h, z], -1), batch["obs"])
        return float(nll), float(ma.categorical_kl(post, prior).mean())


def main(args: Args) -> int:
    out = Path(args.out)
    refuse_existing([out], args.force)
    if args.updates < 1 or args.log_every < 1 or args.eval_windows < 1:
        raise ma.UsageError("--updates, --log-every and --eval-windows must be >= 1")
    if not 1 <= args.held_out < args.num_expert_trajs:
        raise ma.UsageError("need 1 <= --held-out < --num-expert-trajs")
    if args.preset not in ma.PRESETS:
        raise ma.UsageError(f"unknown --preset {args.preset!r}; choose one of "
                            f"{', '.join(ma.PRESETS)}")
    over = {k: v for k, v in dict(cnn_multiplier=args.cnn_multiplier, wm_lr=args.wm_lr,
                                  free_nats=args.free_nats, kl_scale=args.kl_scale).items()
            if v is not None}
    a = av.resolve(av.Args(game=args.game, preset=args.preset, **over))
    batch = args.batch_size or 2 * a.batch_size
    rng = seeded(args.seed)
    env = ma.make_env(a.game, 0)
    n_actions = int(env.action_space.n)
    env.close()
    demo_dir = ma.demo_dir_of(args.demo_dir, a.game)
    trajs = ma.read_demos(ma.demo_files(demo_dir, args.num_expert_trajs), a.game, n_actions)
    train, test = ma.demo_buffer(trajs[:-args.held_out]), ma.demo_buffer(trajs[-args.held_out:])
    fixed = {k: torch.as_tensor(v) for k, v in
             test.sample_sequences(args.eval_windows, a.sequence_length,
                                   np.random.default_rng(args.seed + 1)).items()}
    mean = (train.obs[:train.size].astype(np.float64) / 255.0 - 0.5).mean(0)
    target = fixed["obs"].numpy().astype(np.float64) / 255.0 - 0.5
    mean_nll = float(0.5 * ((target - mean) ** 2).sum((-1, -2)).mean())
    wm = ma.WorldModel(n_actions, a)
    opt = torch.optim.Adam(wm.parameters(), lr=a.wm_lr, eps=1e-5)
    out.parent.mkdir(parents=True, exist_ok=True)
    # rows are written as they come: a stopped fit keeps its measurements
    f = open(out, "w", newline="")
    w = csv.DictWriter(f, fieldnames=["update", "held_out_image_nll", "mean_frame_nll", "ratio",
                                      "kl", "wall_s"])
    w.writeheader()
    t0 = time.time()
    for u in range(1, args.updates + 1):
        b = {k: torch.as_tensor(v)
             for k, v in train.sample_sequences(batch, a.sequence_length, rng).items()}
        loss, _, _, _ = ma.world_model_loss(
            wm, b, n_actions,
            kl_loss=lambda p, q: av.kl_balanced_loss(p, q, a.kl_balance, a.free_nats,
                                                     a.free_nats_per_step, a.free_nats_prior),
            kl_scale=a.kl_scale)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(wm.parameters(), a.wm_grad_clip)
        opt.step()
        if u % args.log_every == 0 or u == args.updates:
            nll, kl = held_out_nll(wm, fixed, n_actions)
            w.writerow(dict(update=u, held_out_image_nll=round(nll, 4),
                            mean_frame_nll=round(mean_nll, 4), ratio=round(nll / mean_nll, 4),
                            kl=round(kl, 6), wall_s=round(time.time() - t0, 1)))
            f.flush()
            print(f"update {u}/{args.updates}: held-out image NLL {nll:.3f} "
                  f"(mean frame {mean_nll:.3f}, ratio {nll / mean_nll:.3f}) KL {kl:.4g} "
                  f"ETA {(time.time() - t0) / u * (args.updates - u) / 60:.0f} min",
                  flush=True)
    f.close()
    return 0


def cli(argv: list[str] | None = None) -> int:
    return run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
