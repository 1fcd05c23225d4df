"""A kill -9 and --resume leave what an uninterrupted run leaves: atari_expert.py and
meirl_atari.py, their logs, every checkpoint entry and (meirl_atari) the TensorBoard scalars.

Each killed run is a forked child process that sends itself SIGKILL at a chosen point (after an
evaluation, between checkpoints, inside a checkpoint write), so the point is the same on every
machine.
"""

import csv
import os
import pickle
import signal

import numpy as np
import pytest
import torch

import meirl_atari as ma
import runfiles
from test_meirl_atari import atari_expert, av, write_demos

# entries that record the process, not the run: CPU and wall time, the commands, --resume itself
PROCESS_ENTRIES = {"cpu_used", "elapsed", "commands", "args"}


def differences(a, b, where="") -> list[str]:
    """The paths of the entries where two checkpoints (nested dicts, lists, tensors, arrays)
    differ, bit for bit."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{where} keys {sorted(a.keys() ^ b.keys())}"]
        return [d for k in a for d in differences(a[k], b[k], f"{where}/{k}")]
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return [f"{where} length {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{where}[{i}]")]
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        same = a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        same = np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    elif isinstance(a, float) and isinstance(b, float):
        same = a == b or (a != a and b != b)
    else:
        same = type(a) is type(b) and pickle.dumps(a) == pickle.dumps(b)
    return [] if same else [where]


def checkpoint_differences(dir_a, dir_b, name="checkpoint.pt") -> list[str]:
    a, b = (torch.load(d / name, weights_only=False) for d in (dir_a, dir_b))
    return differences({k: v for k, v in a.items() if k not in PROCESS_ENTRIES},
                       {k: v for k, v in b.items() if k not in PROCESS_ENTRIES})


def test_differences_finds_a_changed_entry():
    ck = dict(a=torch.ones(3), b=[np.zeros(2), dict(c=1.0, d=b"x")], e=float("nan"))
    assert differences(ck, pickle.loads(pickle.dumps(ck))) == []
    changed = pickle.loads(pickle.dumps(ck))
    changed["a"][1], changed["b"][1]["d"] = 1.5, b"y"
    assert differences(ck, changed) == ["/a", "/b[1]/d"]


def rows(path, skip=("cpu_s", "wall_s", "sps")):
    """A CSV log without its timing columns."""
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k not in skip} for r in csv.DictReader(fh)]


def killed(main, patch):
    """Run main() in a forked child to which patch(die) has been applied; it must end by the
    SIGKILL that die() sends."""
    pid = os.fork()
    if pid == 0:  # the child never returns into pytest
        try:
            patch(lambda: os.kill(os.getpid(), signal.SIGKILL))
            main()
        finally:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, status


def die_after(owner, name, when):
    """A patch: owner.name dies after each call for which when(*args) holds."""
    def patch(die):
        original = getattr(owner, name)

        def wrapped(*args, **kwargs):
            out = original(*args, **kwargs)
            if when(*args):
                die()
            return out
        setattr(owner, name, wrapped)
    return patch


def die_writing_the_second_digest(die):
    """A patch: the second checkpoint is half written (the first moved to .prev.pt, the new one
    still a temporary file) when the process dies."""
    write, calls = runfiles._write_text_atomic, []

    def digest(path, text):
        calls.append(path)
        if len(calls) == 2:
            die()
        write(path, text)
    runfiles._write_text_atomic = digest


# ---------------------------------------------------------------- atari_expert.py
EXPERT = ["--num-envs", "2", "--num-steps", "8", "--update-epochs", "1", "--total-timesteps",
          "80", "--checkpoint-every", "2", "--eval-every", "1", "--eval-episodes", "1",
          "--num-trajectories", "1", "--max-trajectory-steps", "20"]
# after the periodic evaluation of update 3 (step 48), before its checkpoint (update 2's is on disk)
EXPERT_KILL = die_after(atari_expert, "periodic_evaluation", lambda *a: a[3] == 48)


def test_atari_expert_killed_and_resumed_trains_as_if_never_stopped(tmp_path):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert atari_expert.cli(EXPERT + ["--run-dir", str(whole)]) == 0
    killed(lambda: atari_expert.cli(EXPERT + ["--run-dir", str(cut)]), EXPERT_KILL)
    assert torch.load(cut / "checkpoint.pt", weights_only=False)["update"] == 2
    assert len(rows(cut / "evaluations.csv")) == 3  # the row of update 3 outlived the kill
    assert atari_expert.cli(EXPERT + ["--run-dir", str(cut), "--resume"]) == 0
    for name in ("evaluations.csv", "progress.csv"):
        assert rows(cut / name) == rows(whole / name), name
    assert len(rows(cut / "evaluations.csv")) == 5
    assert checkpoint_differences(whole, cut) == []
    for name in ("agent.pt", "best_agent.pt"):
        assert differences(torch.load(whole / name), torch.load(cut / name)) == [], name


def test_a_game_resumes_from_its_emulator_state():
    """StackedEnv.load continues the game; a fresh env with the same counters and frames but its
    own emulator plays another game (the contrast the checkpoint's emulator state is for)."""
    env, rng = atari_expert.StackedEnv("SpaceInvaders", 3, 4), np.random.default_rng(0)
    env.reset()
    actions = rng.integers(6, size=120)
    for a in actions[:60]:
        env.step(int(a))
    state = pickle.loads(pickle.dumps(env.state()))
    ahead = [env.step(int(a))[0] for a in actions[60:]]
    resumed = atari_expert.StackedEnv("SpaceInvaders", 3, 4)
    resumed.load(state)
    assert all((x == resumed.step(int(a))[0]).all() for x, a in zip(ahead, actions[60:]))
    assert resumed.ret == env.ret and resumed.n_resets == env.n_resets == 1
    other = atari_expert.StackedEnv("SpaceInvaders", 3, 4)
    other.reset()
    for k in other.FIELDS:
        setattr(other, k, state[k])
    assert not all((x == other.step(int(a))[0]).all() for x, a in zip(ahead, actions[60:]))


# ---------------------------------------------------------------- meirl_atari.py
def meirl_argv(demos, run_dir):
    """104 steps: evaluations at 40, 80 and 104, checkpoints at 50, 100 and 104, updates every
    16 steps (none between the checkpoint at 100 and the last progress row)."""
    return ["--preset", "tiny", "--demo-dir", str(demos), "--num-expert-trajs", "2",
            "--total-timesteps", "104", "--train-every", "16", "--checkpoint-every", "50",
            "--eval-every", "40", "--eval-max-steps", "5", "--run-dir", str(run_dir)]


MEIRL_KILLS = {  # where the kill lands: (the patch, the step the resume starts from)
    "after_an_evaluation": (die_after(ma.Run, "evaluation", lambda run: run.step == 80), 50),
    "between_checkpoints": (die_after(ma.Run, "act", lambda run: run.step == 102), 100),
    # the checkpoint of step 100 half written: resumed from the step-50 one, in .prev.pt
    "inside_a_checkpoint_write": (die_writing_the_second_digest, 50),
}


TIMING_TAGS = ("charts/SPS", "eval/wall_s")  # seconds of the machine, not numbers of the run


def scalars(run_dir):
    """TensorBoard's view of the run's scalars, as its reader applies the resumes' purges:
    (step, value) per tag, steps alone for the timing tags."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, None if tag in TIMING_TAGS else e.value) for e in acc.Scalars(tag)]
            for tag in acc.Tags()["scalars"]}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    root = tmp_path_factory.mktemp("meirl")
    demos = write_demos(root / "demos")
    assert ma.cli(meirl_argv(demos, root / "whole")) == 0
    return demos, root / "whole"


@pytest.mark.parametrize("kill", MEIRL_KILLS)
def test_meirl_atari_killed_and_resumed_equals_an_uninterrupted_run(tmp_path, uninterrupted,
                                                                    capsys, kill):
    demos, whole = uninterrupted
    patch, resumed_from = MEIRL_KILLS[kill]
    cut = tmp_path / "cut"
    killed(lambda: ma.cli(meirl_argv(demos, cut)), patch)
    capsys.readouterr()
    assert ma.cli(meirl_argv(demos, cut) + ["--resume"]) == 0
    assert f"at step {resumed_from}" in capsys.readouterr().out
    assert [r["global_step"] for r in rows(whole / "eval.csv")] == ["40", "80", "104"]
    assert [r["global_step"] for r in rows(whole / "progress.csv")] == ["100", "104"]
    for name in ("eval.csv", "progress.csv"):
        assert rows(cut / name) == rows(whole / name), name
    for name in ("checkpoint.pt", "checkpoint.prev.pt"):
        assert checkpoint_differences(whole, cut, name) == [], name
    tb = scalars(whole)
    assert [s for s, _ in tb["eval/return"]] == [40, 80, 104]
    assert [s for s, _ in tb["losses/q_loss"]] == [100, 104]
    assert scalars(cut) == tb


def test_the_cnn_airl_baseline_killed_and_resumed_equals_an_uninterrupted_run(tmp_path,
                                                                              uninterrupted):
    """The engine's frame-stack player goes on from its checkpoint as the RSSM player does."""
    demos = uninterrupted[0]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    engine = ["--method", "cnn-airl"]
    assert av.cli(meirl_argv(demos, whole) + engine) == 0
    killed(lambda: av.cli(meirl_argv(demos, cut) + engine), MEIRL_KILLS["between_checkpoints"][0])
    assert av.cli(meirl_argv(demos, cut) + engine + ["--resume"]) == 0
    for name in ("eval.csv", "progress.csv"):
        assert rows(cut / name) == rows(whole / name), name
    assert checkpoint_differences(whole, cut) == []
    assert "stack" in torch.load(cut / "checkpoint.pt", weights_only=False)["player"]
