"""Do the Atari agents see the frames? The two measuring scripts, the KL table, on tiny runs and
hand values."""

import numpy as np

import meirl_atari as ma
from test_meirl_atari import atari_results, av, load_script, write_demos

info = load_script("atari_frame_information", "studies/atari/frame_information")
fit = load_script("atari_world_model_fit", "studies/atari/frame_information")


def test_mean_and_previous_frame_nll_against_hand_values():
    a = np.zeros((2, 64, 64), np.uint8)
    a[1] = 255  # x = -0.5 and +0.5: the mean frame is 0, each frame is 0.5 away in every pixel
    assert np.isclose(info.mean_frame_nll(a), 0.5 * 0.25 * 4096)
    assert np.isclose(info.previous_frame_nll([a]), 0.5 * 1.0 * 4096)  # one step, from -0.5 to +0.5
    # a still picture is its own prediction
    assert info.previous_frame_nll([np.repeat(a[:1], 3, 0)]) == 0.0


def test_frame_information_tells_a_policy_on_frames_from_a_blind_one(tmp_path, capsys):
    demos = write_demos(tmp_path / "demos")
    cnn = tmp_path / "cnn"
    assert av.cli(["--preset", "tiny", "--method", "cnn-airl", "--demo-dir", str(demos),
                   "--num-expert-trajs", "2", "--run-dir", str(cnn), "--eval-max-steps", "5",
                   "--total-timesteps", "24", "--eval-every", "24"]) == 0
    meirl = tmp_path / "meirl"
    assert ma.cli(["--preset", "tiny", "--demo-dir", str(demos), "--num-expert-trajs", "2",
                   "--run-dir", str(meirl), "--eval-max-steps", "5"]) == 0
    before = (meirl / "checkpoint.pt").read_bytes()
    rows = {}
    for name, run in (("cnn", cnn), ("meirl", meirl)):
        out = tmp_path / f"{name}.csv"
        assert info.cli(["--run-dir", str(run), "--out", str(out), "--episodes", "2",
                         "--windows", "2", "--max-steps", "40", "--greedy"]) == 0
        rows[name] = {r.split(",")[0]: r.split(",")[1] for r in out.read_text().splitlines()[1:]}
    # a CNN on the frame stack reacts to the frames (planted positive: TV 0 here would mean a
    # broken shadow)
    assert float(rows["cnn"]["tv_real_vs_first_frame"]) > 1e-4
    assert "image_nll_world_model" not in rows["cnn"]
    assert {"greedy_score_real_frames", "greedy_score_first_frame_only"} <= set(rows["cnn"])
    assert ({"image_nll_world_model", "image_nll_mean_frame", "kl_window_first_step"}
            <= set(rows["meirl"]))
    assert (meirl / "checkpoint.pt").read_bytes() == before  # the run is only read
    capsys.readouterr()
    # never overwrites
    assert info.cli(["--run-dir", str(meirl), "--out", str(tmp_path / "meirl.csv")]) == 2
    assert info.cli(["--run-dir", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.csv")]) == 2
    assert capsys.readouterr().err.count("\n") == 2


def test_blind_player_gets_the_first_frame_only(monkeypatch):
    seen = []
    monkeypatch.setattr(ma.Player, "act",
                        lambda self, frame, rng=None, greedy=False: seen.append(frame) or 0)
    p = info.BlindPlayer(av.FramePlayer(None, 6, 1, "cpu"))
    p.reset("first")
    p.act("second")
    p.act("third")
    assert seen == ["first", "first"]


def test_world_model_fit_on_tiny_demonstrations(tmp_path, capsys):
    demos = write_demos(tmp_path / "demos", n=3, T=30)
    out = tmp_path / "fit.csv"
    assert fit.cli(["--out", str(out), "--preset", "tiny", "--demo-dir", str(demos),
                    "--num-expert-trajs", "3", "--held-out", "1", "--updates", "4",
                    "--log-every", "2", "--eval-windows", "2"]) == 0
    rows = out.read_text().splitlines()
    assert rows[0].startswith("update,held_out_image_nll,mean_frame_nll,ratio,kl")
    assert [r.split(",")[0] for r in rows[1:]] == ["2", "4"]
    nll, mean, ratio = (float(x) for x in rows[1].split(",")[1:4])
    assert np.isclose(ratio, nll / mean, rtol=1e-3)
    capsys.readouterr()
    assert fit.cli(["--out", str(out), "--preset", "tiny", "--demo-dir", str(demos)]) == 2  # exists
    assert fit.cli(["--out", str(tmp_path / "b.csv"), "--demo-dir", str(demos),
                    "--num-expert-trajs", "3", "--held-out", "3"]) == 2
    assert capsys.readouterr().err.count("\n") == 2


def test_kl_table_counts_updates_without_prior_gradient(tmp_path):
    log = tmp_path / "progress.csv"
    log.write_text("global_step,kl,wm_loss,prior_grad_norm\n100,,,\n2000,0.5,9.0,0\n"
                   "5000,0.7,8.0,0.1\n9000,0.9,7.0,0\n12000,0.001,6.0,0.2\n")
    atari_results.main(atari_results.Args(kl_table=[str(log)], kl_window=10_000,
                                          out_dir=str(tmp_path / "res")))
    rows = (tmp_path / "res" / "kl_table.csv").read_text().splitlines()
    # the row without a KL is skipped
    assert rows[1].split(",")[1:] == ["0-10000", "3", "0.7", "8.0", "2"]
    assert rows[2].split(",")[1:] == ["10000-20000", "1", "0.001", "6.0", "0"]


def test_burn_in_gap_measures_against_the_episode_filtering(tmp_path, capsys):
    import torch
    gap = load_script("atari_burn_in_gap", "studies/atari/burn_in_gap")
    h, z = torch.randn(5, 4), torch.randn(5, 3)
    sac = ma.DiscreteSAC(7, 6, 8, 1)
    tv, h_gap = gap.gaps(sac, h, z, h, z)
    assert np.allclose(tv, 0) and np.allclose(h_gap, 0)
    tv, h_gap = gap.gaps(sac, torch.zeros_like(h), z, h, z)  # a zero state against a filtered one
    assert np.allclose(h_gap, 1) and (tv >= 0).all() and (tv <= 1).all()
    demos = write_demos(tmp_path / "demos", n=2, T=30)
    meirl, cnn = tmp_path / "meirl", tmp_path / "cnn"
    common = ["--preset", "tiny", "--demo-dir", str(demos), "--num-expert-trajs", "2",
              "--eval-max-steps", "5"]
    assert ma.cli(common + ["--run-dir", str(meirl)]) == 0
    out = tmp_path / "gap.csv"
    assert gap.cli(["--run-dir", str(meirl), "--out", str(out), "--windows", "2",
                    "--positions", "8"]) == 0
    rows = out.read_text().splitlines()
    assert (rows[0] == "position,tv,h_gap"
            and [r.split(",")[0] for r in rows[1:]] == [*map(str, range(8)), "floor"])
    assert float(rows[1].split(",")[2]) > 0  # a window's first state is not the episode's
    capsys.readouterr()
    assert gap.cli(["--run-dir", str(meirl), "--out", str(out)]) == 2  # never overwrites
    assert av.cli(common + ["--method", "cnn-airl", "--run-dir", str(cnn),
                            "--total-timesteps", "24", "--eval-every", "24"]) == 0
    # needs a world model
    assert gap.cli(["--run-dir", str(cnn), "--out", str(tmp_path / "c.csv")]) == 2
    assert capsys.readouterr().err.count("\n") == 2


def test_episode_table_counts_each_training_episode_once(tmp_path):
    log = tmp_path / "progress.csv"
    log.write_text("global_step,episode_return,episode_length,reward_mean\n100,nan,,\n"
                   "200,5.0,10,\n300,5.0,10,-1.0\n400,7.0,30,-3.0\n25000,7.0,30,-2.0\n"
                   "26000,9.0,20,\n")
    atari_results.main(atari_results.Args(episode_table=[str(log)], episode_window=20_000,
                                          out_dir=str(tmp_path / "r")))
    rows = (tmp_path / "r" / "episode_table.csv").read_text().splitlines()
    # episodes (5, 10) and (7, 30)
    assert rows[1].split(",")[1:] == ["0-20000", "2", "20.0", "6.0", "-2.0"]
    # the repeated (7, 30) is not new
    assert rows[2].split(",")[1:] == ["20000-40000", "1", "20.0", "9.0", "-2.0"]


def test_action_mass_counts_against_hand_values_and_a_tiny_run(tmp_path, capsys):
    import json
    mass = load_script("atari_action_mass", "studies/atari/greedy_actions")
    assert np.allclose(mass.shares(np.array([0, 2, 2, 5]), 6), [0.25, 0, 0.5, 0, 0, 0.25])
    assert mass.fires(["NOOP", "FIRE", "UP", "UPFIRE"]).tolist() == [False, True, False, True]
    names = ["NOOP", "FIRE", "UP", "UPFIRE"]
    assert [mass.released(names, i) for i in range(4)] == [0, 0, 2, 2]
    demos = write_demos(tmp_path / "demos", n=2, T=30)
    run = tmp_path / "meirl"
    assert ma.cli(["--preset", "tiny", "--demo-dir", str(demos), "--num-expert-trajs", "2",
                   "--eval-max-steps", "5", "--run-dir", str(run)]) == 0
    out = tmp_path / "mass.csv"
    assert mass.cli(["--run-dir", str(run), "--out", str(out), "--episodes", "2",
                     "--max-steps", "7", "--demos", "--scripted", "--release-every", "3",
                     "--marginal-games", "2"]) == 0
    rows = [r.split(",") for r in out.read_text().splitlines()]
    assert rows[0] == ["action", "meaning", "fires", "sampled_prob_mean", "sampled_argmax_share",
                       "sampled_taken_share", "greedy_taken_share", "demo_share"]
    for col in range(3, 8):  # every column is a distribution over the actions
        assert abs(sum(float(r[col]) for r in rows[1:]) - 1) < 1e-3
    t = json.loads(out.with_suffix(".json").read_text())
    assert t["greedy_lengths"] == [7, 7] and t["greedy_distinct_actions"] >= 1
    # greedy play takes the arg-max, so its top action's share is at least 1/(distinct actions)
    assert t["greedy_top_share"] >= 1 / t["greedy_distinct_actions"]
    top = t["greedy_top_action"]
    assert list(t["scripted_scores"]) == [
        f"{top} held", f"{top}, {top.replace('FIRE', '') or 'NOOP'} every 3 steps"]
    assert all(len(v) == 2 for v in t["scripted_scores"].values())
    assert len(t["marginal_scores"]) == 2 and all(1 <= n <= 7 for n in t["marginal_lengths"])
    capsys.readouterr()
    before = out.read_text()
    assert mass.cli(["--run-dir", str(run), "--out", str(out)]) == 2 and out.read_text() == before
    assert mass.cli(["--run-dir", str(run), "--out", str(tmp_path / "m2.csv"),
                     "--release-every", "1"]) == 2
    assert mass.cli(["--run-dir", str(run), "--out", str(tmp_path / "m2.csv"),
                     "--marginal-games", "2"]) == 2
    assert capsys.readouterr().err.count("\n") == 3 and not (tmp_path / "m2.csv").exists()


def test_critic_loss_scale_against_hand_values_and_planted_mistakes(tmp_path, capsys):
    critic = load_script("atari_critic_loss", "studies/atari/critic_loss_scale")
    log = tmp_path / "run" / "progress.csv"
    log.parent.mkdir()
    # q_loss = reward^2 exactly: corr(log q, log |r|) = 1; the row at step 100 (before
    # --after-step) and the row without a q_loss (an episode-only row) are left out
    rows = ["global_step,q_loss,reward_mean", "100,999.0,-1.0", "300,1.0,-1.0", "400,4.0,-2.0",
            "500,16.0,-4.0", "600,,"]
    log.write_text("\n".join(rows) + "\n")
    q, r = critic.scale_rows(log, after_step=200)
    assert q.tolist() == [1.0, 4.0, 16.0] and r.tolist() == [1.0, 2.0, 4.0]
    s = critic.summarise(q, r)
    assert s["rows"] == 3 and s["q_loss_median"] == 4.0 and s["q_loss_max"] == 16.0
    assert np.isclose(s["abs_reward_mean"], 7 / 3) and np.isclose(s["corr_log_q_log_reward"], 1.0)
    out = tmp_path / "scale.csv"
    assert critic.cli(["--progress", str(log), "--after-step", "200", "--out", str(out)]) == 0
    assert out.read_text().splitlines()[1] == "run/progress.csv,3,4,16,2.33333,1"
    # planted mistakes: an existing --out is kept, a CSV of another script and too few rows are
    # refused
    before = out.read_bytes()
    other = tmp_path / "eval.csv"
    other.write_text("global_step,episode_return\n100,5.0\n")
    capsys.readouterr()
    for argv in (["--progress", str(log), "--after-step", "200", "--out", str(out)],
                 ["--progress", str(other)], ["--progress", str(log), "--after-step", "400"],
                 ["--progress", str(tmp_path / "nope.csv")]):
        assert critic.cli(argv) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert out.read_bytes() == before
