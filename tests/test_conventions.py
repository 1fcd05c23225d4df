"""CleanRL's conventions on every learner, MuJoCo and Atari: TensorBoard's tags are one set
(docs/logging.md) with the hyper-parameter table, finished training episodes logged with their
return and length."""

import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
import meirl_mujoco as mm  # noqa: E402
import runfiles as rf  # noqa: E402
import variants.mujoco_variants as vm  # noqa: E402
from test_meirl_mujoco_golden import DEMO, tiny_args  # noqa: E402

CHARTS = {"charts/episodic_return", "charts/episodic_length", "charts/SPS"}
EVAL = {"eval/return", "eval/length"} | {f"eval/{c}" for c in mm.EVAL_FIELDS
                                         if c not in ("step", "return_mean")}


def outside_the_set(tags) -> list[str]:
    """The scalar tags that are not CleanRL's: charts/*, losses/<name>, eval/*."""
    return sorted(t for t in tags if t not in CHARTS | EVAL
                  and not (t.startswith("losses/") and t.count("/") == 1))


def events(run: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"), size_guidance={"scalars": 0, "tensors": 0})
    acc.Reload()
    return acc


def hyperparameter_text(acc) -> str:
    (event,) = acc.Tensors("hyperparameters/text_summary")
    return event.tensor_proto.string_val[0].decode()


def teaching_args(run, **kw):
    return mm.Args(env_id="InvertedPendulum-v4", demo_path=str(DEMO), num_expert_trajs=2,
                   total_timesteps=40, starting_step=20, batch_size=16, ensemble_size=3,
                   num_elites=2, rollout_batch_size=4, eval_every=20, eval_episodes=1,
                   checkpoint_every=20, final_eval_episodes=0, run_dir=str(run), **kw)


@pytest.mark.parametrize("learner", ["meirl_mujoco", "engine"])
def test_tags_are_cleanrls_set_with_the_hyperparameter_table(learner, tmp_path, monkeypatch):
    monkeypatch.setattr(rf, "SCALARS_EVERY", 10)  # losses/ and charts/SPS within a tiny run
    run = tmp_path / "run"
    if learner == "engine":
        vm.main(tiny_args(run, total_timesteps=40, checkpoint_every=20, final_eval_episodes=0))
    else:
        mm.main(teaching_args(run))
    acc = events(run)
    tags = acc.Tags()["scalars"]
    assert outside_the_set(tags) == []
    assert {"losses/disc_loss", "losses/q_loss", "losses/actor_loss", "losses/alpha",
            "losses/model_loss", "eval/return", "eval/length"} | CHARTS <= set(tags)
    assert [e.step for e in acc.Scalars("losses/q_loss")] == [10, 20, 30, 40]
    assert [e.step for e in acc.Scalars("eval/return")] == [20, 40]
    text = hyperparameter_text(acc)
    assert text.startswith("|param|value|\n|-|-|\n") and "|env_id|InvertedPendulum-v4|" in text
    # every finished training episode, at the step it ended, with the env's reward
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    returns = acc.Scalars("charts/episodic_return")
    lengths = [e.value for e in acc.Scalars("charts/episodic_length")]
    assert len(returns) == ck["episode"]["count"] > 0
    assert returns[-1].value == pytest.approx(ck["episode"]["last_return"])
    assert [e.step for e in returns][-1] == sum(lengths) == 40 - ck["episode"]["env"]["episode"][1]


# ---- the Atari learners ----
ATARI_EVAL = {"eval/return", "eval/length", "eval/return_std", "eval/greedy_return_mean",
              "eval/greedy_return_std", "eval/greedy_length_mean", "eval/wall_s"}
ATARI_LOSSES = {"cnn-airl": {"disc_loss", "reward_mean", "q_loss", "actor_loss", "entropy",
                             "alpha"}}
ATARI_LOSSES["meirl"] = ATARI_LOSSES["cnn-airl"] | {"wm_loss", "image_nll", "cont_nll", "kl",
                                                    "prior_grad_norm"}
GAME_STEPS = 20  # each training game ends here (a TimeLimit): the tiny run's 48 steps hold two


def atari_run(run: Path, learner: str, method: str, monkeypatch, *flags) -> None:
    """The tiny preset (48 steps, updates from step 16, one evaluation at the end) of the teaching
    file or the engine, on games cut at GAME_STEPS."""
    import gymnasium

    import atari_env
    import meirl_atari as ma
    from test_meirl_atari import av, write_demos

    monkeypatch.setattr(ma, "make_env", lambda game, seed: gymnasium.wrappers.TimeLimit(
        atari_env.make_env(game, seed), GAME_STEPS))
    argv = ["--preset", "tiny", "--demo-dir", str(write_demos(run.parent / "demos")),
            "--num-expert-trajs", "2", "--run-dir", str(run), *flags]
    if learner == "engine":
        assert av.cli(argv + ["--method", method]) == 0
    else:
        assert ma.cli(argv) == 0


@pytest.mark.parametrize("learner, method", [("meirl_atari", "meirl"), ("engine", "cnn-airl")])
def test_atari_tags_are_the_same_set(learner, method, tmp_path, monkeypatch):
    import csv

    run = tmp_path / "run"
    atari_run(run, learner, method, monkeypatch)
    acc = events(run)
    losses = {f"losses/{name}" for name in ATARI_LOSSES[method]}
    assert set(acc.Tags()["scalars"]) == CHARTS | ATARI_EVAL | losses
    for tag in ("losses/q_loss", "charts/SPS", "eval/return"):
        assert [e.step for e in acc.Scalars(tag)] == [48], tag
    with open(run / "eval.csv", newline="") as f:
        (row,) = csv.DictReader(f)
    assert acc.Scalars("eval/return")[0].value == pytest.approx(float(row["return_mean"]))
    assert acc.Scalars("eval/length")[0].value == pytest.approx(float(row["length_mean"]))
    # every finished training game at the step it ended, with the game's score
    returns = acc.Scalars("charts/episodic_return")
    assert [e.step for e in returns] == [GAME_STEPS, 2 * GAME_STEPS]
    assert [e.value for e in acc.Scalars("charts/episodic_length")] == [GAME_STEPS] * 2
    with open(run / "progress.csv", newline="") as f:
        last = list(csv.DictReader(f))[-1]
    assert returns[-1].value == pytest.approx(float(last["episode_return"]))
    text = hyperparameter_text(acc)
    assert text.startswith("|param|value|\n|-|-|\n") and "|game|SpaceInvaders|" in text
    assert f"|run_dir|{run}|" in text and (learner != "engine" or "|method|cnn-airl|" in text)


def test_a_tag_outside_the_set_is_caught():
    """Planted failure for the check above."""
    assert outside_the_set(["eval/return", "eval/return_mean", "losses/q/1", "train/x"]) == [
        "eval/return_mean", "losses/q/1", "train/x"]


def test_tensorboard_logging_changes_no_number(tmp_path, monkeypatch):
    """Losses logged at every step give the same checkpoint as the default interval: logging
    draws no random number and moves no tensor."""
    import hashlib

    from test_meirl_mujoco_golden import digest

    def run_digest(name):
        vm.main(tiny_args(tmp_path / name, total_timesteps=40, checkpoint_every=20,
                          final_eval_episodes=0))
        ck = torch.load(tmp_path / name / "checkpoint.pt", weights_only=False)
        h = hashlib.sha256()
        digest({k: ck[k] for k in ("actor", "qf1", "reward_net", "model", "rb", "np_rng",
                                   "torch_rng")}, h)
        return h.hexdigest()

    quiet = run_digest("quiet")
    monkeypatch.setattr(rf, "SCALARS_EVERY", 1)
    assert run_digest("every_step") == quiet


# ---- --track (wandb) and --capture-video ----
def opengl() -> bool:
    """Whether MuJoCo renders a frame here (video.py picks osmesa without a display)."""
    import video

    return video.can_render("InvertedPendulum-v4")


def wandb_missing() -> bool:
    import importlib.util

    return importlib.util.find_spec("wandb") is None


def engine_cli(run, *flags) -> list[str]:
    """The command line of a tiny engine run (test_meirl_mujoco_golden's sizes)."""
    from test_meirl_mujoco_resume import cli_flags

    args = tiny_args(run, total_timesteps=40, checkpoint_every=20, final_eval_episodes=0)
    return [sys.executable, str(ROOT / "variants" / "mujoco_variants.py"), *cli_flags(args),
            *flags]


@pytest.mark.skipif(wandb_missing(), reason="wandb is an optional dependency: pip install wandb")
def test_track_writes_an_offline_wandb_run_in_the_run_folder(tmp_path):
    """--track with WANDB_MODE=offline: wandb's run sits in run_dir/wandb, its config the run's
    arguments, the TensorBoard events synced into it; the numbers are those of the run without
    --track."""
    import os
    import subprocess

    env = os.environ | {"WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    for name, flags in (("plain", ()), ("tracked", ("--track", "--wandb-project-name", "t"))):
        out = subprocess.run(engine_cli(tmp_path / name, *flags), capture_output=True, text=True,
                             cwd=ROOT, env=env, timeout=600)
        assert out.returncode == 0, out.stderr
    (offline,) = (tmp_path / "tracked" / "wandb").glob("offline-run-*")
    (record,) = offline.glob("run-*.wandb")  # wandb's log of the run: config, history, ...
    data = record.read_bytes()
    for text in (b"InvertedPendulum-v4", b"total_timesteps", b"eval/return",
                 b"charts/episodic_return"):
        assert text in data, text
    assert not (tmp_path / "plain" / "wandb").exists()  # planted contrast: no --track, no wandb
    ck = [torch.load(tmp_path / n / "checkpoint.pt", weights_only=False) for n in ("plain",
                                                                                   "tracked")]
    for key in ("actor", "qf1", "reward_net", "model"):
        assert all(torch.equal(a, b) for a, b in zip(ck[0][key].values(), ck[1][key].values()))


@pytest.mark.parametrize("module", [mm, vm], ids=["meirl_mujoco", "engine"])
def test_track_without_wandb_is_one_line_and_writes_nothing(module, tmp_path, capsys,
                                                            monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb fails as if not installed
    argv = ["--env-id", "InvertedPendulum-v4", "--demo-path", str(DEMO), "--run-dir",
            str(tmp_path / "run"), "--track"]
    assert rf.run_cli(module.main, module.Args, argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--track needs wandb" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(not opengl(), reason="no OpenGL for MuJoCo (apt install libosmesa6)")
def test_capture_video_writes_gifs_and_changes_no_number(tmp_path):
    """Each evaluation's first episode as a GIF; eval.csv is the run's without --capture-video
    (the recorded episode is the unrecorded one), and a resume may drop the flag."""
    import csv

    import imageio.v2 as imageio

    def rows(run):
        with open(run / "eval.csv", newline="") as f:
            return [{k: v for k, v in r.items() if k not in ("sps", "wall_s")}
                    for r in csv.DictReader(f)]

    vm.main(tiny_args(tmp_path / "plain", total_timesteps=40, checkpoint_every=20,
                      final_eval_episodes=0))
    vm.main(tiny_args(tmp_path / "video", total_timesteps=40, checkpoint_every=20,
                      final_eval_episodes=0, capture_video=True))
    gifs = sorted(p.name for p in (tmp_path / "video" / "videos").iterdir())
    assert gifs == ["step_20.gif", "step_40.gif"]
    frames = imageio.mimread(tmp_path / "video" / "videos" / "step_40.gif")
    assert len(frames) >= 1 and frames[0].shape[:2] == (160, 160)
    assert rows(tmp_path / "video") == rows(tmp_path / "plain")
    vm.main(tiny_args(tmp_path / "video", total_timesteps=60, checkpoint_every=20,
                      final_eval_episodes=0, resume=True))
    assert len(list((tmp_path / "video" / "videos").iterdir())) == 2


@pytest.mark.skipif(not opengl(), reason="no OpenGL for MuJoCo (apt install libosmesa6)")
def test_a_recorded_episode_has_the_unrecorded_return(tmp_path):
    """Rendering reads the simulation and never steps it: the same seed gives the same episode on
    the noisy task, recorded or not; another seed gives another (planted contrast)."""
    import numpy as np

    import mujoco_demos as md
    import video

    env = md.make_env("Hopper-v4", 0.5)
    torch.manual_seed(0)
    actor = md.Actor(env.observation_space.shape[0], env.action_space.shape[0],
                     env.action_space.low, env.action_space.high, hidden=8)
    args = vm.Args(env_id="Hopper-v4")
    rec = video.recorded_episode(args, actor.act, 7, tmp_path / "v.gif")
    (plain,) = md.policy_episodes(env, actor.act, 1, 7)
    (other,) = md.policy_episodes(env, actor.act, 1, 8)
    assert rec["return"] == plain["return"] and np.array_equal(rec["obs"], plain["obs"])
    assert other["return"] != plain["return"]
    assert (tmp_path / "v.gif").stat().st_size > 0


def test_capture_video_where_rendering_fails_is_one_line_before_training(tmp_path):
    """A display that no X server answers, and no MUJOCO_GL: no backend renders."""
    import os
    import subprocess

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env["DISPLAY"] = ":99"
    out = subprocess.run(engine_cli(tmp_path / "run", "--capture-video"), capture_output=True,
                         text=True, cwd=ROOT, env=env, timeout=300)
    err = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert out.returncode == 2 and len(err) == 1 and "rendering failed" in err[0], out.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.skipif(wandb_missing(), reason="wandb is not installed (pip install wandb)")
@pytest.mark.parametrize("learner, method", [("meirl_atari", "meirl"), ("engine", "cnn-airl")])
def test_atari_track_writes_an_offline_wandb_run(learner, method, tmp_path, monkeypatch):
    """--track on the Atari learners: wandb's offline run in run_dir/wandb holds the run's
    arguments and the TensorBoard tags; without --track there is none (the planted contrast)."""
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    atari_run(tmp_path / "tracked", learner, method, monkeypatch, "--track")
    atari_run(tmp_path / "plain", learner, method, monkeypatch)
    (offline,) = (tmp_path / "tracked" / "wandb").glob("offline-run-*")
    (record,) = offline.glob("run-*.wandb")
    data = record.read_bytes()
    for text in (b"total_timesteps", b"eval/return", b"charts/SPS"):
        assert text in data, text
    assert not (tmp_path / "plain" / "wandb").exists()


def test_atari_track_without_wandb_is_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    import meirl_atari as ma

    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb fails as if not installed
    assert ma.cli(["--preset", "tiny", "--run-dir", str(tmp_path / "run"), "--track"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--track needs wandb" in err
    assert list(tmp_path.iterdir()) == []

