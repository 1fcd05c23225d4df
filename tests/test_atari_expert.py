"""atari_expert.py: shipping only when asked and only a better expert, resume, damaged checkpoints,
the learning-rate schedule."""

import csv
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium.wrappers import TimeLimit

import atari_nets as an
import meirl_atari as ma
from runfiles import UsageError
from test_meirl_atari import atari_expert


def tiny(tmp_path, **kw):
    base = dict(game="SpaceInvaders", total_timesteps=32, num_envs=2, num_steps=8, update_epochs=1,
                num_trajectories=2, max_trajectory_steps=20, run_dir=str(tmp_path / "run"),
                out_dir=str(tmp_path / "experts"), checkpoint_every=1)
    return atari_expert.Args(**{**base, **kw})


def refused(args):
    """The one-line UsageError that atari_expert.cli prints as `error: ...` with exit status 2."""
    with pytest.raises(UsageError) as e:
        atari_expert.main(args)
    assert "\n" not in str(e.value), str(e.value)
    return str(e.value)


def test_nothing_is_shipped_without_ship(tmp_path):
    atari_expert.main(tiny(tmp_path))
    assert not (tmp_path / "experts").exists()
    kept = tmp_path / "run" / "trajectories"
    assert (len(list(kept.glob("traj_*.npz"))) == 2
            and an.load_demos(kept, "SpaceInvaders", 6, 2).size > 2)
    assert json.loads((kept / "entry.json").read_text())["num_trajectories"] == 2


def fake_trajs(returns):
    return [dict(frames=np.zeros((2, 64, 64), np.uint8), actions=np.zeros(1, np.int64),
                 rewards=np.float32([r]), terminated=np.bool_(True), ret=float(r))
            for r in returns]


def test_ship_replaces_only_an_expert_it_beats_on_the_same_episodes(tmp_path, monkeypatch):
    args = tiny(tmp_path, ship=True)
    agent = atari_expert.Agent(6)
    entry = lambda rets: dict(return_mean=float(np.mean(rets)), return_std=0.0, files="traj",
                              agent_steps=1, observation_pipeline=ma.OBS_PIPELINE)
    # nothing shipped yet
    assert atari_expert.ship(fake_trajs([100, 200]), entry([100, 200]), args, 6, agent, None)
    manifest = tmp_path / "experts" / "manifest.json"
    before = manifest.read_text()
    replayed = []
    # the shipped policy replayed on the same episodes scores 150: a 140 expert is refused,
    # a 160 one ships
    monkeypatch.setattr(atari_expert, "play_trajectories",
                        lambda a, ar: replayed.append(ar) or fake_trajs([150, 150]))
    assert not atari_expert.ship(fake_trajs([140]), entry([140]), args, 6, agent, None)
    assert manifest.read_text() == before and replayed[-1].seed == args.seed
    assert atari_expert.ship(fake_trajs([160]), entry([160]), args, 6, agent, None)
    new = json.loads(manifest.read_text())["SpaceInvaders"]
    assert new["return_mean"] == 160 and new["replaced_return_same_episodes"] == 150
    # no stale file mixes in
    assert len(list((tmp_path / "experts" / "SpaceInvaders-v5").glob("traj_*.npz"))) == 1


def test_an_expert_of_another_pipeline_is_replaced_and_recorded(tmp_path):
    args = tiny(tmp_path, ship=True)
    out = tmp_path / "experts"
    (out / "SpaceInvaders-v5").mkdir(parents=True)
    torch.save(atari_expert.Agent(6).state_dict(), out / "SpaceInvaders-v5" / "ppo_agent.pt")
    other = dict(agent_steps=5, return_mean=999.0,
                 observation_pipeline="ALE v5 frameskip 4, last frame only")
    (out / "manifest.json").write_text(json.dumps({"SpaceInvaders": other}))
    entry = dict(return_mean=1.0, return_std=0.0, files="traj")
    assert atari_expert.ship(fake_trajs([1]), entry, args, 6, atari_expert.Agent(6), None)
    rep = json.loads((out / "manifest.json").read_text())["SpaceInvaders"]["replaces"]
    assert rep["return_mean"] == 999.0 and "last frame only" in rep["observation_pipeline"]


