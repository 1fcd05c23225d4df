"""meirl_atari.py and its engine: resume after a kill, stored arguments, damaged inputs, evaluation
logs."""

import csv
import json

import numpy as np
import torch

import meirl_atari as ma
from test_meirl_atari import av, one_line_error, write_demos


def base_argv(tmp_path, **extra):
    demos = tmp_path / "demos"
    if not demos.exists():
        write_demos(demos)
    argv = ["--preset", "tiny", "--demo-dir", str(demos), "--num-expert-trajs", "2",
            "--run-dir", str(tmp_path / "run"), "--eval-max-steps", "5", "--eval-every", "16",
            "--checkpoint-every", "24"]
    for k, v in extra.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return argv


def steps_of(path):
    return [int(r["global_step"]) for r in csv.DictReader(open(path))]


def test_kill_then_resume_cuts_the_logs_back_to_the_checkpoint(tmp_path):
    run = tmp_path / "run"
    assert ma.cli(base_argv(tmp_path, total_timesteps=24)) == 0
    # a kill -9 after step 32 leaves rows the checkpoint (step 24) does not cover
    for name in ("eval.csv", "progress.csv"):
        rows = (run / name).read_text().splitlines()
        (run / name).write_text("\n".join(rows + ["32" + rows[-1][2:]]) + "\n")
    assert ma.cli(base_argv(tmp_path, total_timesteps=48) + ["--resume"]) == 0
    assert steps_of(run / "eval.csv") == [16, 24, 32, 48]
    assert steps_of(run / "progress.csv") == [24, 48]
    # and resuming a finished run writes nothing twice
    assert ma.cli(base_argv(tmp_path, total_timesteps=48) + ["--resume"]) == 0
    assert steps_of(run / "eval.csv") == [16, 24, 32, 48]


def test_resume_refuses_changed_arguments_and_keeps_the_original_record(tmp_path, capsys):
    run = tmp_path / "run"
    assert ma.cli(base_argv(tmp_path, total_timesteps=24)) == 0
    record = (run / "args.json").read_text()
    before = (run / "checkpoint.pt").read_bytes()
    for change, field in ((dict(batch_size=3), "batch_size"),
                          (dict(eval_episodes=2), "eval_episodes"),
                          (dict(learning_starts=8), "learning_starts"),
                          (dict(dense_units=32), "dense_units"),
                          (dict(total_timesteps=16), "total_timesteps")):
        err = one_line_error(capsys, base_argv(tmp_path, **{"total_timesteps": 24, **change})
                             + ["--resume"])
        assert "--" + field.replace("_", "-") in err, err
    assert ((run / "checkpoint.pt").read_bytes() == before
            and (run / "args.json").read_text() == record)
    # a longer budget is allowed, said, recorded beside args.json, which keeps the original
    assert ma.cli(base_argv(tmp_path, total_timesteps=32) + ["--resume"]) == 0
    assert "--total-timesteps 24 -> 32" in capsys.readouterr().err
    assert (run / "args.json").read_text() == record
    assert json.loads((run / "resumes.jsonl").read_text().splitlines()[-1])["total_timesteps"] == 32


