"""sac_expert.py: golden numbers, exact resume (also after SIGKILL), resume checks, shipping rule,
arguments."""

import csv
import dataclasses
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import mujoco_demos as md
import runfiles as rf
import gradient_steps
import sac_expert
from conftest import ROOT
from test_meirl_mujoco_golden import fingerprint, mismatches

GOLDEN = ROOT / "tests" / "golden" / "sac_expert_tiny.json"
NETS = ("actor", "qf1", "qf2", "qf1_t", "qf2_t")


def golden_args(run_dir, **kw):
    """Hopper-v4, 400 steps, learning from step 150: warm-up, critic, actor and alpha paths all
    run."""
    base = dict(env_id="Hopper-v4", total_timesteps=400, learning_starts=150, batch_size=32,
                hidden=32, eval_every=200, eval_episodes=1, checkpoint_every=200,
                run_dir=str(run_dir))
    return sac_expert.Args(**{**base, **kw})


def progress(run_dir) -> list[list[str]]:
    """progress.csv's rows, header included, less column 5 (wall-clock SPS)."""
    with open(Path(run_dir) / "progress.csv", newline="") as f:
        return [r[:5] for r in csv.reader(f)]


def summary(run_dir) -> dict:
    """The golden record: every network tensor's fingerprint and the progress rows, compared to
    float rounding by test_meirl_mujoco_golden.mismatches (whose docstring says why CPUs differ)."""
    ck = torch.load(Path(run_dir) / "checkpoint.pt", weights_only=False)
    header, *rows = progress(run_dir)
    return {"networks": fingerprint({k: ck[k] for k in NETS + ("log_alpha",)}),
            "eval": [dict(zip(header, r)) for r in rows]}


def final_state(run_dir):
    ck = torch.load(Path(run_dir) / "checkpoint.pt", weights_only=False)
    return ck, progress(run_dir)


def assert_same_run(a, b):
    (ck_a, log_a), (ck_b, log_b) = a, b
    assert log_a == log_b
    for k in NETS + ("q_opt", "actor_opt", "a_opt"):
        sa, sb = ck_a[k], ck_b[k]
        flat_a = sa["state"] if "state" in sa else sa
        flat_b = sb["state"] if "state" in sb else sb
        assert str(flat_a.keys()) == str(flat_b.keys())
        for key in flat_a:
            va, vb = flat_a[key], flat_b[key]
            for x, y in (zip(va.values(), vb.values()) if isinstance(va, dict) else [(va, vb)]):
                torch.testing.assert_close(x, y, rtol=0, atol=0)
    torch.testing.assert_close(ck_a["log_alpha"], ck_b["log_alpha"], rtol=0, atol=0)
    np.testing.assert_array_equal(ck_a["buffer"]["obs"], ck_b["buffer"]["obs"])


@pytest.fixture(autouse=True)
def _private_experts(tmp_path, monkeypatch):
    """Whatever a test does, the real experts/ stays out of reach."""
    monkeypatch.setattr(md, "EXPERT_DIR", tmp_path / "no-experts")
    monkeypatch.setattr(md, "MANIFEST", tmp_path / "no-experts" / "manifest.json")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run = tmp_path_factory.mktemp("full") / "run"
    sac_expert.main(golden_args(run))
    return run


def test_eager_update_reproduces_the_golden_run(uninterrupted):
    expected = json.loads(GOLDEN.read_text())
    assert mismatches(summary(uninterrupted), expected) == []


def test_compiled_update_agrees_with_the_golden_run(tmp_path, capsys):
    """--compile runs the whole update as one compiled graph (adam_step for the optimiser): the same
    numbers as the eager golden run to float tolerance, with no fallback to eager."""
    sac_expert.main(golden_args(tmp_path / "run", compile=True))
    assert "torch.compile failed" not in capsys.readouterr().err
    assert mismatches(summary(tmp_path / "run"), json.loads(GOLDEN.read_text())) == []


def test_golden_tolerance_sees_a_real_change(tmp_path):
    """Planted failure: a discount of 0.985 instead of 0.99 is caught by the golden comparison."""
    sac_expert.main(golden_args(tmp_path / "run", gamma=0.985))
    assert mismatches(summary(tmp_path / "run"), json.loads(GOLDEN.read_text())) != []


def test_stop_and_resume_equals_uninterrupted(uninterrupted, tmp_path):
    run = tmp_path / "run"
    sac_expert.main(golden_args(run, total_timesteps=263))  # stops inside an episode
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["episode"]["env"]["elapsed_steps"] > 0
    sac_expert.main(golden_args(run, resume=True))
    assert_same_run(final_state(run), final_state(uninterrupted))