def test_resume_cuts_progress_back_checks_arguments_and_anneals_over_the_new_budget(
        tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    monkeypatch.setattr(sys, "argv", ["atari_expert.py", "--first"])
    atari_expert.main(tiny(tmp_path))  # 2 updates of 16 steps
    record = (run / "args.json").read_text()
    with open(run / "progress.csv", "a") as fh:
        fh.write("999,1,0,1\n")  # written after the checkpoint by a process then killed
    assert "--clip-coef" in refused(tiny(tmp_path, total_timesteps=64, clip_coef=0.2, resume=True))
    assert "--total-timesteps" in refused(tiny(tmp_path, total_timesteps=16, resume=True))
    monkeypatch.setattr(sys, "argv", ["atari_expert.py", "--second"])
    atari_expert.main(tiny(tmp_path, total_timesteps=64, resume=True))
    entry = json.loads((run / "trajectories" / "entry.json").read_text())
    assert entry["training_command"] == ("python atari_expert.py --first; "
                                         "then python atari_expert.py --second")
    assert entry["command"] == "python atari_expert.py --second"
    steps = [int(r["global_step"]) for r in csv.DictReader(open(run / "progress.csv"))]
    assert 999 not in steps and steps == sorted(steps)
    assert (run / "args.json").read_text() == record
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["update"] == 4
    # the schedule of the resumed run spans its 4 updates: the last one used 2.5e-4 * (1 - 3/4)
    assert ck["optimizer"]["param_groups"][0]["lr"] == pytest.approx(2.5e-4 / 4)
    assert ([atari_expert.learning_rate_at(u, 4, 1.0) for u in (1, 2, 3, 4)]
            == [1.0, 0.75, 0.5, 0.25])


def test_damaged_checkpoints_one_line(tmp_path):
    atari_expert.main(tiny(tmp_path, total_timesteps=16))
    run = tmp_path / "run"
    ck, prev = run / "checkpoint.pt", run / "checkpoint.prev.pt"
    good, good_prev = ck.read_bytes(), prev.read_bytes()
    for path in (ck, prev):
        path.write_bytes(path.read_bytes()[:1000])
    assert "no usable checkpoint" in refused(tiny(tmp_path, total_timesteps=32, resume=True))
    for path in run.glob("*.sha256"):  # a checkpoint without its digest is never loaded
        path.unlink()
    assert "no sha256 digest" in refused(tiny(tmp_path, total_timesteps=32, resume=True))
    ck.write_bytes(good)
    prev.write_bytes(good_prev)
    assert "not a file" in refused(tiny(tmp_path, record_only=str(tmp_path / "none.pt"),
                                        run_dir=str(tmp_path / "r2")))
    npz = tmp_path / "x.pt"
    npz.write_bytes(b"not a policy")
    assert "policy" in refused(tiny(tmp_path, record_only=str(npz), run_dir=str(tmp_path / "r3")))


def test_a_damaged_checkpoint_falls_back_to_the_previous_one(tmp_path, capsys):
    atari_expert.main(tiny(tmp_path, total_timesteps=32))  # checkpoints after updates 1 and 2
    run = tmp_path / "run"
    # the final save repeats update 2
    assert torch.load(run / "checkpoint.prev.pt", weights_only=False)["update"] == 2
    ck = run / "checkpoint.pt"
    ck.write_bytes(ck.read_bytes()[:1000])
    capsys.readouterr()
    atari_expert.main(tiny(tmp_path, total_timesteps=48, resume=True))
    captured = capsys.readouterr()
    warnings = [ln for ln in captured.err.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "previous checkpoint" in warnings[0], captured.err
    assert torch.load(ck, weights_only=False)["update"] == 3


def test_life_loss_ends_the_return_only_when_asked():
    assert atari_expert.training_done(False, False, True, True) == 1.0
    assert atari_expert.training_done(False, False, True, False) == 0.0
    assert (atari_expert.training_done(True, False, False, False)
            == atari_expert.training_done(False, True, False, True) == 1.0)
    assert atari_expert.training_done(False, False, False, True) == 0.0
    env = atari_expert.StackedEnv("SpaceInvaders", 0, 4)
    env.reset()
    start, lost, rng = env.lives, 0, np.random.default_rng(0)
    for _ in range(5000):
        before = env.lives
        _, _, term, trunc = env.step(int(rng.integers(6)))
        assert env.life_lost == (env.lives < before)
        lost += env.life_lost
        if term or trunc:
            break
    assert term and start == 3 and lost == 3  # a game over of SpaceInvaders takes all three lives


def test_training_with_life_loss_done_runs_and_resume_keeps_it(tmp_path):
    atari_expert.main(tiny(tmp_path, life_loss_done=True, total_timesteps=16))
    assert "--life-loss-done" in refused(tiny(tmp_path, resume=True, total_timesteps=32))


def test_a_negative_seed_is_refused_before_anything_is_written(tmp_path):
    assert "--seed must be in" in refused(tiny(tmp_path, seed=-1))
    assert not any(tmp_path.iterdir())


def test_periodic_evaluations_keep_the_best_policy_leave_training_unchanged_and_resume(
        tmp_path, monkeypatch):
    # games cut at 60 steps, so a tiny run has games to evaluate and to train on
    make_env = atari_expert.make_env
    monkeypatch.setattr(atari_expert, "make_env",
                        lambda game, seed: TimeLimit(make_env(game, seed), 60))
    kw = dict(total_timesteps=480, num_steps=60, max_trajectory_steps=50, eval_episodes=2)
    atari_expert.main(tiny(tmp_path, run_dir=str(tmp_path / "plain"), **kw))
    atari_expert.main(tiny(tmp_path, eval_every=1, **kw))
    run = tmp_path / "run"
    # the evaluations fork torch's RNG: the training games and the final weights are those of the
    # run without them
    games = lambda d: [(r["global_step"], r["episode_return"], r["episode_length"])
                       for r in csv.DictReader(open(d / "progress.csv"))]
    assert len(games(run)) > 5 and games(run) == games(tmp_path / "plain")
    last = torch.load(run / "agent.pt", weights_only=True)
    assert all(torch.equal(last[k], v)
               for k, v in torch.load(tmp_path / "plain" / "agent.pt", weights_only=True).items())
    evals = list(csv.DictReader(open(run / "evaluations.csv")))
    assert [int(r["global_step"]) for r in evals] == [120, 240, 360, 480]
    means = [float(r["return_mean"]) for r in evals]
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    best = ck["best"]
    assert (best["return_mean"] == max(means)
            and best["global_step"] == int(evals[means.index(max(means))]["global_step"]))
    kept = torch.load(run / "best_agent.pt", weights_only=True)
    assert all(torch.equal(kept[k], best["agent"][k]) for k in kept)
    assert (json.loads((run / "trajectories" / "entry.json").read_text())
            ["evaluated_policy"]["policy"] == "last")
    # a validation game replays from its seed: the kept policy scores its logged mean again
    replay = atari_expert.play_trajectories(atari_expert.load_agent(run / "best_agent.pt", 6, 4),
                                            tiny(tmp_path, **kw),
                                            1 + atari_expert.VALIDATION_SEED, 2)
    assert np.mean([t["ret"] for t in replay]) == best["return_mean"]
    # resumed at the same budget: no training, the kept policy survives and plays the final episodes
    shutil.rmtree(run / "trajectories")
    players = []
    play = atari_expert.play_trajectories
    monkeypatch.setattr(atari_expert, "play_trajectories",
                        lambda agent, *a: (players.append({k: v.clone() for k, v in
                                                           agent.state_dict().items()})
                                           or play(agent, *a)))
    atari_expert.main(tiny(tmp_path, eval_every=1, evaluate_policy="best", resume=True, **kw))
    entry = json.loads((run / "trajectories" / "entry.json").read_text())
    assert entry["evaluated_policy"] == dict(policy="best", global_step=best["global_step"],
                                             validation_return=best["return_mean"])
    assert len(players) == 1 and all(torch.equal(players[0][k], best["agent"][k]) for k in kept)
    assert len(list(csv.DictReader(open(run / "evaluations.csv")))) == 4


def test_best_policy_without_periodic_evaluations_is_refused(tmp_path):
    assert "--eval-every" in refused(tiny(tmp_path, evaluate_policy="best"))
    assert "--eval-every" in refused(tiny(tmp_path, eval_every=-1))
    assert not any(tmp_path.iterdir())


def test_the_policy_probe_plays_one_game_and_probes_value_and_entropy(tmp_path, capsys,
                                                                      monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "scripts"))
    import atari_policy_probe as probe

    weights = tmp_path / "agent.pt"
    torch.save(atari_expert.Agent(6).state_dict(), weights)
    assert probe.main(probe.Args(str(weights), game="SpaceInvaders", seed=3, max_steps=30,
                                 probe_frames=20)) is None
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["steps"] == sum(out["action_counts"]) == 30 and len(out["action_counts"]) == 6
    assert (out["probe_frames"] == 21
            and 0 < out["entropy_mean"] <= out["entropy_max"] == pytest.approx(np.log(6)))
    assert out["most_frequent_share"] == max(out["action_counts"]) / 30
    assert probe.run_cli(probe.main, probe.Args, [str(tmp_path / "none.pt")]) == 2
    assert "not a file" in capsys.readouterr().err
