"""scripts/reproduce.py: rows to commands, --dry-run, the statistics against hand values, run
states, the report from logs, and a two-run sweep on a local Ray instance that reruns
idempotently."""

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import reproduce as rp  # noqa: E402

PY, IPY = "py", "ipy"
DAC = rp.DAC_AS_FLAGS


@pytest.fixture(autouse=True)
def _runs_under_the_drivers_out_root(monkeypatch):
    monkeypatch.delenv(rp.cr.NODE_ROOT_ENV, raising=False)


def runs_for(table, tmp_path, scale=0.3, seeds=(0,), **select):
    rows = rp.select_rows(rp.read_paper_rows(table), select.get("envs"), select.get("methods"),
                          select.get("n"))
    return rp.expand(rows, seeds, scale, tmp_path, PY, IPY, DAC)


def tail(run, tmp_path):
    """argv after the interpreter and script, with the output root shortened to OUT."""
    return [a.replace(str(tmp_path), "OUT") for a in run.argv[2:]]


# ---- rows to commands --------------------------------------------------------------------------
def test_stochastic_hopper_rows_become_the_right_commands(tmp_path):
    runs = runs_for("stochastic_main", tmp_path, envs=["Hopper-v4"], n=[10])
    by = {r.row.method: r for r in runs}
    assert sorted(by) == ["AIRL", "DAC", "GAIL", "Ours"]
    common = ["--env-id", "Hopper-v4", "--noise-std", "0.5", "--seed", "0", "--num-expert-trajs",
              "10"]
    # relative: the trainers run in the repository
    assert by["Ours"].argv[:2] == (PY, "variants/mujoco_variants.py")
    assert tail(by["Ours"], tmp_path) == [*common, "--total-timesteps", "300000",
                                         "--run-dir", "OUT/std0.5/Hopper-v4/n10/Ours/seed0"]
    assert tail(by["DAC"], tmp_path) == [*common, "--total-timesteps", "300000", "--reward-shaping",
                                         "none",
                                        "--no-model-rollouts", "--model-action-ratio", "0",
                                        "--run-dir", "OUT/std0.5/Hopper-v4/n10/DAC/seed0"]
    # GAIL and AIRL: the imitation venv's python, the paper's 10M steps scaled
    assert by["GAIL"].argv[:2] == (IPY, "scripts/imitation_baselines.py")
    assert tail(by["AIRL"], tmp_path) == ["--algo", "airl", *common, "--total-timesteps", "3000000",
                                         "--run-dir", "OUT/std0.5/Hopper-v4/n10/AIRL/seed0"]
    assert all(r.demo is None for r in runs)


def test_paths_inside_the_repository_are_passed_relative_to_it(tmp_path):
    """What a trainer is given it records in args.json and run_info.json: no machine paths for runs
    under the repository; an output root elsewhere stays absolute (the trainers' working directory
    is the repository)."""
    rows = rp.select_rows(rp.read_paper_rows("ablation_noise_std"), None, ["Ours"], None)
    inside = [r for r in rp.expand(rows, (0,), 0.1, ROOT / "runs" / "x", PY, IPY, DAC) if r.demo]
    assert inside, "the noise ablation has rows whose demonstrations are recorded first"
    a, demo_cmd = inside[0].argv, inside[0].demo[0]
    assert a[a.index("--run-dir") + 1] == str(Path(inside[0].run_dir).relative_to(ROOT))
    assert a[a.index("--run-dir")
             + 1].startswith("runs/x/") and Path(inside[0].run_dir).is_absolute()
    assert a[a.index("--demo-path") + 1] == demo_cmd[demo_cmd.index("--out") + 1]
    assert not any(str(ROOT) in x for x in (*a[1:], *demo_cmd[1:]))
    outside = rp.expand(rows, (0,), 0.1, tmp_path, PY, IPY, DAC)[0].argv
    assert outside[outside.index("--run-dir") + 1].startswith(str(tmp_path))


def test_policy_ablation_and_deterministic_table(tmp_path):
    pol = {r.row.method: r for r in runs_for("ablation_policy", tmp_path, scale=1.0)}
    assert sorted(pol) == ["DAC", "Ours", "mbirl_sac"]
    assert ("--no-model-rollouts" in pol["mbirl_sac"].argv
            and "--reward-shaping" not in pol["mbirl_sac"].argv)
    a = pol["Ours"].argv
    assert a[a.index("--num-expert-trajs") + 1] == "1000"
    assert pol["Ours"].steps == 1_000_000
    det = runs_for("deterministic_main", tmp_path, envs=["Walker2d-v4"], methods=["Ours"])
    assert len(det) == 1 and det[0].argv[det[0].argv.index("--noise-std") + 1] == "0"
    assert det[0].run_dir.endswith("std0/Walker2d-v4/n1000/Ours/seed0")


def test_capacity_ablation_varies_the_model_width_on_sac_without_rollouts(tmp_path):
    runs = runs_for("ablation_capacity", tmp_path, scale=0.1, seeds=(0, 5))
    assert len(runs) == 12
    h8 = next(r for r in runs if r.row.model_hidden == 8 and r.seed == 5)
    assert tail(h8, tmp_path) == ["--env-id", "HalfCheetah-v4", "--noise-std", "0.5", "--seed", "5",
                                  "--num-expert-trajs", "10", "--total-timesteps", "100000",
                                  "--no-model-rollouts", "--model-hidden", "8",
                                  "--run-dir", "OUT/std0.5/HalfCheetah-v4/n10/mbirl_sac__h8/seed5"]
    # width 256 is the default model: the same run as mbirl_sac, so the same folder
    h256 = next(r for r in runs if r.row.model_hidden == 256 and r.seed == 0)
    assert h256.run_dir.endswith("std0.5/HalfCheetah-v4/n10/mbirl_sac/seed0")


