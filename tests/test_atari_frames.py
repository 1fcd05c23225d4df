"""The Atari observation pipeline: 4 frames per agent step, the last two max-pooled, sticky actions
kept; demonstrations recorded through another pipeline are refused."""

import gymnasium as gym
import numpy as np
import pytest

import atari_env
import atari_nets as an
import meirl_atari as ma
from test_meirl_atari import one_line_error, write_demos


def test_observation_is_the_max_of_the_last_two_raw_frames():
    env = atari_env.make_env("SpaceInvaders", 0)
    raw = gym.make("ALE/SpaceInvaders-v5", obs_type="grayscale", frameskip=1)
    assert env.unwrapped.ale.getFloat("repeat_action_probability") == pytest.approx(0.25)
    obs, _ = env.reset(seed=3)
    frame, _ = raw.reset(seed=3)  # the same seed draws the same sticky actions
    np.testing.assert_array_equal(obs, frame)
    rng = np.random.default_rng(0)
    pooled_differs = 0
    for _ in range(60):
        a = int(rng.integers(6))
        obs, r, term, trunc, _ = env.step(a)
        frames, total = [], 0.0
        for _ in range(4):
            frame, rr, term_raw, trunc_raw, _ = raw.step(a)
            frames.append(frame)
            total += rr
        np.testing.assert_array_equal(obs, np.maximum(frames[-2], frames[-1]))
        assert r == total and (term, trunc) == (term_raw, trunc_raw)
        pooled_differs += int((obs != frames[-1]).any())
    # SpaceInvaders draws objects on alternate frames: the last frame alone misses some of them
    assert pooled_differs > 10
    env.close()
    raw.close()


class BlinkingEnv(gym.Env):
    """Frame n shows a projectile pixel only when n is odd, the pattern of SpaceInvaders' bolts."""

    observation_space = gym.spaces.Box(0, 255, (210, 160), np.uint8)
    action_space = gym.spaces.Discrete(2)
    _frameskip = 1

    def reset(self, *, seed=None, options=None):
        self.n = 0
        return self.frame(), {}

    def frame(self):
        f = np.zeros((210, 160), np.uint8)
        f[100, 80] = 255 * (self.n % 2)
        return f

    def step(self, action):
        self.n += 1
        return self.frame(), 0.0, False, False, {}


def test_a_projectile_drawn_on_odd_frames_is_seen_on_every_step():
    env = atari_env.MaxPoolFrameSkip(BlinkingEnv(), 4)
    env.reset()
    seen = [env.step(0)[0][100, 80] for _ in range(10)]
    assert seen == [255] * 10
    # and it survives the 64x64 resize as a brighter cell than the empty background
    assert ma.preprocess(env.step(0)[0]).max() > 0
    # planted failure: keeping the last of 4 frames (frame 4k, even) never shows it
    inner = BlinkingEnv()
    inner.reset()
    last_only = [[inner.step(0)[0] for _ in range(4)][-1][100, 80] for _ in range(10)]
    assert last_only == [0] * 10


def test_the_wrapper_refuses_an_env_that_already_skips_frames():
    with pytest.raises(ValueError):
        atari_env.MaxPoolFrameSkip(gym.make("ALE/SpaceInvaders-v5"), 4)


def test_demonstrations_of_another_pipeline_are_refused(tmp_path, capsys):
    other = write_demos(tmp_path / "other", pipeline="ALE v5 frameskip 4, last frame only")
    unnamed = write_demos(tmp_path / "unnamed", pipeline=None)
    for d in (other, unnamed):
        with pytest.raises(ma.UsageError, match="observation pipeline"):
            an.load_demos(d, "SpaceInvaders", 6, 2)
    assert an.load_demos(write_demos(tmp_path / "ours"), "SpaceInvaders", 6, 2).size == 62
    old = other
    err = one_line_error(capsys, ["--preset", "tiny", "--demo-dir", str(old),
                                  "--num-expert-trajs", "2", "--run-dir", str(tmp_path / "run")])
    assert "observation pipeline" in err and not (tmp_path / "run").exists()
