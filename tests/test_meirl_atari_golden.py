"""The Atari learner reproduces its recorded numbers (eager, CPU, one thread), to float rounding.

tests/golden/meirl_atari.json holds, for tiny fixed-seed runs on seeded random demonstrations, a
fingerprint of every final network tensor (its sum and its sum of |x|, in float64) and the
evaluation and progress rows. "defaults" is ME-IRL at its defaults: the teaching file
meirl_atari.py and the engine variants/atari_variants.py must both reproduce it. The other entries
cover the engine's baseline and ablation paths. Written by
`python tests/test_meirl_atari_golden.py --write`.

Why a tolerance and not a hash: CPUs with different vector units round float32 matmuls
differently (see tests/test_meirl_mujoco_golden.py); RTOL is that file's.
"""

import csv
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
from test_meirl_mujoco_golden import RTOL, fingerprint, mismatches  # noqa: E402

GOLDEN = ROOT / "tests" / "golden" / "meirl_atari.json"
BASE = ["--preset", "tiny", "--num-expert-trajs", "2", "--total-timesteps", "64",
        "--eval-every", "32", "--checkpoint-every", "64", "--eval-max-steps", "300"]
# engine-only settings, each with the engine's flags
CONFIGS = {
    "defaults": [],
    "cnn-airl": ["--method", "cnn-airl"],
    "logit_replay": ["--policy-reward", "logit", "--disc-negatives", "replay"],
    "soft-logit_running-norm": ["--policy-reward", "soft-logit", "--reward-norm", "running"],
    "burn-in_extra-updates": ["--burn-in", "4", "--wm-updates", "2", "--disc-updates", "2"],
    "free-nats_per-step_posterior-only": ["--free-nats", "0.5", "--free-nats-per-step",
                                          "--no-free-nats-prior", "--kl-scale", "1.0"],
}
NETS = ("wm", "disc", "sac", "reward_norm")
SKIP_COLUMNS = ("wall_s", "sps")


def write_demos(path: Path) -> Path:
    """Two seeded random SpaceInvaders demonstrations of 30 steps, in the shipped pipeline."""
    from atari_env import OBS_PIPELINE

    path.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(2):
        np.savez_compressed(
            path / f"traj_{i:02d}.npz", frames=rng.integers(0, 255, (31, 64, 64), dtype=np.uint8),
            actions=rng.integers(0, 6, 30), rewards=np.zeros(30, np.float32),
            terminated=np.bool_(i == 0), game=np.str_("SpaceInvaders"), n_actions=np.int64(6),
            obs_pipeline=np.str_(OBS_PIPELINE))
    return path


def rows_of(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in SKIP_COLUMNS} for r in csv.DictReader(f)]


def record(cli, flags: list[str], tmp: Path) -> dict:
    """Run `cli` on the tiny run with `flags`; the fingerprint of its networks and its logs."""
    torch.set_num_threads(1)
    run = tmp / "run"
    argv = BASE + ["--demo-dir", str(write_demos(tmp / "demos")), "--run-dir", str(run)] + flags
    assert cli(argv) == 0
    ck = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)
    return {"networks": fingerprint({k: ck[k] for k in NETS if k in ck}),
            "eval": rows_of(run / "eval.csv"), "progress": rows_of(run / "progress.csv")}


def differences(got: dict, expected: dict) -> list[str]:
    """mismatches() on the networks and the evaluation rows, then on the progress rows."""
    out = mismatches(got, expected, RTOL)
    return out + mismatches(dict(networks={}, eval=got["progress"]),
                            dict(networks={}, eval=expected["progress"]), RTOL)


def engine_cli():
    sys.path.insert(0, str(ROOT / "variants"))
    import atari_variants

    return atari_variants.cli


def test_teaching_file_reproduces_the_defaults(tmp_path):
    import meirl_atari

    expected = json.loads(GOLDEN.read_text())["defaults"]
    assert differences(record(meirl_atari.cli, [], tmp_path), expected) == []


@pytest.mark.parametrize("name", list(CONFIGS))
def test_engine_reproduces_recorded_numbers(name, tmp_path):
    expected = json.loads(GOLDEN.read_text())[name]
    assert differences(record(engine_cli(), CONFIGS[name], tmp_path), expected) == []


def test_tolerance_sees_a_real_change(tmp_path):
    """Planted failure: the defaults with an update every 4 steps instead of 8 are caught."""
    expected = json.loads(GOLDEN.read_text())["defaults"]
    assert differences(record(engine_cli(), ["--train-every", "4"], tmp_path), expected) != []


if __name__ == "__main__":
    if "--write" not in sys.argv:
        sys.exit("usage: python tests/test_meirl_atari_golden.py --write   (records the numbers)")
    import meirl_atari

    out = {}
    for name, flags in CONFIGS.items():
        with tempfile.TemporaryDirectory() as tmp:
            out[name] = record(meirl_atari.cli, flags, Path(tmp))
        print(name, len(out[name]["networks"]), "tensors",
              [r["return_mean"] for r in out[name]["eval"]])
    GOLDEN.write_text(json.dumps(out, indent=1) + "\n")
