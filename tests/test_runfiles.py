"""runfiles: digest-checked checkpoints with a kept previous one, log truncation, pre-run checks."""

import os
from pathlib import Path

import pytest
import torch

import runfiles as rf


def test_atomic_save_keeps_previous_and_digests(tmp_path):
    p = tmp_path / "checkpoint.pt"
    rf.atomic_save({"step": 1}, p)
    rf.atomic_save({"step": 2}, p)
    prev = tmp_path / "checkpoint.prev.pt"
    assert torch.load(prev)["step"] == 1 and torch.load(p)["step"] == 2
    assert rf.digest_path(p).read_text().split()[0] == rf.sha256_file(p)
    assert rf.digest_path(prev).read_text().split()[0] == rf.sha256_file(prev)
    assert rf.load_checkpoint(p)["step"] == 2
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.parametrize("damage", ["bitflip", "truncate", "delete"])
def test_damaged_checkpoint_falls_back_with_one_line(tmp_path, capsys, damage):
    p = tmp_path / "checkpoint.pt"
    rf.atomic_save({"w": torch.arange(5000.0)}, p)
    rf.atomic_save({"w": torch.arange(5000.0) + 1}, p)
    raw = bytearray(p.read_bytes())
    if damage == "bitflip":
        raw[len(raw) // 2] ^= 0x10
        p.write_bytes(bytes(raw))
    elif damage == "truncate":
        p.write_bytes(bytes(raw[: len(raw) // 3]))
    else:
        p.unlink()
    got = rf.load_checkpoint(p)
    assert torch.equal(got["w"], torch.arange(5000.0))
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "previous checkpoint" in err


def test_no_usable_checkpoint_is_a_usage_error(tmp_path):
    p = tmp_path / "checkpoint.pt"
    rf.atomic_save({"a": 1}, p)
    p.write_bytes(b"garbage")
    with pytest.raises(rf.UsageError, match="no usable checkpoint"):
        rf.load_checkpoint(p)


def test_a_checkpoint_without_a_digest_is_not_loaded(tmp_path):
    p = tmp_path / "checkpoint.pt"
    rf.atomic_save({"a": 1}, p)
    assert rf.load_checkpoint(p) == {"a": 1}  # planted contrast: with its digest it loads
    rf.digest_path(p).unlink()
    with pytest.raises(rf.UsageError, match="checkpoint.pt has no sha256 digest beside it"):
        rf.load_checkpoint(p)


def test_every_kill_point_inside_the_write_leaves_a_loadable_checkpoint(tmp_path, monkeypatch):
    """Stop the save after each rename in turn: the loader always finds the old or the new state."""
    real_replace = os.replace
    for stop_after in range(4):
        d = tmp_path / str(stop_after)
        p = d / "checkpoint.pt"
        rf.atomic_save({"v": 0}, p)
        rf.atomic_save({"v": 1}, p)
        calls = []

        def replace(src, dst):
            if len(calls) == stop_after:
                raise KeyboardInterrupt  # the process dies here
            calls.append(dst)
            real_replace(src, dst)

        monkeypatch.setattr(rf.os, "replace", replace)
        with pytest.raises(KeyboardInterrupt):
            rf.atomic_save({"v": 2}, p)
        monkeypatch.setattr(rf.os, "replace", real_replace)
        assert rf.load_checkpoint(p)["v"] in (1, 2)


def test_remove_stale_tmp(tmp_path):
    (tmp_path / "checkpoint.pt.abc.tmp").write_text("x")
    (tmp_path / "keep.csv").write_text("x")
    assert [p.name for p in rf.remove_stale_tmp(tmp_path)] == ["checkpoint.pt.abc.tmp"]
    assert [p.name for p in tmp_path.iterdir()] == ["keep.csv"]


def test_truncate_csv_drops_later_and_partial_rows(tmp_path):
    p = tmp_path / "progress.csv"
    p.write_text("step,kind,x\n10,train,1\n20,eval,2\n30,train,3\n40,tr")
    rf.truncate_csv(p, 20)
    assert p.read_text().splitlines() == ["step,kind,x", "10,train,1", "20,eval,2"]


def test_check_writable_dir(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(rf.UsageError, match="is a file"):
        rf.check_writable_dir(f)
    with pytest.raises(rf.UsageError, match="which is a file"):
        rf.check_writable_dir(f / "sub" / "run")
    assert rf.check_writable_dir(tmp_path / "new" / "run") == tmp_path / "new" / "run"
    assert not (tmp_path / "new").exists()  # nothing created


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only dirs")
def test_check_writable_dir_read_only(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(rf.UsageError, match="not writable"):
            rf.check_writable_dir(ro / "run")
    finally:
        ro.chmod(0o700)


def test_check_resume_args():
    stored = {"seed": 1, "total_timesteps": 100, "hidden": 256, "threads": 1}
    assert rf.check_resume_args(stored, dict(stored), ignore=("threads",)) == ([], None)
    changed, note = rf.check_resume_args(stored, {**stored, "hidden": 64, "seed": 2, "threads": 4},
                                         ignore=("threads",))
    assert changed == ["hidden", "seed"] and note is None
    changed, note = rf.check_resume_args(stored, {**stored, "total_timesteps": 500})
    assert changed == [] and "--total-timesteps 100 -> 500" in note
    assert rf.check_resume_args(stored, {**stored, "total_timesteps": 50})[0] == ["total_timesteps"]
    # a field the record lacks is compared with its default
    assert rf.check_resume_args(stored, {**stored, "compile": False},
                                defaults={"compile": False}) == ([], None)
    assert rf.check_resume_args(stored, {**stored, "compile": True},
                                defaults={"compile": False})[0] == ["compile"]


def test_every_command_line_reports_a_parse_error_in_one_line(tmp_path):
    """tyro's boxed parse errors become one line on stderr and exit code 2, on every command
    line."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    cases = [["meirl_mujoco.py", "--seed", "abc"], ["variants/mujoco_variants.py", "--tau", "x"],
             ["meirl_atari.py", "--game", "Pong"],
             ["sac_expert.py", "--gamma", "x"], ["atari_expert.py", "--game", "Pong"],
             ["mujoco_demos.py", "collect", "--num-trajs", "x"],
             ["-m", "tabular.verify", "--seed", "q"],
             ["-m", "tabular.experiments", "--no-such-flag"]]
    for argv in cases:
        r = subprocess.run([sys.executable, *argv], capture_output=True, text=True, cwd=root,
                           timeout=120)
        err = [ln for ln in r.stderr.splitlines() if ln.strip() and "Warning" not in ln
               and "warn(" not in ln]
        assert r.returncode == 2, (argv, r.stderr)
        assert len(err) == 1 and err[0].startswith("error: "), (argv, r.stderr)


def test_timer_counts_steps_per_second_overall_and_in_the_learning_phase():
    timer = rf.Timer(start_step=100)
    assert timer.train_sps() != timer.train_sps()  # nan: no learning step timed yet
    timer.total, timer.train, timer.train_steps = 4.0, 1.0, 50
    assert timer.sps(500) == 100.0 and timer.train_sps() == 50.0
    assert timer.summary(500) == {"steps": 400, "sps": 100.0, "train_steps": 50, "train_sps": 50.0}


def test_a_resumed_eval_log_purges_later_events_on_disk_at_once(tmp_path):
    """The purge of events past the checkpoint's step is on disk as the log opens, so a resumed
    run killed before its next write still shows none of them; each evaluation is on disk as it is
    written."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_run_safety import tb_steps

    import dataclasses

    args = dataclasses.make_dataclass("Args", [("seed", int, 0)])()
    first = rf.EvalLog(tmp_path, ["step", "x"], 0, False, args)
    for step in (20, 40, 60):
        first.write({"step": step, "x": 1.0})
    first.close()
    assert tb_steps(tmp_path)["eval/x"] == [20, 40, 60]
    resumed = rf.EvalLog(tmp_path, ["step", "x"], 20, True, args)  # not closed: the process dies
    assert tb_steps(tmp_path)["eval/x"] == [20]
    resumed.write({"step": 40, "x": 2.0})
    assert tb_steps(tmp_path)["eval/x"] == [20, 40]
    resumed.close()