def test_noise_ablation_records_demos_under_the_stronger_noise(tmp_path):
    runs = {r.row.noise_std: r for r in runs_for("ablation_noise_std", tmp_path, scale=1.0)}
    assert sorted(runs) == [0.5, 0.55, 0.6, 0.65, 0.7]
    # the shipped std-0.5 expert's demos
    assert runs[0.5].demo is None and "--demo-path" not in runs[0.5].argv
    cmd, out = runs[0.6].demo
    assert [a.replace(str(tmp_path), "OUT") for a in cmd[1:]] == [
        "mujoco_demos.py", "collect", "--env-id", "InvertedPendulum-v4", "--noise-std", "0.6",
        "--num-trajs", "100", "--seed", "0", "--expert", "experts/InvertedPendulum-v4__std0.5.pt",
        "--out", "OUT/demos/InvertedPendulum-v4__std0.6__n100.npz"]
    a = runs[0.6].argv
    assert a[a.index("--demo-path") + 1] == out and a[a.index("--noise-std") + 1] == "0.6"


def test_shared_runs_appear_once_and_atari_counts_agent_steps(tmp_path):
    main = runs_for("stochastic_main", tmp_path, envs=["InvertedPendulum-v4"], methods=["Ours"],
                    n=[100])
    noise = runs_for("ablation_noise_std", tmp_path)
    # std 0.5, 100 demos: one run serves both tables
    assert main[0].run_dir in {r.run_dir for r in noise}
    atari = {r.row.method: r
             for r in runs_for("atari", tmp_path, envs=["SpaceInvaders"], seeds=(1,))}
    assert tail(atari["Ours"], tmp_path) == ["--game", "SpaceInvaders", "--method", "meirl",
                                             "--preset", "small",
                                            "--seed", "1", "--num-expert-trajs", "10",
                                             "--total-timesteps", "30000",
                                            "--run-dir",
                                             "OUT/atari/SpaceInvaders-v5/n10/Ours/seed1"]
    assert atari["CNN-AIRL"].argv[atari["CNN-AIRL"].argv.index("--method") + 1] == "cnn-airl"


def test_extra_flags_go_to_their_own_trainer_only(tmp_path):
    rows = rp.select_rows(rp.read_paper_rows("stochastic_main"), ["InvertedPendulum-v4"], ["Ours"],
                          [10])
    rows += rp.select_rows(rp.read_paper_rows("atari"), ["SpaceInvaders"], ["Ours"], None)
    mujoco, atari = rp.expand(rows, (1,), 0.3, tmp_path, PY, IPY, DAC,
                              run_args=("--max-synthetic-ratio", "0.25"),
                              atari_args=("--cnn-multiplier", "16"))
    assert mujoco.argv[-2:] == ("--max-synthetic-ratio",
                                "0.25") and "--cnn-multiplier" not in mujoco.argv
    assert atari.argv[-2:] == ("--cnn-multiplier",
                               "16") and "--max-synthetic-ratio" not in atari.argv


def test_every_trainer_command_parses_under_its_trainers_own_arguments(tmp_path):
    """The commands reproduce.py writes must be accepted by the MuJoCo and Atari engines' parsers
    (a renamed trainer flag left in reproduce.py fails here, not an hour into a sweep)."""
    sys.path.insert(0, str(ROOT))
    import meirl_atari
    import variants.atari_variants as va
    import variants.mujoco_variants as vm
    from runfiles import UsageError, parse_cli

    trainers = {"mujoco_variants.py": vm.Args, "atari_variants.py": va.Args}
    runs = runs_for("stochastic_main", tmp_path, envs=["Hopper-v4"], methods=["Ours", "DAC"],
                    n=[10])
    runs += runs_for("atari", tmp_path, envs=["SpaceInvaders"], seeds=(1,))
    checked = 0
    for run in runs:
        script = Path(run.argv[1]).name
        if script in trainers:
            parse_cli(trainers[script], list(run.argv[2:]))
            checked += 1
    assert checked >= 3
    # the planted failure: a flag the trainer lacks
    with pytest.raises(UsageError, match="--num-demos"):
        parse_cli(meirl_atari.Args, ["--game", "SpaceInvaders", "--num-demos", "10"])


def test_select_rows_rejects_what_the_table_lacks():
    rows = rp.read_paper_rows("ablation_policy")
    with pytest.raises(rp.UsageError, match="env Walker2d-v4 not in table ablation_policy"):
        rp.select_rows(rows, ["Walker2d-v4"], None, None)
    with pytest.raises(rp.UsageError, match="method GAIL"):
        rp.select_rows(rows, None, ["GAIL"], None)


# ---- command line ------------------------------------------------------------------------------
def cli(*args, timeout=120, env=None):
    """The command as a user runs it; past the timeout it gets SIGTERM, so Ray shuts down before the
    test fails."""
    p = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "reproduce.py"), *args],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                         env=env)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.terminate()
        out, err = p.communicate(timeout=60)
        pytest.fail(f"reproduce.py {' '.join(args)} ran past {timeout} s:\n{out}{err}")
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


@pytest.mark.parametrize("args,msg", [
    (["--table", "nope"], "invalid choice"),
    (["--table", "ablation_policy", "--budget-scale", "-1", "--dry-run"], "--budget-scale must be"),
    (["--table", "ablation_policy", "--envs", "Ant-v4", "--dry-run"], "env Ant-v4 not in table"),
    (["--table", "ablation_policy", "--seeds", "0", "0", "--dry-run"], "duplicates"),
    (["--table", "ablation_policy", "--seeds", "-1", "--dry-run"], "--seeds must be in [0, 2^31)"),
    (["--table", "ablation_policy", "--seeds", "-1"], "--seeds must be in [0, 2^31)"),
    (["--table", "ablation_policy", "--progress-every", "0"], "--progress-every must be"),
    (["--table", "stochastic_main", "--methods", "GAIL", "--imitation-python", "/no/python"],
     "imitation venv"),
])
def test_user_mistakes_get_one_line_and_exit_2(tmp_path, args, msg):
    r = cli(*args, "--out-root", str(tmp_path / "out"))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and msg in r.stderr and r.stdout == ""
    assert not (tmp_path / "out").exists()