def test_resume_cuts_log_rows_after_the_checkpoint(uninterrupted, tmp_path):
    run = tmp_path / "run"
    sac_expert.main(golden_args(run, total_timesteps=200))
    with open(run / "progress.csv", "a") as f:  # rows a killed run wrote after its last checkpoint
        f.write("230,train,5.0,0.0,0.9,\n260,eval,7.0,0.0,0.9,300.0\n270,tra")
    sac_expert.main(golden_args(run, resume=True))
    assert_same_run(final_state(run), final_state(uninterrupted))


KILL_IN_SAVE = """
import os, signal, sys
sys.path.insert(0, {root!r})
import runfiles, sac_expert, tyro
real, calls = os.replace, []
def replace(src, dst):
    calls.append(dst)
    if len(calls) == {n}:  # die between the renames of a checkpoint write
        os.kill(os.getpid(), signal.SIGKILL)
    real(src, dst)
runfiles.os.replace = replace
sac_expert.main(tyro.cli(sac_expert.Args))
"""


def cli(run, *extra):
    a = golden_args(run)
    return ["--env-id", a.env_id, "--total-timesteps", str(a.total_timesteps), "--learning-starts",
            str(a.learning_starts), "--batch-size", str(a.batch_size), "--hidden", str(a.hidden),
            "--eval-every", str(a.eval_every), "--eval-episodes", "1", "--checkpoint-every", "50",
            "--run-dir", str(run), *extra]


