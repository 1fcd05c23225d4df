"""Stochastic-dynamics wrapper, expert tooling, demonstration format and cache, SAC expert
resume."""

import csv
import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

import mujoco_demos as md
import sac_expert
from conftest import ROOT


class RecordExecuted(gym.Wrapper):
    """Sits under the noise wrapper and records the action the simulator really executed."""

    def step(self, action):
        self.executed = np.array(action, dtype=np.float64)
        return self.env.step(action)


def noisy(env_id, std, mode="action"):
    inner = RecordExecuted(gym.make(env_id))
    return md.GaussianDynamicsNoise(inner, std, mode), inner


def test_action_noise_statistics_and_clipping():
    env, inner = noisy("Hopper-v4", 0.5)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    noise, n_steps = [], 0
    while n_steps < 3000:
        chosen = rng.uniform(-0.5, 0.5, size=3)
        _, _, term, trunc, _ = env.step(chosen)
        noise.append(env.last_noise)
        # executed = clip(chosen + eps) exactly, eps being the pre-clipping noise
        np.testing.assert_allclose(inner.executed, np.clip(chosen + env.last_noise, -1, 1))
        n_steps += 1
        if term or trunc:
            env.reset()
    noise = np.asarray(noise)
    assert abs(noise.mean()) < 0.03
    assert abs(noise.std() - 0.5) < 0.02


def test_same_seed_same_noise_different_seed_different():
    def noises(seed):
        env, _ = noisy("InvertedPendulum-v4", 0.5)
        env.reset(seed=seed)
        out = []
        for _ in range(20):
            obs, _, term, trunc, _ = env.step(np.zeros(1))
            out.append(env.last_noise.copy())
            if term or trunc:
                env.reset()
        return np.concatenate(out)

    np.testing.assert_array_equal(noises(7), noises(7))
    assert not np.allclose(noises(7), noises(8))


@pytest.mark.parametrize("mode", ["action", "state"])
def test_zero_std_adds_nothing(mode):
    plain = gym.make("Hopper-v4")
    env, _ = noisy("Hopper-v4", 0.0, mode)
    o1, _ = plain.reset(seed=5)
    o2, _ = env.reset(seed=5)
    a = np.array([0.3, -0.2, 0.1])
    for _ in range(30):
        o1, r1, *_ = plain.step(a)
        o2, r2, *_ = env.step(a)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2
    assert env.last_noise is None


def test_state_mode_perturbs_velocities_but_not_the_action():
    env, inner = noisy("Hopper-v4", 0.5, "state")
    env.reset(seed=1)
    a = np.array([0.9, -0.9, 0.5])
    obs, *_ = env.step(a)
    np.testing.assert_array_equal(inner.executed, a)
    assert env.last_noise.shape == env.unwrapped.data.qvel.shape
    np.testing.assert_allclose(obs, env.unwrapped._get_obs())


@pytest.mark.parametrize("std,mode", [(-0.1, "action"), (float("nan"), "action"), (0.5, "obs")])
def test_bad_noise_arguments(std, mode):
    with pytest.raises(md.DemoError):
        md.make_env("Hopper-v4", std, mode)


def test_unknown_env_id():
    with pytest.raises(md.DemoError, match="unknown env id"):
        md.make_env("Hopper-v9")


@pytest.fixture
def tiny_expert(tmp_path, monkeypatch):
    """A randomly initialised actor shipped as the InvertedPendulum expert in a private dir."""
    monkeypatch.setattr(md, "EXPERT_DIR", tmp_path / "experts")
    monkeypatch.setattr(md, "MANIFEST", tmp_path / "experts" / "manifest.json")
    monkeypatch.setattr(md, "DEMO_DIR", tmp_path / "demos")
    torch.manual_seed(0)
    env = md.make_env("InvertedPendulum-v4", 0.5)
    actor = md.Actor(4, 1, env.action_space.low, env.action_space.high, hidden=16)
    path = md.EXPERT_DIR / md.expert_filename("InvertedPendulum-v4", 0.5)
    md.save_actor(actor, path, {"eval_return_mean": 1.0})
    return path


