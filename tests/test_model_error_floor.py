"""scripts/model_error_floor.py: the simulator put back in an observed state steps where the real
env stepped, the floor's arithmetic against hand values, and a smoke run on a tiny checkpoint."""

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
sys.path.insert(0, str(ROOT / "tests"))

import model_error_floor as mef  # noqa: E402
import mujoco_demos as md  # noqa: E402
from runfiles import UsageError  # noqa: E402


def real_transitions(env_id, steps=40, seed=3):
    """(obs, action, next_obs) of a noise-free env under small random actions (the pendulum stays
    up)."""
    env = md.make_env(env_id, 0.0)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        a = 0.2 * rng.uniform(env.action_space.low, env.action_space.high)
        nxt, _, term, trunc, _ = env.step(a)
        out.append((obs, a, nxt))
        if term or trunc:
            break
        obs = nxt
    return env, out


@pytest.mark.parametrize("env_id", ["Hopper-v4", "InvertedPendulum-v4"])
def test_the_simulator_put_back_in_an_observed_state_steps_as_the_env_did(env_id):
    env, rows = real_transitions(env_id)
    nq = env.unwrapped.model.nq
    rng = np.random.default_rng(0)
    checked = 0
    for obs, a, nxt in rows:
        state = mef.state_from_obs(env_id, obs.astype(np.float64), nq)
        if state is None:
            continue
        sims = mef.simulate_next(env, *state, a, 0.0, 2, rng)
        np.testing.assert_allclose(sims, np.stack([nxt, nxt]), atol=1e-5)
        checked += 1
    assert checked >= 5
    # planted failure: a state off by 0.1 in one joint does not step to the recorded next state
    obs, a, nxt = next(r for r in rows
                       if mef.state_from_obs(env_id, r[0].astype(np.float64), nq) is not None)
    qpos, qvel = mef.state_from_obs(env_id, obs.astype(np.float64), nq)
    qpos = qpos.copy()
    qpos[-1] += 0.1
    assert np.abs(mef.simulate_next(env, qpos, qvel, a, 0.0, 2, rng) - nxt).max() > 1e-3


def test_clipped_velocities_and_other_tasks_are_refused():
    obs = np.zeros(17)
    obs[12] = 10.0  # Walker2d clips its velocities at 10: the true one is unknown
    assert mef.state_from_obs("Walker2d-v4", obs, 9) is None
    assert mef.state_from_obs("Walker2d-v4", np.zeros(17), 9) is not None
    with pytest.raises(UsageError, match="does not determine"):
        mef.state_from_obs("InvertedDoublePendulum-v4", np.zeros(11), 3)


def test_floor_stats_hand_values():
    # two rows, two draws of one coordinate: variances (ddof 1) 2 and 0, so the floor is 1; the
    # observed s' are 1 and 4 against simulated means 2 and 4
    sims = np.array([[[1.0], [3.0]], [[4.0], [4.0]]])
    stats = mef.floor_stats(sims, np.array([[1.0], [4.0]]))
    assert stats == {"floor": 1.0, "observed_vs_sim_mean": 0.5}


@pytest.mark.parametrize("script", ["meirl_mujoco", "mujoco_variants"])
def test_a_tiny_run_gets_a_row(tmp_path, capsys, script):
    import meirl_mujoco as mm
    import variants.mujoco_variants as vm
    from test_meirl_mujoco import make_demo, teaching_args, tiny_args

    demo = make_demo(tmp_path)
    run = tmp_path / "run"
    if script == "meirl_mujoco":  # its args.json lacks the engine's --model-hidden, --holdout-every
        mm.main(teaching_args(demo, run, total_timesteps=60))
    else:
        vm.main(tiny_args(demo, run, total_timesteps=60, holdout_every=2))
    assert mef.main(mef.Cli(run_dirs=[run], rows=5, draws=4)) == 0
    row = capsys.readouterr().out.splitlines()[-1].split("|")
    assert row[2].strip() == "60" and row[3].strip() == "5 (0)"
    floor, observed = float(row[4]), float(row[5])
    assert floor > 0 and observed > 0  # InvertedPendulum's noise moves the cart
    assert mef.run_cli(mef.main, mef.Cli, [str(tmp_path / "missing")]) == 2
    assert capsys.readouterr().err.count("\n") == 1
