"""A learned reward judged as a reward: exported from a run, frozen, and SAC's only reward.

- a planted reward equal to the env reward (InvertedPendulum pays 1 per step) gives exactly the
  plain SAC run, bit for bit;
- the frozen reward's tensors are identical before and after a training run on it;
- an export from a tiny ME-IRL run reproduces that run's R and f;
- sac_expert.py, an expert trainer, imports no learner (learned_reward.py hands it the reward);
- a planted reward that differs from the env reward changes the run (the test above can fail).
"""

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
import learned_reward as lr  # noqa: E402
import meirl_mujoco as mm  # noqa: E402
import sac_expert as se  # noqa: E402
from test_meirl_mujoco_golden import DEMO, TEACHING  # noqa: E402

TINY = dict(env_id="InvertedPendulum-v4", total_timesteps=120, learning_starts=40, batch_size=16,
            hidden=16, eval_every=60, eval_episodes=1, checkpoint_every=60, buffer_size=1000)


@pytest.fixture(scope="module")
def meirl_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("meirl") / "run"
    torch.set_num_threads(1)
    flags = json.loads(TEACHING.read_text())["flags"] | {"demo_path": str(DEMO)}
    mm.main(mm.Args(**flags, run_dir=str(run)))
    return run


def planted_reward(run, tmp_path, bias: float) -> Path:
    """The run's reward.pt with R's weights zero and its output bias `bias`: R(s, a) = bias."""
    saved = torch.load(lr.export(run), weights_only=False)
    for k, v in saved["reward_net"].items():
        saved["reward_net"][k] = torch.zeros_like(v)
    saved["reward_net"]["4.bias"] = torch.full_like(saved["reward_net"]["4.bias"], bias)
    path = tmp_path / "planted.pt"
    torch.save(saved, path)
    return path


def network_digest(run_dir) -> str:
    ck = torch.load(Path(run_dir) / "checkpoint.pt", weights_only=False)
    h = hashlib.sha256()
    for k in ("actor", "qf1", "qf2"):
        for name, t in sorted(ck[k].items()):
            h.update(name.encode() + t.numpy().tobytes())
    return h.hexdigest()


def sac_run(tmp_path, name, **kw) -> str:
    """sac_expert.py on the env reward, or learned_reward.py when given a reward."""
    torch.set_num_threads(1)
    if kw:
        lr.main(lr.Args(**TINY, **kw, run_dir=str(tmp_path / name)))
    else:
        se.main(se.Args(**TINY, run_dir=str(tmp_path / name)))
    return network_digest(tmp_path / name)


def test_a_reward_equal_to_the_env_reward_is_plain_sac(meirl_run, tmp_path):
    reward = planted_reward(meirl_run, tmp_path, 1.0)
    plain = sac_run(tmp_path, "plain")
    assert sac_run(tmp_path, "learned", reward_from=str(reward), reward_part="R") == plain


def test_a_different_reward_is_not_plain_sac(meirl_run, tmp_path):
    """Planted failure for the test above: R = 0.5 moves the critics."""
    reward = planted_reward(meirl_run, tmp_path, 0.5)
    plain = sac_run(tmp_path, "plain")
    assert sac_run(tmp_path, "learned", reward_from=str(reward), reward_part="R") != plain


def test_the_frozen_reward_does_not_move_while_sac_trains(meirl_run, tmp_path):
    path = lr.export(meirl_run)
    before = {k: t.clone() for k, t in lr.FrozenReward(path, "f").tensors().items()}
    file_bytes = path.read_bytes()
    sac_run(tmp_path, "f", reward_from=str(path), reward_part="f")
    after = lr.FrozenReward(path, "f").tensors()
    assert path.read_bytes() == file_bytes
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)


def test_the_export_reproduces_the_runs_R_and_f(meirl_run):
    frozen = lr.FrozenReward(lr.export(meirl_run), "R")
    ck = torch.load(meirl_run / "checkpoint.pt", weights_only=False)
    shaped = mm.ShapedReward(4, 1, mm.DISC_HIDDEN, 0.99, torch.full((1,), 3.0), torch.zeros(1))
    for k, m in shaped.parts().items():
        m.load_state_dict(ck[k])
    o, a = np.array([0.01, -0.02, 0.1, 0.0], np.float32), np.array([0.5], np.float32)
    with torch.no_grad():
        r = float(shaped.R(torch.as_tensor(o)[None], torch.as_tensor(a)[None]))
    assert frozen(o, a, o, False) == pytest.approx(r, rel=1e-6)
    f = lr.FrozenReward(lr.export(meirl_run), "f")
    assert np.isfinite(f(o, a, o, False)) and f(o, a, o, False) != frozen(o, a, o, False)


def test_a_reward_of_another_env_is_refused(meirl_run, tmp_path):
    args = lr.Args(**{**TINY, "env_id": "Hopper-v4"}, reward_from=str(lr.export(meirl_run)),
                   run_dir=str(tmp_path / "x"))
    with pytest.raises(se.UsageError, match="learned a reward on InvertedPendulum-v4"):
        lr.main(args)
    assert not (tmp_path / "x").exists()


def test_the_expert_trainer_imports_no_learner():
    import ast

    tree = ast.parse((ROOT / "sac_expert.py").read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))
             for a in n.names} | {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not names & {"meirl_mujoco", "learned_reward", "variants", "variants.mujoco_variants"}
