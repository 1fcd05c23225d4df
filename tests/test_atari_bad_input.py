"""Meaningless numbers and devices on the Atari command lines (meirl_atari.py, its engine and
atari_expert.py): one line on stderr, exit status 2, nothing written; a sensible value of the same
flag passes the same checks."""

import os
import subprocess
import sys

import pytest
import torch

import meirl_atari as ma
from conftest import ROOT
from runfiles import parse_cli
from test_meirl_atari import atari_expert, av, write_demos

# a CUDA device this machine lacks: any on a CPU machine, one past the last on a GPU machine
NO_CUDA = f"cuda:{torch.cuda.device_count()}" if torch.cuda.is_available() else "cuda"
MEMORY = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
# the replay's rows and their checkpoint copy exceed this machine's memory
HUGE_BUFFER = str(MEMORY // (64 * 64) + 1)

MEIRL_CASES = [  # flag, a refused value, an accepted value
    ("--mlp-layers", "-1", "0"), ("--cnn-multiplier", "0", "1"), ("--dense-units", "-1", "8"),
    ("--stochastic-size", "0", "2"), ("--discrete-size", "0", "2"), ("--recurrent-size", "0", "8"),
    ("--hidden-size", "-3", "8"), ("--buffer-size", HUGE_BUFFER, "64"),
    ("--device", NO_CUDA, "cpu"), ("--device", "bogus", "cpu"), ("--device", "meta", "cpu:0"),
    ("--total-timesteps", "0", "16"),
    ("--train-every", "0", "1"), ("--eval-every", "-5", "7"), ("--checkpoint-every", "0", "5"),
    ("--eval-episodes", "0", "2"), ("--eval-max-steps", "0", "3"), ("--threads", "-1", "0"),
    ("--seed", "-1", "3"), ("--seed", str(2**31), str(2**31 - 1)), ("--batch-size", "0", "1"),
    ("--sequence-length", "1", "2"), ("--learning-starts", "65", "64"),
    ("--num-expert-trajs", "0", "1"), ("--dense-units", "1000000000", "64"),
]
ENGINE_CASES = [
    ("--tau", "0", "1"), ("--tau", "nan", "0.01"), ("--tau", "1.5", "0.5"), ("--gamma", "nan", "0"),
    ("--gamma", "inf", "1"), ("--gamma", "-0.1", "0.9"), ("--kl-balance", "nan", "1"),
    ("--kl-balance", "1.5", "0"), ("--free-nats", "inf", "1"), ("--free-nats", "-1", "0"),
    ("--kl-scale", "nan", "0"), ("--kl-scale", "-inf", "2"), ("--wm-lr", "inf", "1e-3"),
    ("--wm-lr", "0", "1e-5"), ("--disc-lr", "nan", "1e-3"), ("--policy-lr", "-1", "1e-3"),
    ("--q-lr", "inf", "1e-3"), ("--wm-grad-clip", "nan", "10"), ("--wm-grad-clip", "0", "1"),
    ("--target-entropy-scale", "inf", "0.5"), ("--target-entropy-scale", "-0.1", "0"),
    ("--burn-in", "-1", "4"), ("--num-prior-samples", "0", "1"), ("--wm-updates", "0", "2"),
    ("--disc-updates", "0", "2"), ("--frame-stack", "0", "2"),
]
# num_envs 2, frame_stack 4, num_minibatches 4: 2 * 4 * 4096 * 2 bytes per rollout step
HUGE_ROLLOUT = str(MEMORY // (2 * 4 * 64 * 64 * 2) + 1)
EXPERT_CASES = [
    ("--clip-coef", "-0.1", "0.2"), ("--clip-coef", "0", "1"), ("--clip-coef", "nan", "0.1"),
    ("--gae-lambda", "1.5", "1"), ("--gae-lambda", "nan", "0"), ("--gamma", "nan", "0.9"),
    ("--gamma", "inf", "1"), ("--gamma", "-1", "0"), ("--max-grad-norm", "nan", "1"),
    ("--max-grad-norm", "0", "10"), ("--max-grad-norm", "inf", "100"), ("--ent-coef", "inf", "0"),
    ("--ent-coef", "-0.01", "0.1"), ("--ent-coef", "nan", "0.01"), ("--vf-coef", "nan", "1"),
    ("--vf-coef", "0", "0.25"), ("--learning-rate", "inf", "1e-4"),
    ("--learning-rate", "nan", "1e-3"), ("--learning-rate", "0", "1"),
    ("--cpu-budget-s", "nan", "inf"), ("--cpu-budget-s", "0", "1"),
    ("--num-steps", HUGE_ROLLOUT, "8"), ("--num-envs", "0", "1"), ("--eval-every", "-1", "0"),
    ("--eval-episodes", "0", "1"), ("--seed", "-1", "0"), ("--threads", "-1", "0"),
    ("--frame-stack", "0", "2"), ("--num-minibatches", "0", "1"), ("--update-epochs", "0", "2"),
    ("--checkpoint-every", "0", "2"), ("--total-timesteps", "0", "16"),
    ("--num-trajectories", "0", "1"), ("--max-trajectory-steps", "0", "5"),
]


def case_id(case):
    return f"{case[0][2:]}={case[1]}"


def tree(folder):
    """Every file and folder under `folder` with its bytes: what a refused command must not
    touch."""
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else None
            for p in sorted(folder.rglob("*"))}


def refused_in_one_line(capsys, tmp_path, cli, argv, flag):
    before = tree(tmp_path)
    rc = cli(argv)
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith("error:"), (rc, err)
    assert flag in err, err
    assert tree(tmp_path) == before


def accepted(args, flag, good):
    value = getattr(args, flag[2:].replace("-", "_"))
    assert str(value) == good or float(value) == float(good), (flag, value)


def meirl_argv(tmp_path):
    demos = write_demos(tmp_path / "demos")
    return ["--preset", "tiny", "--demo-dir", str(demos), "--num-expert-trajs", "2",
            "--run-dir", str(tmp_path / "run")]


def expert_number_argv(tmp_path):
    return ["--num-envs", "2", "--num-steps", "8", "--total-timesteps", "32",
            "--run-dir", str(tmp_path / "run"), "--out-dir", str(tmp_path / "experts")]


def expert_checks(args):
    atari_expert.check_args(args)
    return args


# each command line: its module (cli, Args), a valid argv and the checks a parsed one goes through
SCRIPTS = {"meirl_atari": (ma, meirl_argv, ma.resolve), "engine": (av, meirl_argv, av.resolve),
           "atari_expert": (atari_expert, expert_number_argv, expert_checks)}
CASES = [(script, case) for script, cases in (("meirl_atari", MEIRL_CASES),
                                              ("engine", ENGINE_CASES),
                                              ("atari_expert", EXPERT_CASES)) for case in cases]


@pytest.mark.parametrize("script, case", CASES, ids=[f"{s}-{case_id(c)}" for s, c in CASES])
def test_a_meaningless_number_is_refused_and_a_sensible_one_passes(tmp_path, capsys, script,
                                                                   case):
    flag, bad, good = case
    module, argv_of, checks = SCRIPTS[script]
    argv = argv_of(tmp_path)
    refused_in_one_line(capsys, tmp_path, module.cli, argv + [flag, bad], flag)
    accepted(checks(parse_cli(module.Args, argv + [flag, good])), flag, good)


@pytest.mark.parametrize("script, argv", [
    ("meirl_atari.py", ["--device", NO_CUDA]), ("variants/atari_variants.py", ["--tau", "0"]),
    ("atari_expert.py", ["--gamma", "nan"]), ("meirl_atari.py", ["--dense-units", "1000000000"])])
def test_a_refused_number_is_one_line_from_the_shell(tmp_path, script, argv):
    """The real exit status, and no warning of torch or CUDA beside the error line."""
    cmd = [sys.executable, str(ROOT / script), *argv, "--run-dir", str(tmp_path / "r")]
    p = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and argv[0] in p.stderr, p.stderr
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------- atari_expert.py: its folders
def expert_argv(tmp_path, *extra):
    return ["--num-envs", "2", "--num-steps", "8", "--total-timesteps", "16", "--num-trajectories",
            "1", "--max-trajectory-steps", "5", "--run-dir", str(tmp_path / "run"), *extra]


def test_atari_expert_refuses_another_runs_folder_without_a_checkpoint(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    for name in ("args.json", "progress.csv", "evaluations.csv"):
        (run / name).write_text("another run's\n")
    refused_in_one_line(capsys, tmp_path, atari_expert.cli, expert_argv(tmp_path), "--run-dir")
    # an empty folder takes a fresh run, and a folder with a checkpoint takes --resume only
    empty = tmp_path / "empty"
    empty.mkdir()
    args = parse_cli(atari_expert.Args, expert_argv(tmp_path))
    assert atari_expert.checkpoint_to_resume(args, empty, empty / "checkpoint.pt") is None
    (run / "checkpoint.pt").write_bytes(b"")
    refused_in_one_line(capsys, tmp_path, atari_expert.cli, expert_argv(tmp_path), "--resume")


def file_in_the_way(out):
    out.write_text("a file\n")


def game_dir_a_file(out):
    out.mkdir()
    (out / "SpaceInvaders-v5").write_text("a file\n")


def manifest_a_folder(out):
    (out / "manifest.json").mkdir(parents=True)


def manifest_damaged(out):
    out.mkdir()
    (out / "manifest.json").write_text('{"SpaceInvaders": ')


def manifest_a_list(out):
    out.mkdir()
    (out / "manifest.json").write_text("[1, 2]\n")


@pytest.mark.parametrize("plant", [file_in_the_way, game_dir_a_file, manifest_a_folder,
                                   manifest_damaged, manifest_a_list])
@pytest.mark.parametrize("record_only", [False, True])
def test_atari_expert_refuses_a_ship_target_it_cannot_write_before_training(
        tmp_path, capsys, plant, record_only):
    out = tmp_path / "out"
    plant(out)
    policy = tmp_path / "policy.pt"
    torch.save(atari_expert.Agent(6).state_dict(), policy)
    extra = ["--ship", "--out-dir", str(out)] + (["--record-only", str(policy)] * record_only)
    refused_in_one_line(capsys, tmp_path, atari_expert.cli, expert_argv(tmp_path, *extra),
                        str(out))
    assert not (tmp_path / "run").exists()


def test_a_ship_target_that_can_take_the_files_passes(tmp_path):
    kept = tmp_path / "kept"
    (kept / "SpaceInvaders-v5").mkdir(parents=True)
    (kept / "manifest.json").write_text('{"BattleZone": {}}\n')
    for out in (tmp_path / "new" / "deeper", kept):
        atari_expert.check_ship_target(parse_cli(atari_expert.Args, ["--out-dir", str(out)]))
    assert not (tmp_path / "new").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder")
def test_atari_expert_refuses_a_read_only_ship_target(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    out.chmod(0o500)
    try:
        refused_in_one_line(capsys, tmp_path, atari_expert.cli,
                            expert_argv(tmp_path, "--ship", "--out-dir", str(out)), "not writable")
    finally:
        out.chmod(0o700)
