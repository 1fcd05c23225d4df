"""CleanRL's conventions on the MuJoCo learners: TensorBoard's tags are one set (docs/logging.md)
with the hyper-parameter table, finished training episodes logged with their return and length."""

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

