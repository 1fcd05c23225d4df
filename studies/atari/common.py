"""What the Atari studies that read a meirl_atari.py run share: the engine's modules, the refusal
to overwrite an output, the seeding, the run's checkpoint and the policy's action distribution.

A study script puts the repository on sys.path and imports from here:

    sys.path.insert(0, str(ROOT))
    from studies.atari.common import ma, av, load_run, refuse_existing, seeded
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # also when this file is run or imported by its own path
import meirl_atari as ma  # noqa: E402

sys.path.insert(0, str(ROOT / "variants"))
import atari_variants as av  # noqa: E402


def refuse_existing(paths: list[Path], force: bool) -> None:
    """Refuse (UsageError) the first of the outputs `paths` that exists, unless `force`."""
    for path in paths:
        if path.exists() and not force:
            raise ma.UsageError(f"{path} exists; pass --force to replace it")


def seeded(seed: int) -> np.random.Generator:
    """Seed torch on one thread (reproducible on one machine) and return numpy's generator of the
    same seed."""
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def load_run(run_dir: Path):
    """(resolved Args, world model or None, SAC, n_actions, checkpoint) of a run's checkpoint.pt."""
    ck_path = run_dir / "checkpoint.pt"
    if not ck_path.exists():
        raise ma.UsageError(f"{ck_path} does not exist")
    a, nets, n_actions, ck = av.load_run(run_dir)
    return a, nets.wm, nets.sac.eval(), n_actions, ck


def action_probs(player: ma.Player, frame) -> torch.Tensor:
    """The policy's action distribution at `frame`, advancing the player's online state (as
    Player.act)."""
    return player.sac.policy(player.observe(frame))[0][0]