def test_damaged_checkpoint_and_demonstrations_give_one_line(tmp_path, capsys):
    run = tmp_path / "run"
    # one checkpoint, no previous one to fall back to
    assert ma.cli(base_argv(tmp_path, total_timesteps=24)) == 0
    ck = run / "checkpoint.pt"
    good = ck.read_bytes()
    ck.write_bytes(good[: len(good) // 2])  # truncated
    err = one_line_error(capsys, base_argv(tmp_path, total_timesteps=32) + ["--resume"])
    assert "no usable checkpoint" in err and "digest" in err, err
    flipped = bytearray(good)
    flipped[len(good) // 2: len(good) // 2 + 4096] = bytes(
        b ^ 0xFF for b in flipped[len(good) // 2: len(good) // 2 + 4096])
    ck.write_bytes(bytes(flipped))  # a bit-flip torch.load would read silently
    assert "digest" in one_line_error(capsys,
                                      base_argv(tmp_path, total_timesteps=32) + ["--resume"])
    ck.write_bytes(good)
    assert ma.cli(base_argv(tmp_path, total_timesteps=32) + ["--resume"]) == 0
    capsys.readouterr()  # its note on stderr: the run is extended to 32 steps
    # a truncated demonstration file
    demo = tmp_path / "demos" / "traj_01.npz"
    demo.write_bytes(demo.read_bytes()[:500])
    err = one_line_error(capsys, base_argv(tmp_path) + ["--run-dir", str(tmp_path / "fresh")])
    assert "traj_01.npz" in err and not (tmp_path / "fresh").exists()


def test_a_damaged_checkpoint_falls_back_to_the_previous_one(tmp_path, capsys):
    run = tmp_path / "run"
    # checkpoints at 24 (kept as .prev.pt) and 48
    assert ma.cli(base_argv(tmp_path, total_timesteps=48)) == 0
    assert torch.load(run / "checkpoint.prev.pt", weights_only=False)["global_step"] == 24
    ck = run / "checkpoint.pt"
    ck.write_bytes(ck.read_bytes()[:1000])
    (run / "checkpoint.pt.abc.tmp").write_bytes(b"left by a kill")
    capsys.readouterr()
    assert ma.cli(base_argv(tmp_path, total_timesteps=64) + ["--resume"]) == 0
    captured = capsys.readouterr()
    warnings = [ln for ln in captured.err.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "previous checkpoint" in warnings[0], captured.err
    assert "resumed" in captured.out and "at step 24" in captured.out
    # the rows after step 24 were written again, once
    assert steps_of(run / "eval.csv") == [16, 32, 48, 64]
    assert torch.load(ck, weights_only=False)["global_step"] == 64
    assert not list(run.glob("*.tmp"))


def test_an_meirl_run_started_at_soft_logit_resumes_only_when_soft_logit_is_named(tmp_path,
                                                                                   capsys):
    run = tmp_path / "run"
    assert av.cli(base_argv(tmp_path, total_timesteps=24, policy_reward="soft-logit")) == 0
    before = (run / "checkpoint.pt").read_bytes()
    assert "--policy-reward" in one_line_error(
        capsys, base_argv(tmp_path, total_timesteps=32) + ["--resume"], av.cli)
    assert (run / "checkpoint.pt").read_bytes() == before  # the refused resume changed nothing
    assert av.cli(base_argv(tmp_path, total_timesteps=32, policy_reward="soft-logit")
                  + ["--resume"]) == 0


def test_meaningless_numbers_are_refused(tmp_path, capsys):
    for flag, value in (("eval_episodes", 0), ("eval_max_steps", 0), ("seed", -1)):
        err = one_line_error(capsys, base_argv(tmp_path, **{flag: value}))
        assert flag.replace("_", "-") in err, err
    for flag, value in (("num_prior_samples", 0), ("gamma", 1.5), ("target_entropy_scale", -0.1),
                        ("wm_lr", "nan"), ("free_nats", -1), ("seed", -1)):
        err = one_line_error(capsys, base_argv(tmp_path, **{flag: value}), av.cli)
        assert flag.replace("_", "-") in err, err
    assert not (tmp_path / "run").exists()


def test_evaluation_logs_sampled_and_greedy_returns_and_lengths(tmp_path):
    run = tmp_path / "run"
    assert ma.cli(base_argv(tmp_path, total_timesteps=24, eval_episodes=2)) == 0
    rows = list(csv.DictReader(open(run / "eval.csv")))
    assert list(rows[0]) == ma.EVAL_COLUMNS
    for r in rows:
        assert len(r["returns"].split()) == len(r["greedy_returns"].split()) == 2
        lengths = [int(x) for x in r["lengths"].split()]
        assert float(r["length_mean"]) == np.mean(lengths) and max(lengths) <= 5
        assert len(r["greedy_lengths"].split()) == 2
    prog = list(csv.DictReader(open(run / "progress.csv")))
    assert list(prog[0]) == ma.PROGRESS_COLUMNS and float(prog[-1]["prior_grad_norm"]) > 0


def test_greedy_action_is_the_most_probable_one():
    class Policy:
        def policy(self, x):
            p = torch.tensor([[0.1, 0.7, 0.2]])
            return p, p.log()

    actor = av.FramePlayer(Policy(), 3, 2, "cpu")
    actor.reset(np.zeros((64, 64), np.uint8))
    torch.manual_seed(0)
    assert {actor.act(np.zeros((64, 64), np.uint8), greedy=True) for _ in range(20)} == {1}
    # sampling is not greedy
    assert len({actor.act(np.zeros((64, 64), np.uint8)) for _ in range(50)}) > 1


def test_burn_in_drops_the_warm_up_steps_and_runs(tmp_path, capsys):
    batch = {"obs": torch.arange(10).view(5, 2), "is_first": torch.zeros(5, 2, dtype=torch.bool)}
    cut = av.after_burn_in(batch, 2)
    assert cut["obs"].tolist() == [[4, 5], [6, 7], [8, 9]] and cut["is_first"].shape == (3, 2)
    assert (av.after_burn_in(batch, 0)["obs"] is not None
            and av.after_burn_in(batch, 0)["obs"].shape == (5, 2))
    # burn-in 4 + window 6 fits the tiny preset's 16 learning-start steps; 11 does not
    assert av.cli(base_argv(tmp_path, total_timesteps=24, eval_every=24, burn_in=4)) == 0
    assert json.loads((tmp_path / "run" / "args.json").read_text())["burn_in"] == 4
    assert "--burn-in" in one_line_error(
        capsys, base_argv(tmp_path, burn_in=11) + ["--run-dir", str(tmp_path / "r2")], av.cli)


def test_an_unwritable_run_dir_is_refused_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("keep\n")
    err = one_line_error(capsys, base_argv(tmp_path) + ["--run-dir", str(blocker / "run")])
    assert "--run-dir" in err and "is a file" in err, err
    assert blocker.read_text() == "keep\n"


def test_running_norm_matches_the_statistics_of_everything_seen():
    rng = np.random.default_rng(0)
    batches = [rng.normal(-5.0 + 3.0 * i, 1.0, size=n).astype(np.float32)
               for i, n in enumerate((7, 64, 1, 200))]
    norm = av.RunningNorm()
    for b in batches:
        norm.update(torch.as_tensor(b))
    seen = np.concatenate(batches)
    assert abs(norm.mean.item() - seen.mean()) < 1e-4 and abs(norm.var.item() - seen.var()) < 1e-3
    x = torch.tensor([-5.0, 1.0])
    expected = (x.numpy() - seen.mean()) / np.sqrt(seen.var() + 1e-5)
    np.testing.assert_allclose(norm(x).numpy(), expected, rtol=1e-4)
    # planted: pooling the batches' own variances misses the spread between their means
    pooled = sum(b.var() * len(b) for b in batches) / len(seen)
    assert abs(pooled - seen.var()) > 1.0


def test_reward_norm_is_checkpointed_and_resumes(tmp_path):
    run = tmp_path / "run"
    assert av.cli(base_argv(tmp_path, total_timesteps=24, reward_norm="running",
                            policy_reward="f")) == 0
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["reward_norm"]["count"].item() > 0 and ck["args"]["reward_norm"] == "running"
    assert av.cli(base_argv(tmp_path, total_timesteps=48, reward_norm="running", policy_reward="f")
                  + ["--resume"]) == 0
    after = torch.load(run / "checkpoint.pt", weights_only=False)
    assert after["reward_norm"]["count"].item() > ck["reward_norm"]["count"].item()
    # changing the normalisation on resume is refused: its state belongs to the run
    assert av.cli(base_argv(tmp_path, total_timesteps=56) + ["--resume"]) == 2
