"""A killed ME-IRL run (variants/mujoco_variants.py, which resumes through meirl_mujoco.py's
start_or_resume) resumes exactly: kill -9 at a random point (inside a checkpoint write
included), or a corrupt checkpoint, then --resume gives the logs and final weights of an
uninterrupted run."""

import csv
import dataclasses
import hashlib
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
import variants.mujoco_variants as mm  # noqa: E402
from test_meirl_mujoco_golden import DEMO, SKIP_COLUMNS, digest, tiny_args  # noqa: E402

RUN = dict(total_timesteps=100, checkpoint_every=20, eval_every=20)


def cli_flags(args: mm.Args) -> list[str]:
    flags = []
    for f in dataclasses.fields(args):
        v = getattr(args, f.name)
        name = "--" + f.name.replace("_", "-")
        if isinstance(v, bool):
            flags.append(name if v else "--no-" + f.name.replace("_", "-"))
        elif v is not None:
            flags += [name, str(v)]
    return flags


def fingerprint(run_dir: Path):
    ck = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    h = hashlib.sha256()
    digest({k: ck[k]
            for k in ("actor", "qf1", "qf2", "reward_net", "potential_net", "model", "log_alpha",
                               "rb", "gen")}, h)
    with open(run_dir / "eval.csv", newline="") as f:
        rows = [{k: v for k, v in r.items() if k not in SKIP_COLUMNS} for r in csv.DictReader(f)]
    return ck["step"], h.hexdigest(), rows


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    run = tmp_path_factory.mktemp("ref") / "run"
    mm.main(tiny_args(run, **RUN))
    return fingerprint(run)


def run_cli(args: mm.Args, resume=False, kill_after_checkpoint=False, seed=0):
    cmd = [sys.executable, str(ROOT / "variants" / "mujoco_variants.py"),
           *cli_flags(args)] + (["--resume"] if resume else [])
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    if kill_after_checkpoint:
        ck = Path(args.run_dir) / "checkpoint.pt"
        while not ck.exists() and proc.poll() is None:
            time.sleep(0.01)
        time.sleep(random.Random(seed).uniform(0.0, 1.5))
        proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate(timeout=300)
    return proc.returncode, err


@pytest.mark.parametrize("seed", [0, 1])
def test_kill_then_resume_equals_uninterrupted(reference, tmp_path, seed):
    args = tiny_args(tmp_path / "run", **RUN)
    run_cli(args, kill_after_checkpoint=True, seed=seed)
    for _ in range(5):  # resume until it finishes (a kill may have left it mid-way)
        rc, err = run_cli(args, resume=True)
        assert rc == 0, err
        if fingerprint(tmp_path / "run")[0] == RUN["total_timesteps"]:
            break
    assert fingerprint(tmp_path / "run") == reference


def test_corrupt_checkpoint_falls_back_to_the_previous_one(reference, tmp_path, capsys):
    run = tmp_path / "run"
    # the finished run: checkpoint at step 100, the previous one at step 80
    mm.main(tiny_args(run, **RUN))
    ck = run / "checkpoint.pt"
    data = bytearray(ck.read_bytes())
    data[len(data) // 2: len(data) // 2 + 4096] = bytes(4096)  # a 4 KB hole in the middle
    ck.write_bytes(bytes(data))
    (run / "checkpoint.pt.tmp").write_bytes(b"left by a kill")
    out = mm.main(tiny_args(run, **RUN, resume=True))
    assert "previous checkpoint" in capsys.readouterr().err
    assert out["steps"] == 20  # steps 80..100 were run again
    assert not (run / "checkpoint.pt.tmp").exists()
    assert fingerprint(run) == reference


def test_resume_refuses_a_changed_network_in_one_line(tmp_path):
    args = tiny_args(tmp_path / "run", **{**RUN, "total_timesteps": 40})
    assert run_cli(args)[0] == 0  # in its own process: this one would hold the folder's lock
    rc, err = run_cli(tiny_args(tmp_path / "run",
                                **{**RUN, "total_timesteps": 40, "critic_hidden": 32}), resume=True)
    assert rc == 2
    assert err.strip().count("\n") == 0 and "--critic-hidden" in err
