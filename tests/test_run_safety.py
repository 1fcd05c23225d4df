"""Mistakes and faults around a run: non-finite numbers refused in one line, Ctrl-C answered in
one line with how to continue, a second process kept out of a run folder, the host recorded."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import runfiles as rf  # noqa: E402


@dataclasses.dataclass
class A:
    lr: float = 1.0
    share: float = 0.5


@pytest.mark.parametrize("value", [float("nan"), float("inf"), 0.0, -1.0])
def test_check_positive_refuses_non_finite_and_non_positive(value):
    with pytest.raises(rf.UsageError, match="--lr must be a finite number > 0"):
        rf.check_positive(A(lr=value), ["lr"])


@pytest.mark.parametrize("value", [float("nan"), float("inf"), 1.5, -0.1])
def test_check_range_refuses_outside_and_non_finite(value):
    with pytest.raises(rf.UsageError, match=r"--share must be a finite number in \[0.0, 1.0\]"):
        rf.check_range(A(share=value), "share", 0.0, 1.0)


def test_check_range_accepts_its_bounds():
    rf.check_range(A(share=0.0), "share", 0.0, 1.0)
    rf.check_range(A(share=1.0), "share", 0.0, 1.0)
    rf.check_positive(A(lr=1e-12), ["lr"])


def test_ctrl_c_is_one_line_and_exit_130(capsys):
    def main(args):
        raise KeyboardInterrupt

    assert rf.run_cli(main, A, []) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--resume" in err[0]


def test_a_second_process_cannot_write_a_locked_run_dir(tmp_path):
    rf.lock_run_dir(tmp_path)
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); import runfiles as rf\n"
            f"try:\n    rf.lock_run_dir({str(tmp_path)!r})\nexcept rf.UsageError as e:\n"
            f"    print(e); sys.exit(2)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 2 and "another process is writing" in out.stdout


def test_an_unlocked_run_dir_can_be_locked_by_another_process(tmp_path):
    """Planted contrast for the test above: without a holder the lock is granted."""
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); import runfiles as rf\n"
            f"rf.lock_run_dir({str(tmp_path)!r})\n")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_run_info_names_the_host():
    import socket

    assert rf.run_info(None)["host"] == socket.gethostname()


def test_meirl_mujoco_refuses_a_nan_gradient_penalty_in_one_line():
    out = subprocess.run([sys.executable, str(ROOT / "meirl_mujoco.py"), "--env-id",
                          "InvertedPendulum-v4", "--grad-penalty", "nan"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "--grad-penalty" in out.stderr


def test_ship_refuses_to_replace_an_expert_of_another_noise_mode(tmp_path, monkeypatch):
    """A shipped action-noise expert is not replaced by a state-noise one: one line, exit 2 via
    UsageError, and experts/ keeps its bytes (the file name does not say the noise mode)."""
    import json

    import numpy as np

    import mujoco_demos as md
    import sac_expert as se

    experts = tmp_path / "experts"
    experts.mkdir()
    monkeypatch.setattr(md, "EXPERT_DIR", experts)
    monkeypatch.setattr(md, "MANIFEST", experts / "manifest.json")
    actor = md.Actor(4, 1, -np.ones(1, np.float32), np.ones(1, np.float32), 8)
    name = md.expert_filename("InvertedPendulum-v4", 0.5)
    md.save_actor(actor, experts / name, {"noise_mode": "action"})
    md.update_manifest(name, {"noise_mode": "action"})
    run = tmp_path / "run"
    run.mkdir()
    md.save_actor(actor, run / "best_actor.pt", {"step": 1})
    before = {p.name: p.read_bytes() for p in experts.iterdir()}
    args = se.Args(env_id="InvertedPendulum-v4", noise_std=0.5, noise_mode="state", ship=True)
    with pytest.raises(rf.UsageError, match="--noise-mode action expert"):
        se.ship(args, run, 1)
    assert {p.name: p.read_bytes() for p in experts.iterdir()} == before
    assert json.loads((experts / "manifest.json").read_text())[name]["noise_mode"] == "action"


def test_a_full_disk_is_one_line_with_how_to_continue(capsys):
    import errno

    def main(args):
        raise OSError(errno.ENOSPC, "No space left on device", "checkpoint.pt")

    assert rf.run_cli(main, A, []) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "disk is full" in err[0] and "--resume" in err[0]


def test_other_os_errors_are_not_called_a_full_disk():
    """Planted contrast: a permission error still raises."""
    def main(args):
        raise PermissionError(13, "denied")

    with pytest.raises(PermissionError):
        rf.run_cli(main, A, [])


def test_sac_expert_refuses_a_folder_that_holds_another_runs_files(tmp_path):
    import sac_expert as se

    run = tmp_path / "run"
    run.mkdir()
    (run / "args.json").write_text("{}\n")
    (run / "progress.csv").write_text("step\n")
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    with pytest.raises(rf.UsageError, match="already holds another run"):
        se.main(se.Args(env_id="InvertedPendulum-v4", run_dir=str(run)))
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


def planted_demo(tmp_path, **change):
    import numpy as np

    src = ROOT / "tests" / "golden" / "InvertedPendulum-v4_random_demo.npz"
    with np.load(src, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    data.update(change)
    path = tmp_path / "lie.npz"
    np.savez(path, **data)
    return path


@pytest.mark.parametrize("lie, match", [
    ("nan_return", "episode_returns must be one finite number"),
    ("bad_starts", "episode_starts must rise from 0"),
    ("meta_list", "meta record is a list"),
])
def test_demonstrations_that_lie_are_refused_in_one_line(tmp_path, lie, match):
    import numpy as np

    import mujoco_demos as md

    with np.load(ROOT / "tests" / "golden" / "InvertedPendulum-v4_random_demo.npz") as f:
        returns, starts = f["episode_returns"].copy(), f["episode_starts"].copy()
    change = {"nan_return": {"episode_returns": np.where(np.arange(len(returns)) == 0, np.nan,
                                                         returns)},
              "bad_starts": {"episode_starts": starts[::-1].copy()},
              "meta_list": {"meta": np.array("[1, 2]")}}[lie]
    with pytest.raises(md.DemoError, match=match):
        md.load_demos(planted_demo(tmp_path, **change))


def test_the_honest_demonstrations_load():
    """Planted contrast for the lies above: the unchanged file loads."""
    import mujoco_demos as md

    md.load_demos(ROOT / "tests" / "golden" / "InvertedPendulum-v4_random_demo.npz")


def test_durations_read_as_hours_and_minutes():
    assert [rf.hours_minutes(s) for s in (0, 59, 61 * 60, 3 * 3600 + 5 * 60)] == \
        ["0:00", "0:01", "1:01", "3:05"]


def test_the_done_line_names_best_with_its_n_final_and_where():
    line = rf.done_line({"best_return": 12.0, "final_return": 9.5, "run_dir": "runs/x"}, 60, 50,
                        3 * 3600)
    assert line == ("done: best 12.0 (max over 60 evaluations), final 9.5 on 50 fresh episodes, "
                    "3:00 of wall-clock; results in runs/x")


# ---- a resume on other demonstrations ----
def engine_argv(run, demo, **kw) -> list[str]:
    """A tiny engine run's command line (the sizes of tests/test_meirl_mujoco_golden.py)."""
    flags = dict(env_id="InvertedPendulum-v4", num_expert_trajs=2, total_timesteps=40,
                 starting_step=20, batch_size=16, model_batch_size=16, model_hidden=16,
                 ensemble_size=3, num_elites=2, policy_hidden=16, critic_hidden=16,
                 disc_hidden=16, rollout_batch_size=4, elite_every=10, eval_every=20,
                 eval_episodes=1, checkpoint_every=20, final_eval_episodes=0, run_dir=run)
    if demo is not None:
        flags["demo_path"] = demo
    argv = []
    for k, v in (flags | kw).items():
        argv += [f"--{k.replace('_', '-')}", str(v)] if v is not True else [f"--{k}"]
    return argv