def test_sigkill_then_resume_equals_uninterrupted(uninterrupted, tmp_path):
    """One run killed inside a checkpoint write, one at a random instant; both resumed to the
    end."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    inside = tmp_path / "inside"
    # 9th rename: inside the 4th checkpoint write (step 200)
    code = KILL_IN_SAVE.format(root=str(ROOT), n=9)
    p = subprocess.run([sys.executable, "-c", code, *cli(inside)], env=env, capture_output=True,
                       text=True)
    assert p.returncode == -signal.SIGKILL, p.stderr[-2000:]
    randomly = tmp_path / "random"
    proc = subprocess.Popen([sys.executable, "sac_expert.py", *cli(randomly)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 600  # a loaded machine can take long to import torch and reach step 50
    while not (randomly
               / "checkpoint.pt").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    time.sleep(random.Random(os.getpid()).uniform(0.0, 0.5))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    for run in (inside, randomly):
        sac_expert.main(dataclasses.replace(golden_args(run), checkpoint_every=50, resume=True))
        assert_same_run(final_state(run), final_state(uninterrupted))
        assert not list(run.glob("*.tmp"))


def test_resume_refuses_changes_that_alter_the_run(tmp_path, capsys):
    run = tmp_path / "run"
    sac_expert.main(golden_args(run, total_timesteps=160))
    record = (run / "args.json").read_text()
    with pytest.raises(rf.UsageError, match=r"--batch-size, --hidden, --noise-std"):
        sac_expert.main(golden_args(run, total_timesteps=170, resume=True, hidden=64, noise_std=0.3,
                                    batch_size=8))
    with pytest.raises(rf.UsageError, match="--total-timesteps"):
        sac_expert.main(golden_args(run, total_timesteps=150, resume=True))
    capsys.readouterr()
    sac_expert.main(
        golden_args(run, total_timesteps=170, resume=True, threads=1, checkpoint_every=5))
    assert "--total-timesteps 160 -> 170" in capsys.readouterr().out
    assert (run / "args.json").read_text() == record  # the original record is kept


def test_corrupt_checkpoint_falls_back_to_the_previous_one(tmp_path, capsys):
    run = tmp_path / "run"
    sac_expert.main(golden_args(run, total_timesteps=200, checkpoint_every=100, eval_every=100))
    raw = bytearray((run / "checkpoint.pt").read_bytes())
    raw[len(raw) // 2: len(raw) // 2 + 4096] = bytes(4096)  # a 4 KB bit-flip
    (run / "checkpoint.pt").write_bytes(bytes(raw))
    capsys.readouterr()
    sac_expert.main(
        golden_args(run, total_timesteps=200, checkpoint_every=100, eval_every=100, resume=True))
    out = capsys.readouterr()
    assert "previous checkpoint" in out.err and out.err.count("\n") == 1
    assert "resumed" in out.out and "at step 200" in out.out


# ---- warm start (networks without the replay buffer) ------------------------------------------
def test_warm_pt_holds_the_checkpoints_networks_without_the_buffer(tmp_path):
    run = tmp_path / "a"
    sac_expert.main(golden_args(run, total_timesteps=200))
    warm, ck = rf.load_checkpoint(run / "warm.pt"), torch.load(run / "checkpoint.pt",
                                                               weights_only=False)
    assert "buffer" not in warm and warm["step"] == ck["step"] == 200
    assert (run / "warm.pt").stat().st_size < (run / "checkpoint.pt").stat().st_size
    for k in NETS + ("log_alpha",):
        a, b = warm[k], ck[k]
        for x, y in (zip(a.values(), b.values()) if isinstance(a, dict) else [(a, b)]):
            torch.testing.assert_close(x, y, rtol=0, atol=0)


def test_warm_start_refills_the_buffer_before_it_updates_again(tmp_path):
    src = tmp_path / "a"
    sac_expert.main(golden_args(src, total_timesteps=200))
    before = torch.load(src / "checkpoint.pt", weights_only=False)
    # 100 refill steps without an update: the networks arrive unchanged, the buffer holds only new
    # steps
    refill = tmp_path / "b"
    sac_expert.main(golden_args(refill, total_timesteps=300, learning_starts=100,
                                warm_start=str(src / "warm.pt")))
    ck = torch.load(refill / "checkpoint.pt", weights_only=False)
    assert ck["step"] == 300 and len(ck["buffer"]["obs"]) == 100 and ck["update_from"] == 300
    for k in NETS:
        for name, v in ck[k].items():
            torch.testing.assert_close(v, before[k][name], rtol=0, atol=0)
    assert ck["episodes"] > before["episodes"]
    # past the refill it learns again; the chain of commands names the source run first
    cont = tmp_path / "c"
    sac_expert.main(golden_args(cont, total_timesteps=400, learning_starts=100,
                                warm_start=str(src / "warm.pt")))
    ck = torch.load(cont / "checkpoint.pt", weights_only=False)
    assert not torch.equal(ck["actor"]["mean.weight"], before["actor"]["mean.weight"])
    assert len(ck["commands"]) == 2 and f"--run-dir {src}" in ck["commands"][0]
    assert "--warm-start" in ck["commands"][1]
    rows = progress(cont)
    assert rows[0][0] == "step" and all(int(r[0]) > 200
                                        for r in rows[1:]) and ["400", "eval"] == rows[-1][:2]
    assert (cont / "best_actor.pt").exists()  # the source's best, kept for --ship's comparison
    warm = rf.load_checkpoint(cont / "warm.pt")
    assert warm["commands"] == ck["commands"]  # a second warm start continues the chain


@pytest.mark.parametrize("change, message", [
    ({"hidden": 64}, "--hidden"), ({"total_timesteps": 200}, "not beyond"),
    ({"resume": True}, "pass one"), ({"warm_start": "nowhere/warm.pt"}, "not a file"),
])
def test_warm_start_refuses_what_would_not_continue_the_run(tmp_path, change, message):
    src = tmp_path / "a"
    sac_expert.main(golden_args(src, total_timesteps=200))
    kw = {"total_timesteps": 300, "warm_start": str(src / "warm.pt"), **change}
    with pytest.raises(rf.UsageError, match=message):
        sac_expert.main(golden_args(tmp_path / "b", **kw))
    assert not (tmp_path / "b").exists()


# ---- shipping ----------------------------------------------------------------------------------
@pytest.fixture
def expert_copy(tmp_path, monkeypatch):
    """A private copy of the shipped InvertedPendulum experts; the real experts/ is never
    touched."""
    d = tmp_path / "experts"
    d.mkdir()
    for name in ("InvertedPendulum-v4__std0.5.pt", "manifest.json"):
        shutil.copy(ROOT / "experts" / name, d / name)
    monkeypatch.setattr(md, "EXPERT_DIR", d)
    monkeypatch.setattr(md, "MANIFEST", d / "manifest.json")
    return d


def pendulum_args(run_dir, **kw):
    base = dict(env_id="InvertedPendulum-v4", total_timesteps=120, learning_starts=100,
                batch_size=16, hidden=16, eval_every=60, eval_episodes=1, final_eval_episodes=2,
                checkpoint_every=60, run_dir=str(run_dir))
    return sac_expert.Args(**{**base, **kw})


def digests(folder):
    return {p.name: rf.sha256_file(p) for p in sorted(folder.iterdir())}


def test_no_ship_by_default_and_a_worse_expert_is_not_shipped(expert_copy, tmp_path, capsys):
    before = digests(expert_copy)
    sac_expert.main(pendulum_args(tmp_path / "a"))
    assert digests(expert_copy) == before
    sac_expert.main(pendulum_args(tmp_path / "b", ship=True))
    assert "not shipped" in capsys.readouterr().out
    assert digests(expert_copy) == before


def test_ship_replaces_a_beaten_expert_and_records_the_command(expert_copy, tmp_path):
    name = "InvertedPendulum-v4__std0.5.pt"
    torch.manual_seed(3)
    weak = md.Actor(4, 1, [-3.0], [3.0], hidden=8)
    with torch.no_grad():
        weak.mean.bias.fill_(10.0)  # always pushes hard right: falls at once
    md.save_actor(weak, expert_copy / name, {})
    sac_expert.main(pendulum_args(tmp_path / "a", ship=True, q_lr=2e-3))
    entry = md.read_manifest()[name]
    assert entry["eval_episodes"] == 2 and entry["eval_seeds"] == "100000..100001"
    assert "--q-lr 0.002" in entry["train_command"] and "--hidden 16" in entry["train_command"]
    assert "--final-eval-episodes 2" in entry["train_command"]
    _, meta = md.load_actor(expert_copy / name)
    assert meta == entry


def test_ship_after_a_warm_start_records_the_whole_chain(expert_copy, tmp_path):
    name = "InvertedPendulum-v4__std0.5.pt"
    weak = md.Actor(4, 1, [-3.0], [3.0], hidden=8)
    with torch.no_grad():
        weak.mean.bias.fill_(10.0)
    md.save_actor(weak, expert_copy / name, {})
    sac_expert.main(pendulum_args(tmp_path / "a"))
    sac_expert.main(
        pendulum_args(tmp_path / "b", total_timesteps=180, learning_starts=20, ship=True,
                                  warm_start=str(tmp_path / "a" / "warm.pt")))
    first, second = md.read_manifest()[name]["train_command"].split(" && ")
    assert "--total-timesteps 120" in first and f"--run-dir {tmp_path / 'a'}" in first
    assert "--total-timesteps 180" in second and "--warm-start" in second


# ---- arguments ---------------------------------------------------------------------------------
@pytest.mark.parametrize("change, message", [
    ({"gamma": float("nan")}, "--gamma"), ({"gamma": 1.5}, "--gamma"), ({"tau": 0.0}, "--tau"),
    ({"q_lr": -1.0}, "--q-lr"), ({"policy_lr": float("inf")}, "--policy-lr"),
    ({"alpha": -0.1}, "--alpha"), ({"seed": -1}, "--seed"), ({"threads": -1}, "--threads"),
    ({"threads": 10_000}, "CPU cores"), ({"learning_starts": -5}, "--learning-starts"),
    ({"noise_std": float("nan")}, "--noise-std"), ({"buffer_size": 10**12}, "GiB"),
    ({"hidden": 10**6}, "GiB"),
])
def test_bad_arguments_are_refused_before_anything_is_written(tmp_path, change, message):
    with pytest.raises(rf.UsageError, match=message):
        sac_expert.main(golden_args(tmp_path / "run", **change))
    assert not (tmp_path / "run").exists()


def test_output_dir_that_is_a_file_is_refused(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    for run in (f, f / "run"):
        with pytest.raises(rf.UsageError, match="file"):
            sac_expert.main(golden_args(run))
    assert f.read_text() == "x"


def test_cli_error_is_one_line_exit_2(tmp_path):
    p = subprocess.run(
        [sys.executable, "sac_expert.py", "--gamma", "nan", "--run-dir", str(tmp_path / "r")],
                       cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.startswith("error: --gamma") and p.stderr.count("\n") == 1


if __name__ == "__main__":  # rewrite the golden file (only when the numbers are meant to change)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        sac_expert.main(golden_args(Path(d) / "run"))
        GOLDEN.write_text(json.dumps(summary(Path(d) / "run"), indent=1))


def test_failed_compilation_warns_once_and_runs_eagerly(monkeypatch, capsys):
    def broken_compile(fn, **kw):
        def raise_(*args):
            raise RuntimeError("no C++ compiler")
        return raise_

    monkeypatch.setattr(torch, "compile", broken_compile)
    double = gradient_steps.MaybeCompiled(lambda x: 2 * x, enabled=True)
    assert double(3) == 6 and double(4) == 8
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "running eagerly" in err