def test_collect_round_trip_and_cache(tiny_expert):
    demos = md.get_demonstrations("InvertedPendulum-v4", 0.5, num_trajs=3, seed=11)
    n = len(demos["observations"])
    assert demos["observations"].shape == (n, 4) and demos["actions"].shape == (n, 1)
    assert demos["observations"].dtype == np.float32
    assert demos["terminated"].dtype == bool and demos["truncated"].dtype == bool
    starts = demos["episode_starts"]
    assert len(starts) == 3 and starts[0] == 0
    ends = np.flatnonzero(demos["terminated"] | demos["truncated"])
    np.testing.assert_array_equal(starts[1:], ends[:-1] + 1)
    # consecutive transitions chain: s'_t == s_{t+1} inside an episode
    inside = np.setdiff1d(np.arange(n - 1), ends)
    np.testing.assert_array_equal(demos["next_observations"][inside],
                                  demos["observations"][inside + 1])
    ret = [demos["rewards"][s:e + 1].sum() for s, e in zip(starts, ends)]
    np.testing.assert_allclose(ret, demos["episode_returns"], rtol=1e-5)
    meta = demos["meta"]
    assert (meta["env_id"] == "InvertedPendulum-v4" and meta["noise_std"] == 0.5
            and meta["seed"] == 11)
    assert "gymnasium" in meta["versions"]
    cached = md.demo_path("InvertedPendulum-v4", 0.5, 3, 11)
    mtime = cached.stat().st_mtime_ns
    again = md.get_demonstrations("InvertedPendulum-v4", 0.5, num_trajs=3, seed=11)
    assert cached.stat().st_mtime_ns == mtime  # served from the cache, not re-collected
    np.testing.assert_array_equal(again["observations"], demos["observations"])


def test_collection_is_reproducible(tiny_expert, tmp_path):
    a = md.collect_demos("InvertedPendulum-v4", 0.5, 2, 4, out=tmp_path / "a.npz", progress=False)
    b = md.collect_demos("InvertedPendulum-v4", 0.5, 2, 4, out=tmp_path / "b.npz", progress=False)
    np.testing.assert_array_equal(md.load_demos(a)["observations"],
                                  md.load_demos(b)["observations"])


def test_missing_expert_is_a_clear_error(tiny_expert):
    with pytest.raises(md.DemoError, match="no shipped expert"):
        md.get_demonstrations("InvertedPendulum-v4", 0.3, num_trajs=2)


def _write_variant(src, dst, **changes):
    with np.load(src) as f:
        data = {k: f[k] for k in f.files}
    meta = json.loads(str(data["meta"]))
    meta.update(changes.pop("meta", {}))
    data["meta"] = np.array(json.dumps(meta))
    for k, v in changes.items():
        if v is None:
            data.pop(k)
        else:
            data[k] = v
    np.savez(dst, **data)
    return dst


def test_loader_rejects_mismatches(tiny_expert, tmp_path):
    good = md.collect_demos("InvertedPendulum-v4", 0.5, 2, 0, out=tmp_path / "good.npz",
                            progress=False)
    data = md.load_demos(good)
    with pytest.raises(md.DemoError, match="not Hopper-v4"):
        md.load_demos(good, env_id="Hopper-v4")
    with pytest.raises(md.DemoError, match="noise std"):
        md.load_demos(good, env_id="InvertedPendulum-v4", noise_std=0.0)
    with pytest.raises(md.DemoError, match="observation dim"):
        md.load_demos(good, obs_dim=11)
    with pytest.raises(md.DemoError, match="action dim"):
        md.load_demos(good, act_dim=3)
    obs = data["observations"].copy()
    obs[3, 1] = np.nan
    with pytest.raises(md.DemoError, match="NaN"):
        md.load_demos(_write_variant(good, tmp_path / "nan.npz", observations=obs))
    with pytest.raises(md.DemoError, match="lacks arrays: actions"):
        md.load_demos(_write_variant(good, tmp_path / "noact.npz", actions=None))
    with pytest.raises(md.DemoError, match="rows"):
        md.load_demos(_write_variant(good, tmp_path / "short.npz", actions=data["actions"][:-1]))
    with pytest.raises(md.DemoError, match="dtype"):
        md.load_demos(
            _write_variant(good, tmp_path / "int.npz", actions=data["actions"].astype(np.int64)))
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"this is not a zip file")
    with pytest.raises(md.DemoError, match="not a readable"):
        md.load_demos(corrupt)
    with pytest.raises(md.DemoError, match="not found"):
        md.load_demos(tmp_path / "absent.npz")