def folder_bytes(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def shifted_demo(path: Path) -> None:
    """Rewrite the demonstration file at path with its first observation moved, meta kept."""
    import numpy as np

    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    data["observations"][0] += 1e-3
    with open(path, "wb") as f:
        np.savez(f, **data)


def resume_on_changed_demos_is_refused(run: Path, argv: list[str], demo: Path, capsys) -> None:
    import variants.mujoco_variants as vm

    assert rf.run_cli(vm.main, vm.Args, argv) == 0
    before, original = folder_bytes(run), demo.read_bytes()
    shifted_demo(demo)
    capsys.readouterr()
    assert rf.run_cli(vm.main, vm.Args, argv + ["--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "demonstrations other than" in err, err
    assert folder_bytes(run) == before
    demo.write_bytes(original)  # planted contrast: the same demonstrations resume
    assert rf.run_cli(vm.main, vm.Args, argv + ["--total-timesteps", "60", "--resume"]) == 0
    assert folder_bytes(run)["checkpoint.pt"] != before["checkpoint.pt"]


def test_resume_on_a_changed_demo_path_is_refused_and_changes_nothing(tmp_path, capsys):
    demo = tmp_path / "demo.npz"
    demo.write_bytes((ROOT / "tests" / "golden" / "InvertedPendulum-v4_random_demo.npz")
                     .read_bytes())
    run = tmp_path / "run"
    resume_on_changed_demos_is_refused(run, engine_argv(run, demo), demo, capsys)


def test_resume_on_a_changed_default_demo_file_is_refused(tmp_path, capsys, monkeypatch):
    """The demonstrations cached under demos/ (no --demo-path), changed while their record still
    matches the shipped expert, are refused as well."""
    import mujoco_demos as md

    monkeypatch.setattr(md, "DEMO_DIR", tmp_path / "demos")
    run = tmp_path / "run"
    argv = engine_argv(run, None)
    cached = md.demo_path("InvertedPendulum-v4", 0.5, 2, 0)
    md.collect_demos("InvertedPendulum-v4", 0.5, 2, 0, out=cached, progress=False)
    resume_on_changed_demos_is_refused(run, argv, cached, capsys)


# ---- TensorBoard after a fallback to the previous checkpoint ----
def tb_steps(run: Path) -> dict:
    """{tag: [steps]} of the scalars TensorBoard shows for run/tb (purges applied)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [e.step for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_tensorboard_holds_no_event_past_a_fallback_resume(tmp_path, monkeypatch):
    """The checkpoint at step 100 is damaged, the run resumes from step 80 and stops at step 90:
    TensorBoard keeps nothing past step 90 (the first run's step-100 events are purged), and the
    finished resume writes each step once."""
    import meirl_mujoco as mm
    import variants.mujoco_variants as vm

    run = tmp_path / "run"
    argv = engine_argv(run, ROOT / "tests" / "golden" / "InvertedPendulum-v4_random_demo.npz",
                       total_timesteps=100)
    assert rf.run_cli(vm.main, vm.Args, argv) == 0
    full = tb_steps(run)
    assert max(max(s) for s in full.values()) == 100  # planted contrast: the events to purge
    ck = run / "checkpoint.pt"
    ck.write_bytes(ck.read_bytes()[: ck.stat().st_size // 2])
    calls, interact = [], mm.interact

    def stop_at_90(*a, **kw):
        calls.append(1)
        if len(calls) > 10:
            raise KeyboardInterrupt
        return interact(*a, **kw)

    monkeypatch.setattr(mm, "interact", stop_at_90)
    assert rf.run_cli(vm.main, vm.Args, argv + ["--resume"]) == 130  # Ctrl-C at step 90
    assert max(max(s, default=0) for s in tb_steps(run).values()) <= 90
    monkeypatch.setattr(mm, "interact", interact)
    assert rf.run_cli(vm.main, vm.Args, argv + ["--resume"]) == 0
    assert tb_steps(run) == full