def test_dry_run_lists_runs_with_cpu_hours_and_writes_nothing(tmp_path):
    r = cli("--table", "stochastic_main", "--envs", "Hopper-v4", "--methods", "Ours", "GAIL",
            "--num-expert-trajs", "10", "--seeds", "0", "5", "--budget-scale", "0.3", "--dry-run",
            "--out-root", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    ours = [ln for ln in lines if "/Ours/seed" in ln]
    assert len(ours) == 2 and all(
        ln.split()[:3] == ["fresh", f"{300_000 / 44 / 3600:.2f}", "300000"] for ln in ours)
    gail = [ln for ln in lines if "/GAIL/seed" in ln]
    assert len(gail) == 2 and gail[0].split()[1] == f"{3_000_000 / 1250 / 3600:.2f}"
    total = 2 * 300_000 / 44 / 3600 + 2 * 3_000_000 / 1250 / 3600
    assert lines[-1].startswith(f"4 runs, {total:.1f} CPU-hours left")
    assert not (tmp_path / "out").exists()


# ---- statistics --------------------------------------------------------------------------------
def test_iqm_is_the_mean_of_the_middle_half():
    assert rp.iqm([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)  # mean of 3 4 5 6
    assert rp.iqm([100, 1, 3, 2]) == pytest.approx(2.5)  # the outlier and the minimum are cut
    assert rp.iqm([1, 2, 9]) == pytest.approx(4.0)  # three runs: 25% of 3 rounds down to none cut


def test_bootstrap_ci_brackets_the_iqm_and_shrinks_with_more_runs():
    x = np.arange(1.0, 11.0)
    lo, hi = rp.stratified_ci([x])
    assert 1 <= lo < rp.iqm(x) < hi <= 10
    lo2, hi2 = rp.stratified_ci([np.tile(x, 10)])
    assert hi2 - lo2 < (hi - lo) / 2
    assert rp.stratified_ci([[7.0, 7.0, 7.0]]) == (7.0, 7.0)
    assert all(math.isnan(v) for v in rp.stratified_ci([[3.0]]))


def test_bootstrap_is_stratified_by_task():
    # each task's runs agree, so resampling within tasks never changes the IQM; pooled resampling
    # would
    lo, hi = rp.stratified_ci([[0.0] * 4, [10.0] * 4])
    assert (lo, hi) == pytest.approx((5.0, 5.0))


@pytest.mark.parametrize("paper,ours,x,verdict", [
    ((2408, 1000), (2000, 1900, 2100), (900, 800, 1000), "yes (ME-IRL higher, CIs apart)"),
    ((2408, 1000), (2000, 1000, 2500), (900, 800, 1100),
     "same direction, CIs overlap (ME-IRL higher in the paper)"),
    ((2408, 1000), (800, 700, 900), (900, 800, 1000),
     "reversed, CIs overlap (paper: ME-IRL higher)"),
    ((2408, 1000), (800, 700, 850), (900, 860, 1000), "no (paper: ME-IRL higher; CIs apart)"),
    ((6509, 10102), (6000, 5000, 7000), (9000, 8000, 9500), "yes (ME-IRL lower, CIs apart)"),
    ((1000, 1000), (1000, 1000, 1000), (990, 950, 1000), "yes (tie)"),
    ((1000, 1000), (1000, 1000, 1000), (500, 400, 600), "no (paper: tie; CIs apart)"),
    ((math.nan, 1000), (1000, 1000, 1000), (500, 400, 600), "n/a"),
    # one seed of the baseline: no interval, so neither "CIs overlap" nor "CIs apart" can be said
    ((1000, 1000), (1000, 1000, 1000), (208, math.nan, math.nan),
     "undecided, one seed (paper: tie; ME-IRL higher here)"),
    ((1000, 1000), (1000, 1000, 1000), (1000, math.nan, math.nan), "yes (tie)"),
    ((2408, 1000), (2000, 1900, 2100), (900, math.nan, math.nan),
     "same direction, one seed (ME-IRL higher in the paper)"),
    ((2408, 1000), (800, 700, 900), (900, math.nan, math.nan),
     "reversed, one seed (paper: ME-IRL higher)"),
])
def test_ordering_verdicts(paper, ours, x, verdict):
    assert rp.ordering(*paper, ours, x) == verdict


# ---- run states and one run ----------------------------------------------------------------------
def write_eval(d, steps_returns, key="step"):
    d.mkdir(parents=True, exist_ok=True)
    with open(d / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([key, "return_mean", "return_std", "best_return"])
        w.writerows([s, v, 0, v] for s, v in steps_returns)


def test_plan_tells_done_resume_restart_fresh(tmp_path):
    assert rp.plan(tmp_path / "a", 300) == "fresh"
    write_eval(tmp_path / "a", [(150, 1.0), (300, 2.0)])
    assert rp.plan(tmp_path / "a", 300) == "done"
    assert rp.plan(tmp_path / "a", 600) == "restart"  # logs but no checkpoint
    (tmp_path / "a" / "checkpoint.pt").write_bytes(b"")
    assert rp.plan(tmp_path / "a", 600) == "resume"
    write_eval(tmp_path / "b", [(25000, 1.0)], key="global_step")  # meirl_atari's column
    assert rp.plan(tmp_path / "b", 25000) == "done"


FAKE_TRAINER = """import sys, pathlib
d = pathlib.Path(sys.argv[sys.argv.index('--run-dir') + 1]); d.mkdir(parents=True, exist_ok=True)
print('argv', ' '.join(sys.argv[1:]))
if '--fail' in sys.argv:
    print('error: the planted failure'); sys.exit(3)
(d / 'checkpoint.pt').write_bytes(b'weights'); (d / 'tb').mkdir(exist_ok=True)
(d / 'tb' / 'events').write_bytes(b'tb'); (d / 'args.json').write_text('{}')
(d / 'eval.csv').write_text('step,return_mean\\n300,1.0\\n')
"""


def fake_run(tmp_path, out, seed=0, *flags):
    """A run of the fake trainer in this script's layout under out."""
    script = tmp_path / "fake_trainer.py"
    script.write_text(FAKE_TRAINER)
    row = rp.read_paper_rows("ablation_policy")[0]
    d = out / row.group / row.label / f"seed{seed}"
    return rp.Run(row, seed, 300, str(d), (sys.executable, str(script), "--run-dir", str(d),
                                           *flags))


def spec(tmp_path, *flags):
    run = fake_run(tmp_path, tmp_path / "out", 0, *flags)
    return rp.task_spec(run, tmp_path / "out", ROOT), Path(run.run_dir), rp.log_path(
        run, tmp_path / "out")


def test_execute_resumes_from_a_checkpoint(tmp_path):
    s, d, log = spec(tmp_path)
    write_eval(d, [(150, 1.0)])
    (d / "checkpoint.pt").write_bytes(b"")
    res = rp.execute(s)
    assert res["status"] == "finished" and "--resume" in log.read_text()
    assert rp.execute(s)["status"] == "done"  # finished: not started again


def test_execute_restarts_a_run_without_checkpoint_and_keeps_its_old_files(tmp_path):
    s, d, log = spec(tmp_path)
    write_eval(d, [(150, 1.0)])
    assert rp.execute(s)["status"] == "finished" and "--resume" not in log.read_text()
    assert (d.with_name("seed0.restarted") / "eval.csv").read_text().startswith("step")


def test_execute_reports_a_failure_with_the_last_log_line(tmp_path):
    res = rp.execute(spec(tmp_path, "--fail")[0])
    assert res == {**res, "status": "failed", "rc": 3, "last_line": "error: the planted failure"}


def test_execute_returns_the_small_files_and_keeps_checkpoints_on_the_node(tmp_path, monkeypatch):
    """A node with its own root ($REPRODUCE_NODE_ROOT): the run trains there, the commands name
    the node's folder, and the result carries every file but the checkpoint."""
    s, d, log = spec(tmp_path)
    node = tmp_path / "node"
    monkeypatch.setenv(rp.cr.NODE_ROOT_ENV, str(node))
    res = rp.execute(s)
    here = node / s["name"]
    assert res["status"] == "finished" and res["node_root"] == str(node) and not d.exists()
    assert sorted(res["files"]) == ["args.json", "eval.csv", "tb/events"]
    assert res["kept"] == ["checkpoint.pt"] and (here / "checkpoint.pt").is_file()
    assert f"--run-dir {here}" in res["log"] and res["host"]
    # the driver writes them under its own out-root
    run = fake_run(tmp_path, tmp_path / "out")
    line = rp.take_result(res, run, tmp_path / "out")
    assert line.startswith(f"finished: {run.name} in 0:00:")
    assert (d / "eval.csv").read_bytes() == (here / "eval.csv").read_bytes()
    assert not (d / "checkpoint.pt").exists() and log.read_text() == res["log"]
    # a node that has the finished run returns it without training it again
    again = rp.execute(s)
    assert again["status"] == "done" and again["files"] == res["files"]
    assert again["log"] == res["log"]  # nothing ran: no command added to the log


def test_execute_says_which_node_cannot_write_its_root(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv(rp.cr.NODE_ROOT_ENV, str(blocker / "runs"))
    res = rp.execute(spec(tmp_path)[0])
    assert res["status"] == "failed" and res["files"] == {}
    assert rp.cr.NODE_ROOT_ENV in res["last_line"] and res["last_line"].startswith("on ")


def test_sweep_goes_on_past_a_failure_and_retries_it_next_time(tmp_path, capsys):
    out_root = tmp_path / "out"
    runs = [fake_run(tmp_path, out_root, 0, "--fail"), fake_run(tmp_path, out_root, 5)]
    assert rp.sweep(runs, out_root, "processes", None, 2, progress_every=5) == 1
    out = capsys.readouterr().out
    assert "finished: " + runs[1].name in out and "failed: " + runs[0].name + " in " in out
    assert f"FAILED {runs[0].name}: error: the planted failure" in out
    # the failed run did no work: half of the estimate is done
    assert "[##########----------]  50% of the estimated work, 2/2 runs ended, 1 failed" in out
    assert rp.sweep(runs, out_root, "processes", None, 2, progress_every=5) == 1
    out = capsys.readouterr().out
    # retried
    assert ("2 runs: 1 finished already (skipped), 1 to run" in out
            and "  fresh   " + runs[0].name in out)


def test_progress_line_has_a_bar_and_an_eta_in_hours_and_minutes():
    line = rp.progress_line(0.25, 3, 36, 1, 3900, 0.25 / 3900)
    assert line == ("[#####---------------]  25% of the estimated work, 3/36 runs ended, 1 failed, "
                    "elapsed 1:05, ETA 3:15")
    assert rp.progress_line(0.0, 0, 2, 0, 10, 0.0).endswith("ETA ?")


def test_progress_counts_the_steps_the_nodes_report(tmp_path):
    runs = [fake_run(tmp_path, tmp_path / "out", s) for s in (0, 5)]
    assert rp.progress(runs) == 0.0
    assert rp.progress(runs, {runs[0].name: 150}) == pytest.approx(0.25)
    write_eval(Path(runs[1].run_dir), [(300, 1.0)])  # the driver's copy, when larger, counts
    assert rp.progress(runs, {runs[1].name: 30}) == pytest.approx(0.5)


def test_the_node_a_run_starts_on_is_recorded_at_once(tmp_path):
    seen, placed = {}, {}
    where = {"node_id": "n1", "host": "h", "node_root": "/r"}
    rp.note_steps({"a/seed0": (150, where), "b/seed0": (0, {**where, "node_id": None})}, seen,
                  placed, tmp_path)
    assert seen == {"a/seed0": 150, "b/seed0": 0}
    # b has no Ray node (a process pool): nothing to go back to
    assert rp.cr.read_placement(tmp_path) == {"a/seed0": where} == placed


def test_ray_task_options_from_the_run(tmp_path):
    hop = runs_for("stochastic_main", tmp_path, scale=1.0, envs=["Hopper-v4"], methods=["Ours"],
                   n=[10])[0]
    opts = rp.task_options(hop, {"node2": 1}, None)
    # Hopper at 1M steps: 1M real and 1M synthetic rows of 105 bytes, twice, and the process
    assert opts == {"num_cpus": 1, "num_gpus": 0, "memory": 2**29 + 2 * 105 * 2_000_000,
                    "max_retries": rp.MAX_RETRIES, "resources": {"node2": 1}}
    assert rp.MAX_RETRIES > 0
    rows = rp.select_rows(rp.read_paper_rows("atari"), ["SpaceInvaders"], ["Ours"], None)
    paper = rp.expand(rows, (1,), 1.0, tmp_path, PY, IPY, DAC, atari_preset="paper")[0]
    small = rp.expand(rows, (1,), 1.0, tmp_path, PY, IPY, DAC)[0]
    assert paper.argv[-2:] == ("--device", "cuda") and paper.gpus == 1
    assert "--device" not in small.argv and small.gpus == 0
    assert paper.memory_bytes == 2**30 + 2 * 4106 * 100_000
    own = rp.expand(rows, (1,), 1.0, tmp_path, PY, IPY, DAC, atari_preset="paper",
                    atari_args=("--device", "cuda:1"))[0]
    assert own.argv.count("--device") == 1 and own.gpus == 1
    cpu = rp.expand(rows, (1,), 1.0, tmp_path, PY, IPY, DAC, atari_preset="paper",
                    atari_args=("--device=cpu",))[0]
    assert cpu.argv[-1] == "--device=cpu" and cpu.gpus == 0


class FakeRay:
    """ray.nodes() of a cluster of two CPU nodes, one with the custom resource node2."""

    @staticmethod
    def nodes():
        return [{"Alive": True, "Resources": {"CPU": 1.0, "memory": 8 * 2**30}},
                {"Alive": True, "Resources": {"CPU": 1.0, "memory": 4 * 2**30, "node2": 1.0}},
                {"Alive": False, "Resources": {"CPU": 8.0, "GPU": 1.0, "memory": 64 * 2**30}}]


def test_runs_no_node_can_hold_stop_before_anything_is_submitted(tmp_path):
    hop = runs_for("stochastic_main", tmp_path, scale=1.0, envs=["Hopper-v4"], methods=["Ours"],
                   n=[10])
    rp.check_cluster(FakeRay, hop, {"node2": 1})  # fits
    with pytest.raises(rp.UsageError, match="asks for 1 of node3 and no node"):
        rp.check_cluster(FakeRay, hop, {"node3": 1})
    rows = rp.select_rows(rp.read_paper_rows("atari"), ["SpaceInvaders"], ["Ours"], None)
    gpu = rp.expand(rows, (1,), 1.0, tmp_path, PY, IPY, DAC, atari_preset="paper")
    # the dead node's GPU does not count
    with pytest.raises(rp.UsageError, match="asks for a GPU"):
        rp.check_cluster(FakeRay, gpu, None)
    small = types.SimpleNamespace(nodes=lambda: [{"Alive": True,
                                                  "Resources": {"CPU": 4.0, "memory": 2**29}}])
    with pytest.raises(rp.UsageError, match=r"asks for 0.9 GiB of memory and no node"):
        rp.check_cluster(small, hop, None)


def test_runtime_env_ships_the_code_without_the_big_folders(tmp_path):
    runs = runs_for("ablation_policy", tmp_path)
    env = rp.runtime_env(runs, ROOT / "runs" / "x")
    assert env["working_dir"] == str(ROOT)
    assert {"/.git", "/results", "/studies", "/experts/atari", "/runs/x"} <= set(env["excludes"])
    atari = runs_for("atari", tmp_path, envs=["SpaceInvaders"])
    assert "/experts/atari" not in rp.runtime_env(atari, tmp_path)["excludes"]


# ---- report ------------------------------------------------------------------------------------
def test_capacity_report_gives_the_model_error_per_width(tmp_path):
    """The error column is the last evaluation's model_error at the budget every seed reached, per
    width."""
    root = tmp_path / "runs"
    widths = {8: "mbirl_sac__h8", 256: "mbirl_sac"}
    errors = {8: {0: [0.9, 0.5, 0.4], 5: [0.8, 0.6, 0.2]},
              256: {0: [0.5, 0.1, 0.05], 5: [0.4, 0.2, 0.07]}}
    for width, label in widths.items():
        for seed, errs in errors[width].items():
            d = root / "std0.5/HalfCheetah-v4/n10" / label / f"seed{seed}"
            d.mkdir(parents=True)
            with open(d / "eval.csv", "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["step", "return_mean", "model_error"])
                w.writerows([1000 * (i + 1), 10.0 * width + i, e] for i, e in enumerate(errs))
    rows = [r for r in rp.read_paper_rows("ablation_capacity") if r.model_hidden in (8, 16, 256)]
    text = rp.report("ablation_capacity", rows, [0, 5], root, tmp_path / "rep")
    err = {ln.split(" | ")[0]: ln for ln in text.splitlines() if ln.startswith("| 8 |")
           or ln.startswith("| 256 |")
           or ln.startswith("| 16 |")}
    assert err["| 8"] == "| 8 | 0 5 | 0.3000 [0.2000, 0.4000] | 82.0 [82.0, 82.0] |"
    assert err["| 256"].startswith("| 256 | 0 5 | 0.0600 [0.0500, 0.0700] | 2562.0")
    assert err["| 16"] == "| 16 | - | missing | missing |"
    assert (tmp_path / "rep" / "ablation_capacity__model_error.png").stat().st_size > 0


def test_report_from_logs_table_csv_and_curves(tmp_path):
    root = tmp_path / "runs"
    ours = {0: [900, 1000, 950], 5: [800, 1000, 990], 10: [1000, 1000, 1000]}
    dac = {0: [100, 200, 150], 5: [120, 180, 160], 10: [90, 210, 100]}
    for seed in (0, 5, 10):
        write_eval(root / "std0.5/InvertedDoublePendulum-v4/n10/Ours" / f"seed{seed}",
                   [(1000 * (i + 1), v) for i, v in enumerate(ours[seed])])
    # DAC in scripts/bench_learning.py's layout, found through its args.json
    for seed in (0, 5, 10):
        d = root / "InvertedDoublePendulum-v4/DAC" / f"seed{seed}"
        write_eval(d, [(1000 * (i + 1), v) for i, v in enumerate(dac[seed])])
        (d / "args.json").write_text(json.dumps({"num_expert_trajs": 10, "noise_std": 0.5}))
    for seed in (0, 5):  # seed 10 records no demonstration return
        (root / "std0.5/InvertedDoublePendulum-v4/n10/Ours" / f"seed{seed}"
         / "run_info.json").write_text(
            json.dumps({"demo_return_mean": 159.54}))
    rows = rp.select_rows(rp.read_paper_rows("stochastic_main"), ["InvertedDoublePendulum-v4"],
                          None, [10])
    text = rp.report("stochastic_main", rows, [0, 5, 10], root, tmp_path / "rep")
    line = {ln.split(" | ")[3]: ln for ln in text.splitlines() if ln.startswith("| stochastic")}
    assert (" | 0 5 10 | 3000 (100000, 0.03x) | 1000.0 [1000.0, 1000.0] | 980.0 ["
            in line["ME-IRL (Ours)"])
    assert ("| 131.3 | 159.5 (2 of 3 runs) | n/a |" in line["ME-IRL (Ours)"]
            and "| 131.3 | - |" in line["DAC"])
    best_dac = np.mean([200, 180, 210])
    assert (f"| {best_dac:.1f} [" in line["DAC"]
            and ("| no verdict: 0.03x of the paper's budget, 1x needed; 3 seeds, 5 needed |"
                 in line["DAC"]))
    assert "missing" in line["GAIL"]
    rows_csv = list(csv.DictReader(open(tmp_path / "rep" / "stochastic_main.csv")))
    assert [r["method"] for r in rows_csv] == ["DAC", "Ours"]
    assert float(rows_csv[1]["final_iqm"]) == pytest.approx(980.0)
    assert (tmp_path / "rep"
            / "stochastic_main__stochastic__InvertedDoublePendulum-v4__n10.png").stat().st_size > 0


def write_cell(root, method, seeds, budget, best):
    """A cell's runs in this script's layout: two evaluations each, the second at the budget."""
    for seed in seeds:
        write_eval(root / "std0.5/InvertedDoublePendulum-v4/n10" / method / f"seed{seed}",
                   [(budget // 2, best / 2), (budget, best + seed)])


def test_the_ordering_verdict_needs_the_papers_budget_and_five_seeds(tmp_path):
    rows = rp.select_rows(rp.read_paper_rows("stochastic_main"), ["InvertedDoublePendulum-v4"],
                          ["Ours", "DAC"], [10])

    def dac_order(root, seeds):
        text = rp.report("stochastic_main", rows, seeds, root, tmp_path / "rep")
        return next(ln for ln in text.splitlines() if "| DAC |" in ln).split(" | ")[-1]

    full = tmp_path / "full"
    five = (0, 5, 10, 15, 20)
    write_cell(full, "Ours", five, 100_000, 1000.0)
    write_cell(full, "DAC", five, 100_000, 500.0)
    # the paper: ME-IRL 193.4 above DAC 100.6; here too, with the five seeds' intervals apart
    assert dac_order(full, list(five)) == "yes (ME-IRL higher, CIs apart) |"
    assert dac_order(full, [0, 5, 10]) == "no verdict: 3 seeds, 5 needed |"
    short = tmp_path / "short"
    write_cell(short, "Ours", five, 100_000, 1000.0)
    write_cell(short, "DAC", (0, 5), 30_000, 500.0)
    assert dac_order(short, list(five)) == ("no verdict: 0.3x of the paper's budget, 1x needed; "
                                            "2 seeds, 5 needed |")
    assert "at least 5 seeds at 1x the paper's budget" in rp.report_header("x", short)[2]


def test_a_costly_sweep_needs_yes_and_writes_nothing_without_it(tmp_path):
    out = tmp_path / "out"
    args = ["--table", "stochastic_main", "--envs", "Hopper-v4", "--methods", "Ours", "DAC",
            "--out-root", str(out), "--num-cpus", "2"]
    r = cli(*args)
    hours = 3 * 3 * (1_000_000 / 44 + 1_000_000 / 130) / 3600
    assert r.returncode == 2 and r.stdout == "" and r.stderr.count("\n") == 1
    assert r.stderr.startswith(f"error: this sweep is estimated at {hours:.1f} CPU-hours (about "
                               f"{rp.hours_minutes(3600 * hours / 2)} h:mm on 2 CPUs)")
    assert "add --yes" in r.stderr and not out.exists()
    runs = runs_for("stochastic_main", tmp_path, scale=1.0, envs=["Hopper-v4"], methods=["Ours"],
                    n=[10])
    rp.check_cost(runs, 2, yes=True)  # asked: it starts
    # 0.003 of the budget is 0.02 CPU-hours: it starts without asking
    rp.check_cost(runs_for("stochastic_main", tmp_path, scale=0.003, envs=["Hopper-v4"],
                           methods=["Ours"], n=[10]), 2, yes=False)
    with pytest.raises(rp.UsageError, match="estimated at 6.3 CPU-hours"):
        rp.check_cost(runs, 2, yes=False)


def test_help_gives_every_options_default():
    text = subprocess.run([sys.executable, str(ROOT / "scripts" / "reproduce.py"), "--help"],
                          capture_output=True, text=True,
                          env={**os.environ, "COLUMNS": "100"}, timeout=120).stdout
    blocks, name = {}, None
    for line in text.split("options:")[1].splitlines():
        if line.startswith("  -"):
            name = line.split()[0].rstrip(",")
            blocks[name] = line
        elif name:
            blocks[name] += " " + line.strip()
    flags = [a for a in rp.build_parser()._actions if a.default is not False and a.required is False
             and a.option_strings[0] != "-h"]
    assert len(flags) >= 15
    missing = [a.option_strings[0] for a in flags
               if "(default: " not in blocks[a.option_strings[0]]]
    assert missing == []
    assert "(default: 0 5 10, the paper's)" in blocks["--seeds"] and "4 CPU-hours" in text
    # the planted contrast: argparse's own formatter names no default
    plain = argparse.ArgumentParser()
    plain.add_argument("--n", default=3, help="a number")
    assert "(default" not in plain.format_help()
    shown = argparse.ArgumentParser(formatter_class=rp.ShowDefaults)
    shown.add_argument("--n", default=3, help="a number")
    assert "a number (default: 3)" in shown.format_help()


def test_demo_returns_from_run_info(tmp_path):
    dirs = [tmp_path / f"seed{s}" for s in range(4)]
    for d, v in zip(dirs, (1549.84, 1501.1, 1501.12)):
        d.mkdir()
        (d / "run_info.json").write_text(json.dumps({"demo_return_mean": v}))
    dirs[3].mkdir()
    (dirs[3] / "run_info.json").write_text("{not json")
    assert rp.demo_returns(dirs[:3]) == "1549.8 / 1501.1"
    assert rp.demo_returns(dirs) == "1549.8 / 1501.1 (3 of 4 runs)"
    assert rp.demo_returns(dirs[3:]) == "-" and rp.demo_returns([]) == "-"


def test_report_ignores_bench_logs_of_another_demo_count(tmp_path):
    d = tmp_path / "InvertedPendulum-v4/DAC/seed0"
    write_eval(d, [(1000, 5.0)])
    (d / "args.json").write_text(json.dumps({"num_expert_trajs": 100, "noise_std": 0.5}))
    row = next(r for r in rp.read_paper_rows("stochastic_main") if r.env_id == "InvertedPendulum-v4"
               and r.method == "DAC" and r.num_expert_trajs == 10)
    assert rp.find_log(tmp_path, row, 0) == []


# ---- a tiny sweep on a local Ray instance ------------------------------------------------------
TINY = ("--starting-step 100 --eval-every 150 --eval-episodes 1 --model-hidden 16 --ensemble-size "
        "2 --num-elites 1 --critic-hidden 16 --policy-hidden 16 --disc-hidden 16")


def test_two_run_sweep_on_ray_then_rerun_skips_both(tmp_path):
    args = ["--table", "stochastic_main", "--envs", "InvertedPendulum-v4", "--methods", "Ours",
            "--num-expert-trajs", "10", "--seeds", "0", "5", "--budget-scale", "0.003",
            "--out-root", str(tmp_path), "--num-cpus", "2", "--run-args", TINY, "--progress-every",
            "10"]
    # a cluster's address left in the environment (or by a `ray start` stopped without `ray stop`)
    # does not stop the sweep from starting its own instance
    dead = {**os.environ, "RAY_ADDRESS": "127.0.0.1:9"}
    r = cli(*args, timeout=900, env=dead)  # 30 s with free cores, 550 s at nice 15 behind two runs
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 runs: 0 finished already (skipped), 2 to run" in r.stdout
    assert r.stdout.count("finished: std0.5/InvertedPendulum-v4/n10/Ours/seed") == 2
    assert "[####################] 100% of the estimated work, 2/2 runs ended, 0 failed" in r.stdout
    evals = [tmp_path / f"std0.5/InvertedPendulum-v4/n10/Ours/seed{s}/eval.csv" for s in (0, 5)]
    assert [rp.read_eval(e)[-1][0] for e in evals] == [300, 300]
    before = [e.stat().st_mtime_ns for e in evals]
    again = cli(*args)
    assert (again.returncode == 0
            and "2 runs: 2 finished already (skipped), 0 to run" in again.stdout)
    assert [e.stat().st_mtime_ns for e in evals] == before


# ---- scripts/imitation_baselines.py: the parts that need no imitation install
# ----------------------
import imitation_baselines as ib  # noqa: E402


def demo_dict():
    """Two episodes, of 3 and 2 steps; the first ends in a termination, the second is truncated."""
    obs = np.arange(10, dtype=np.float32).reshape(5, 2)
    nxt = obs + 100
    return {"observations": obs, "next_observations": nxt,
            "actions": np.arange(5, dtype=np.float32)[:, None],
            "terminated": np.array([0, 0, 1, 0, 0], bool), "episode_starts": np.array([0, 3])}


def test_run_info_records_the_mean_return_of_the_demonstrations_used():
    info = ib.run_info({"episode_returns": np.array([10.0, 20.0, 90.0])}, 2)
    assert (info["demo_return_mean"] == 15.0 and info["started_utc"].endswith("Z")
            and info["command"])


def test_episodes_from_demos_appends_the_last_next_state_and_keeps_terminals():
    eps = ib.episodes_from_demos(demo_dict(), 2)
    assert [len(e["acts"]) for e in eps] == [3, 2] and [e["terminal"] for e in eps] == [True, False]
    np.testing.assert_array_equal(eps[0]["obs"], [[0, 1], [2, 3], [4, 5], [104, 105]])
    np.testing.assert_array_equal(eps[1]["obs"], [[6, 7], [8, 9], [108, 109]])
    assert len(ib.episodes_from_demos(demo_dict(), 1)) == 1
    with pytest.raises(ib.UsageError, match="hold 2 trajectories"):
        ib.episodes_from_demos(demo_dict(), 3)


def test_settings_from_the_librarys_tuned_json():
    blob = {"algorithm_kwargs": {"demo_batch_size": 2048, "gen_replay_buffer_capacity": 8192,
                                 "n_disc_updates_per_round": 16},
            "reward": {
                "net_cls": {"py/type": "imitation.rewards.reward_nets.BasicShapedRewardNet"}},
            "rl": {"batch_size": 8192, "rl_kwargs": {"gamma": 0.995, "n_epochs": 20}},
            "policy": {"policy_cls": "MlpPolicy", "policy_kwargs": {
                "activation_fn": {"py/type": "torch.nn.modules.activation.ReLU"},
                "net_arch": [{"pi": [64, 64], "vf": [64, 64]}]}}}
    s = ib.settings_from_tuned(blob)
    assert s == {"reward_net": "BasicShapedRewardNet", "rl_batch_size": 8192,
                 "ppo": {"gamma": 0.995, "n_epochs": 20}, "algo": blob["algorithm_kwargs"],
                 "net_arch": {"pi": [64, 64], "vf": [64, 64]}, "activation": "ReLU"}
    # HalfCheetah's files name imitation's FeedForward32Policy and no net_arch: 32 x 32 at SB3's
    # default Tanh
    blob["policy"] = {"policy_cls": {"py/type": "imitation.policies.base.FeedForward32Policy"},
                      "policy_kwargs": {
                          "features_extractor_class": {"py/type": "NormalizeFeaturesExtractor"}}}
    assert (ib.settings_from_tuned(blob)["net_arch"],
            ib.settings_from_tuned(blob)["activation"]) == ([32, 32], "Tanh")
    blob["policy"]["policy_cls"] = {"py/type": "imitation.policies.base.SAC1024Policy"}
    with pytest.raises(ib.UsageError, match="not one this script builds"):
        ib.settings_from_tuned(blob)


def test_eval_points_are_whole_rounds_ending_at_or_past_the_budget():
    assert ib.eval_points(40_000, 16_384, 8192) == [16_384, 32_768, 40_960]
    assert ib.eval_points(8192, 100_000, 8192) == [8192]
    assert ib.eval_points(1024, 512, 256) == [512, 1024]


def test_imitation_script_resume_truncates_and_usage_errors(tmp_path, capsys):
    d = tmp_path / "run"
    d.mkdir()
    ib.write_rows(d / "eval.csv",
                  [{"step": s, "return_mean": 1, "return_std": 0, "best_return": 1, "sps": 1,
                                    "wall_s": 1} for s in (100, 200, 300)])
    ib.keep_rows_until(d / "eval.csv", 200)
    assert [r["step"] for r in ib.read_rows(d / "eval.csv")] == ["100", "200"]
    assert ib.main(["--algo", "gail", "--run-dir", str(d)]) == 2  # holds a run, no --resume
    assert ib.main(["--algo", "gail", "--run-dir", str(d), "--resume"]) == 2  # no checkpoint
    assert ib.main(["--algo", "bc", "--run-dir", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert (len(err) == 3 and "already holds a run" in err[0]
            and "checkpoint.pt does not exist" in err[1])
    assert not (tmp_path / "x").exists()


IMITATION_PY = ROOT / ".venv-imitation" / "bin" / "python"
TRAJ = """import sys; sys.path.insert(0, sys.argv[1])
import numpy as np, mujoco_demos as md
out = []
for env_id in md.SUPPORTED_ENVS:
    env = md.make_env(env_id, 0.5); obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0); out.append(obs)
    for _ in range(100):
        obs, r, term, trunc, _ = env.step(rng.uniform(env.action_space.low, env.action_space.high))
        out.append(np.append(obs, r))
        if term or trunc:
            obs, _ = env.reset(seed=4)
np.save(sys.argv[2], np.concatenate(out))
"""


@pytest.mark.skipif(not IMITATION_PY.is_file(),
                    reason="the imitation venv (.venv-imitation) is not installed")
def test_noise_wrapper_gives_the_same_transitions_under_gymnasium_029(tmp_path):
    script = tmp_path / "traj.py"
    script.write_text(TRAJ)
    for py, name in ((sys.executable, "main"), (str(IMITATION_PY), "imitation")):
        subprocess.run([py, str(script), str(ROOT), str(tmp_path / name)], check=True, timeout=300)
    np.testing.assert_array_equal(np.load(tmp_path / "main.npy"),
                                  np.load(tmp_path / "imitation.npy"))


@pytest.mark.skipif(not IMITATION_PY.is_file(),
                    reason="the imitation venv (.venv-imitation) is not installed")
def test_imitation_run_resumes_from_one_checkpoint_file_and_survives_a_damaged_one(tmp_path):
    run = tmp_path / "run"
    base = [str(IMITATION_PY), str(ROOT / "scripts" / "imitation_baselines.py"), "--algo", "gail",
            "--env-id", "InvertedPendulum-v4", "--eval-every", "1024", "--rl-batch-size", "1024",
            "--eval-episodes", "1", "--run-dir", str(run)]
    subprocess.run(base + ["--total-timesteps", "2048"], check=True, timeout=600,
                   capture_output=True)
    # the policy lives inside checkpoint.pt, saved with the reward net
    assert not (run / "ppo.zip").exists()
    # a kill mid-write: the previous checkpoint (step 1024) loads
    (run / "checkpoint.pt").write_bytes(b"garbled")
    r = subprocess.run(base + ["--total-timesteps", "3072", "--resume"], timeout=600,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "resumed" in r.stdout and "at step 1024" in r.stdout and "does not match" in r.stderr
    assert [row["step"] for row in ib.read_rows(run / "eval.csv")] == ["1024", "2048", "3072"]
    # TensorBoard: one eval/return per evaluation (the events past the checkpoint purged on
    # resume and written again), SPS beside it, and the hyper-parameter table of the first start
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"), size_guidance={"scalars": 0, "tensors": 0}).Reload()
    assert [e.step for e in acc.Scalars("eval/return")] == [1024, 2048, 3072]
    assert [e.step for e in acc.Scalars("charts/SPS")] == [1024, 2048, 3072]
    assert {"eval/return", "eval/return_std", "eval/best_return"} <= set(acc.Tags()["scalars"])
    (text,) = acc.Tensors("hyperparameters/text_summary")
    assert "|algo|gail|" in text.tensor_proto.string_val[0].decode()


@pytest.mark.skipif(not IMITATION_PY.is_file(),
                    reason="the imitation venv (.venv-imitation) is not installed")
def test_imitation_run_refuses_a_checkpoint_of_another_script(tmp_path):
    import runfiles

    run = tmp_path / "run"
    run.mkdir()
    runfiles.atomic_save({"step": 1024, "actor": {}}, run / "checkpoint.pt")
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    r = subprocess.run([str(IMITATION_PY), str(ROOT / "scripts" / "imitation_baselines.py"),
                        "--algo", "gail", "--env-id", "InvertedPendulum-v4", "--run-dir", str(run),
                        "--resume"], timeout=600, capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "is not a checkpoint of this script" in r.stderr
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