def test_cli_errors_are_one_line():
    out = subprocess.run([sys.executable, "mujoco_demos.py", "collect", "--env-id", "Pong-v4"],
                         cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "unknown env id" in out.stderr


def test_shipped_experts_match_manifest():
    manifest = md.read_manifest()
    for name, entry in manifest.items():
        assert (md.EXPERT_DIR / name).is_file(), name
        for key in ("env_id", "noise_std", "trained_steps", "seed", "eval_return_mean",
                    "eval_return_std", "eval_episodes", "train_command", "eval_command"):
            assert key in entry, (name, key)
        assert entry["eval_episodes"] >= 50
        actor, meta = md.load_actor(md.EXPERT_DIR / name)
        env = md.make_env(entry["env_id"], entry["noise_std"])
        assert actor.obs_dim == env.observation_space.shape[0]
        assert actor.act_dim == env.action_space.shape[0]
        assert meta["eval_return_mean"] == entry["eval_return_mean"]


def _sac_args(run_dir, steps, resume=False):
    return sac_expert.Args(env_id="InvertedPendulum-v4", total_timesteps=steps, learning_starts=100,
                           batch_size=32, hidden=16, eval_every=150, eval_episodes=1,
                           checkpoint_every=150, run_dir=str(run_dir), resume=resume, ship=False)


def test_sac_expert_trains_checkpoints_and_resumes(tmp_path):
    run = tmp_path / "run"
    sac_expert.main(_sac_args(run, 300))
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["step"] == 300 and len(ck["buffer"]["obs"]) == 300
    assert (run / "best_actor.pt").is_file()
    timing = json.loads((run / "timing.json").read_text())
    assert timing["learning_steps"] == 200 and timing["learning_sps"] > 0  # steps 100..299 learn
    with pytest.raises(md.DemoError, match="--resume"):
        sac_expert.main(_sac_args(run, 450))  # never silently overwrites an existing run
    sac_expert.main(_sac_args(run, 450, resume=True))
    ck2 = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck2["step"] == 450 and len(ck2["buffer"]["obs"]) == 450
    np.testing.assert_array_equal(ck2["buffer"]["obs"][:300], ck["buffer"]["obs"])
    rows = list(csv.DictReader(open(run / "progress.csv")))
    assert [int(r["step"]) for r in rows if r["kind"] == "eval"] == [150, 300, 450]
    # this invocation only
    assert json.loads((run / "timing.json").read_text())["learning_steps"] == 150


def test_sac_expert_is_seeded(tmp_path):
    sac_expert.main(_sac_args(tmp_path / "a", 200))
    sac_expert.main(_sac_args(tmp_path / "b", 200))
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    for k in a["actor"]:
        torch.testing.assert_close(a["actor"][k], b["actor"][k], rtol=0, atol=0)


# ---- demonstration cache keyed by the expert's digest ------------------------------------------
def test_cache_is_rebuilt_when_the_expert_changes(tiny_expert, capsys):
    first = md.get_demonstrations("InvertedPendulum-v4", 0.5, num_trajs=2, seed=11)
    assert first["meta"]["expert_sha256"] == md.sha256_file(tiny_expert)
    torch.manual_seed(1)
    other = md.Actor(4, 1, [-3.0], [3.0], hidden=16)  # a newly shipped expert under the same name
    md.save_actor(other, tiny_expert, {"eval_return_mean": 2.0})
    capsys.readouterr()
    again = md.get_demonstrations("InvertedPendulum-v4", 0.5, num_trajs=2, seed=11)
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning")]
    assert len(warnings) == 1 and "rebuilding" in warnings[0] and "another version" in warnings[0]
    assert again["meta"]["expert_sha256"] == md.sha256_file(tiny_expert)
    assert not np.array_equal(again["actions"][:5], first["actions"][:5])


def test_corrupt_cache_is_rebuilt(tiny_expert, capsys):
    md.get_demonstrations("InvertedPendulum-v4", 0.5, num_trajs=2, seed=11)
    cached = md.demo_path("InvertedPendulum-v4", 0.5, 2, 11)
    cached.write_bytes(cached.read_bytes()[:100])
    capsys.readouterr()
    data = md.get_demonstrations("InvertedPendulum-v4", 0.5, num_trajs=2, seed=11)
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning")]
    assert len(warnings) == 1 and "unusable" in warnings[0]
    assert len(data["episode_starts"]) == 2


def test_user_demo_file_from_a_replaced_expert_is_refused(tiny_expert, tmp_path):
    path = md.collect_demos("InvertedPendulum-v4", 0.5, 2, 0, out=tmp_path / "d.npz",
                            progress=False)
    # accepted while the expert is the same
    md.get_demonstrations("InvertedPendulum-v4", 0.5, path=str(path))
    md.save_actor(md.Actor(4, 1, [-3.0], [3.0], hidden=8), tiny_expert, {})
    with pytest.raises(md.DemoError, match="earlier experts/"):
        md.get_demonstrations("InvertedPendulum-v4", 0.5, path=str(path))


# ---- command line: one line, exit 2, nothing changed -------------------------------------------
def run_main(capsys, *argv):
    code = md.main(list(argv))
    out = capsys.readouterr()
    return code, out.err


def test_collect_refuses_an_existing_out_unless_forced(tiny_expert, tmp_path, capsys):
    out = tmp_path / "d.npz"
    assert run_main(capsys, "collect", "--env-id", "InvertedPendulum-v4", "--num-trajs", "3",
                    "--out", str(out))[0] == 0
    before = out.read_bytes()
    code, err = run_main(capsys, "collect", "--env-id", "InvertedPendulum-v4", "--num-trajs", "1",
                         "--out", str(out))
    assert code == 2 and err.count("\n") == 1 and "--force" in err
    assert out.read_bytes() == before
    code, _ = run_main(capsys, "collect", "--env-id", "InvertedPendulum-v4", "--num-trajs", "1",
                       "--out", str(out), "--force")
    assert code == 0 and len(md.load_demos(out)["episode_starts"]) == 1


@pytest.mark.parametrize("argv, message", [
    (["evaluate", "--env-id", "InvertedPendulum-v4", "--episodes", "0"], "--episodes must be >= 1"),
    (["evaluate", "--env-id", "InvertedPendulum-v4", "--seed", "-3"], "--seed"),
    (["collect", "--env-id", "InvertedPendulum-v4", "--num-trajs", "0"], "--num-trajs"),
    (["collect", "--env-id", "InvertedPendulum-v4", "--noise-std", "nan"], "noise std"),
])
def test_meaningless_requests_are_refused(tiny_expert, capsys, argv, message):
    code, err = run_main(capsys, *argv)
    assert code == 2 and err.count("\n") == 1 and message in err


def test_evaluate_runs_the_noise_mode_it_is_given(tiny_expert, capsys):
    actor, _ = md.load_actor(tiny_expert)
    for mode in ("action", "state"):
        assert md.main(["evaluate", "--env-id", "InvertedPendulum-v4", "--noise-std", "3",
                        "--noise-mode", mode, "--episodes", "3", "--expert", str(tiny_expert)]) == 0
        r = md.evaluate_actor(actor, "InvertedPendulum-v4", 3.0, 3, 100_000, mode)
        assert capsys.readouterr().out.strip() == (f"InvertedPendulum-v4 noise 3 ({mode}): return "
                                                   f"{r.mean():.1f} +- {r.std():.1f} over 3 "
                                                   "episodes")
    assert not np.array_equal(
        md.evaluate_actor(actor, "InvertedPendulum-v4", 3.0, 3, 100_000, "action"),
                              md.evaluate_actor(actor, "InvertedPendulum-v4", 3.0, 3, 100_000,
                                                "state"))


def test_bad_expert_files_are_one_line(tiny_expert, tmp_path, capsys):
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(tiny_expert.read_bytes()[:300])
    demos = md.collect_demos("InvertedPendulum-v4", 0.5, 1, 0, out=tmp_path / "d.npz",
                             progress=False)
    hopper = tmp_path / "hopper.pt"
    env = md.make_env("Hopper-v4", 0.5)
    md.save_actor(md.Actor(11, 3, env.action_space.low, env.action_space.high, 8), hopper,
                  {"env_id": "Hopper-v4"})
    cheetah = tmp_path / "cheetah.pt"  # same dims as Walker2d: caught by the recorded env id
    md.save_actor(md.Actor(17, 6, -np.ones(6), np.ones(6), 8), cheetah,
                  {"env_id": "HalfCheetah-v4"})
    for cmd, env_id, expert, message in (
            ("evaluate", "InvertedPendulum-v4", truncated, "not a readable expert"),
            ("evaluate", "InvertedPendulum-v4", demos, "not a readable expert"),
            ("evaluate", "InvertedPendulum-v4", hopper, "trained on Hopper-v4"),
            ("evaluate", "Walker2d-v4", cheetah, "trained on HalfCheetah-v4"),
            ("collect", "InvertedPendulum-v4", hopper, "trained on Hopper-v4")):
        code, err = run_main(capsys, cmd, "--env-id", env_id, "--expert", str(expert),
                             "--episodes" if cmd ==
                             "evaluate" else "--num-trajs", "1",
                             *(["--out", str(tmp_path / "x.npz")] if cmd ==
                                                                  "collect" else []))
        assert code == 2 and err.count("\n") == 1 and message in err, (cmd, expert, err)
    assert not (tmp_path / "x.npz").exists()


def test_collect_out_under_a_file_is_refused(tiny_expert, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    code, err = run_main(capsys, "collect", "--env-id", "InvertedPendulum-v4", "--out",
                         str(f / "d.npz"))
    assert code == 2 and "which is a file" in err
