"""scripts/render_policy.py: the GIF shows the run's own evaluation episode, side by side per run;
a wrong command line changes nothing. Rendering needs OpenGL (MuJoCo's osmesa backend on a
machine without a display, Debian's libosmesa6): the rendering tests skip where there is none."""

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import render_policy as rp  # noqa: E402
import video  # noqa: E402  (picks OSMesa without a display before MuJoCo renders)

RUNS = ROOT / "results/reproduce/deterministic_main/runs/std0/Hopper-v4/n1000/Ours"


needs_gl = pytest.mark.skipif(not video.can_render("Hopper-v4"),
                              reason="no OpenGL for MuJoCo (apt install libosmesa6)")


def test_refusals_leave_everything_as_it_was(tmp_path, capsys):
    kept = tmp_path / "kept.gif"
    kept.write_bytes(b"kept")
    run = str(RUNS / "seed0")
    for argv in ([str(tmp_path), "--out", str(tmp_path / "a.gif")],
                 [run, "--out", str(kept)],
                 [run, "--out", str(tmp_path / "a.png")],
                 [run, "--out", str(tmp_path / "a.gif"), "--every", "0"],
                 [run, "--out", str(tmp_path / "a.gif"), "--size", "-1"],
                 [run, "--out", str(tmp_path / "a.gif"), "--episode", "-1"]):
        assert rp.run_cli(rp.main, rp.Cli, argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error"), (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.gif"]
    assert kept.read_bytes() == b"kept"


def test_the_frame_recorder_is_the_one_of_video_py():
    """render_policy and the engine's --capture-video record frames with the same code."""
    assert rp.FrameRecorder is video.FrameRecorder and rp.render_env is video.render_env
    assert rp.save_gif is video.save_gif


def test_side_by_side_holds_a_finished_clip_on_its_last_frame():
    a = [np.full((2, 2, 3), v, np.uint8) for v in (1, 2, 3)]
    b = [np.full((2, 2, 3), 9, np.uint8)]
    frames = rp.side_by_side([a, b])
    assert len(frames) == 3 and frames[0].shape == (2, 4, 3)
    assert [int(f[0, 0, 0]) for f in frames] == [1, 2, 3]
    assert [int(f[0, 3, 0]) for f in frames] == [9, 9, 9]


@needs_gl
def test_the_rendered_episode_is_the_evaluation_episode():
    """Rendering does not change the episode: its return and length are those of the same
    evaluation episode played without a renderer."""
    import meirl_mujoco as mm
    import mujoco_demos as md

    cli = rp.Cli(runs=(RUNS / "seed0",), out=Path("unused.gif"), episode=1, every=50, size=16)
    frames, line = rp.played(RUNS / "seed0", cli)
    args = rp.vm.stored_args(RUNS / "seed0")
    env = md.make_env(args.env_id, args.noise_std, args.noise_mode)
    actor, _ = rp.final_actor(RUNS / "seed0", env)
    ep = md.policy_episodes(env, actor.act, 2, mm.EVAL_SEED_BASE)[1]
    assert f"return {ep['return']:.1f} over {len(ep['rew'])} steps" in line
    assert len(frames) == 1 + len(ep["rew"]) // 50 and frames[0].shape == (16, 16, 3)
    assert len({f.tobytes() for f in frames}) > 1, "the hopper moves"


@needs_gl
def test_two_runs_make_one_gif_side_by_side(tmp_path, capsys):
    import imageio.v2 as imageio

    out = tmp_path / "two.gif"
    argv = [str(RUNS / "seed0"), str(RUNS / "seed5"), "--out", str(out), "--every", "25",
            "--size", "16", "--max-steps", "100"]
    assert rp.run_cli(rp.main, rp.Cli, argv) == 0
    frames = imageio.mimread(out)
    assert len(frames) == 5 and frames[0].shape[:2] == (16, 32)
    assert capsys.readouterr().out.count("policy at step 100000") == 2


EXIT_SCRIPT = """import sys; sys.path.insert(0, sys.argv[1])
import video
env = video.rendering_env("Hopper-v4", 8)
env.reset(seed=0); env.render()
video.close_rendering(env) if sys.argv[2] == "close_rendering" else env.close()
"""


@needs_gl
def test_a_process_that_rendered_exits_without_a_traceback(tmp_path):
    """close_rendering frees MuJoCo's OpenGL context before the interpreter's exit; env.close()
    alone (the planted contrast) leaves it to a __del__ that prints a traceback at exit."""
    import subprocess

    script = tmp_path / "render_once.py"
    script.write_text(EXIT_SCRIPT)

    def stderr(how):
        r = subprocess.run([sys.executable, str(script), str(ROOT), how], capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        return r.stderr

    assert "Exception ignored" not in stderr("close_rendering")
    assert "Exception ignored" in stderr("close")
