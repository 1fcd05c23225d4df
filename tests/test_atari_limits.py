"""Bounds the Atari command lines take from the machine: --threads from 0 (every core) to its core
count, and networks whose weights, gradients and Adam moments fit in the device's memory; beyond
them one line on stderr, exit status 2 and no run folder. The parameter counts behind the memory
check are those of the networks the learners build."""

import os

import pytest
import torch

import atari_env
import atari_nets
import meirl_atari as ma
from runfiles import parse_cli
from test_atari_bad_input import (SCRIPTS, expert_checks, expert_number_argv, meirl_argv,
                                  refused_in_one_line)
from test_meirl_atari import atari_expert, av

CORES = os.cpu_count()


def built(modules) -> int:
    """The parameters of built networks, counted by torch."""
    return sum(p.numel() for m in modules if isinstance(m, torch.nn.Module)
               for p in m.parameters())


# ---------------------------------------------------------------- --threads
@pytest.mark.parametrize("script", SCRIPTS)
def test_threads_beyond_the_cores_are_refused_and_every_core_passes(tmp_path, capsys, script):
    module, argv_of, checks = SCRIPTS[script]
    argv = argv_of(tmp_path)
    refused_in_one_line(capsys, tmp_path, module.cli, argv + ["--threads", str(CORES + 1)],
                        f"--threads must be in [0, {CORES}]")
    for good in (CORES, 0):  # the edge, and 0 for every core
        assert checks(parse_cli(module.Args, argv + ["--threads", str(good)])).threads == good


def test_threads_0_sets_every_core(monkeypatch):
    calls = []
    monkeypatch.setattr(torch, "set_num_threads", calls.append)
    atari_env.set_threads(0)
    atari_env.set_threads(1)
    assert calls == [CORES, 1]


# ---------------------------------------------------------------- parameter counts
SIZES = [  # sizes of the meirl networks: tiny, no hidden MLP layer, each size different
    {}, {"mlp_layers": 0},
    {"cnn_multiplier": 3, "dense_units": 5, "recurrent_size": 7, "hidden_size": 9,
     "stochastic_size": 2, "discrete_size": 3, "mlp_layers": 2, "frame_stack": 3},
]


def engine_args(tmp_path, method, sizes):
    flags = [f for k, v in sizes.items() for f in (f"--{k.replace('_', '-')}", str(v))]
    return av.resolve(parse_cli(av.Args, meirl_argv(tmp_path) + ["--method", method, *flags]))


@pytest.mark.parametrize("n_actions", [6, 18])
@pytest.mark.parametrize("sizes", SIZES, ids=["tiny", "no-hidden-layer", "mixed"])
def test_parameter_counts_are_those_of_the_built_networks(tmp_path, sizes, n_actions):
    a = engine_args(tmp_path, "meirl", sizes)
    assert ma.parameter_count(a, n_actions) == built(ma.networks(a, n_actions))
    for method in ("meirl", "cnn-airl"):
        a = engine_args(tmp_path, method, sizes)
        nets = av.build(a, n_actions, "cpu").modules().values()
        assert av.parameter_count(a, n_actions) == built(nets), method
    for k in (1, 4):
        assert atari_expert.Agent.parameter_count(n_actions, k) == built(
            [atari_expert.Agent(n_actions, k)])


def test_a_miscounted_network_is_caught(tmp_path):
    """Planted failure: a count that forgets the decoder differs from torch's."""
    a = engine_args(tmp_path, "meirl", {})
    feat = a.recurrent_size + a.stochastic_size * a.discrete_size
    short = ma.parameter_count(a, 6) - atari_nets.Decoder.parameter_count(feat, a.cnn_multiplier)
    assert short != built(ma.networks(a, 6))


def test_the_paper_preset_counts_its_networks():
    """The RSSM table's sizes, counted without allocating them, as torch counts them."""
    a = ma.resolve(ma.Args(preset="paper"))
    with torch.device("meta"):  # shapes only
        assert ma.parameter_count(a, 18) == built(ma.networks(a, 18))


# ---------------------------------------------------------------- networks in memory
@pytest.mark.parametrize("learner, extra, flag, edge_value", [
    ("meirl_atari", [], "dense_units", 40), ("engine", ["--method", "cnn-airl"], "frame_stack", 3)])
def test_networks_at_the_memory_edge_pass_and_one_unit_more_is_refused(
        learner, extra, flag, edge_value, tmp_path, capsys, monkeypatch):
    """Memory set to exactly what the edge size needs: that size passes, one unit more is refused
    (the teaching file on its widths, the engine's CNN-AIRL on its frame stack)."""
    module = ma if learner == "meirl_atari" else av
    argv, option = meirl_argv(tmp_path) + extra, "--" + flag.replace("_", "-")
    edge = module.resolve(parse_cli(module.Args, argv + [option, str(edge_value)]))
    limit = atari_nets.BYTES_PER_PARAMETER * module.parameter_count(edge)
    monkeypatch.setattr(atari_nets, "device_memory", lambda device: limit)
    resolved = module.resolve(parse_cli(module.Args, argv + [option, str(edge_value)]))
    assert getattr(resolved, flag) == edge_value
    refused_in_one_line(capsys, tmp_path, module.cli, argv + [option, str(edge_value + 1)],
                        f"{option} {edge_value + 1}")


@pytest.mark.parametrize("method, refused", [("cnn-airl", True), ("meirl", False)])
def test_the_engine_counts_its_methods_own_networks(tmp_path, capsys, method, refused):
    """A frame stack of 10^12 makes CNN-AIRL's encoders petabytes; ME-IRL stacks no frames."""
    argv = meirl_argv(tmp_path) + ["--method", method, "--frame-stack", str(10**12)]
    if refused:
        refused_in_one_line(capsys, tmp_path, av.cli, argv, "--frame-stack 1000000000000")
    else:
        assert av.resolve(parse_cli(av.Args, argv)).frame_stack == 10**12


def expert_bytes(frame_stack: int) -> float:
    """What atari_expert.py sizes at --num-envs 1 --num-steps 1: the rollout with a minibatch,
    and the network at 16 bytes a parameter."""
    return (frame_stack * 64 * 64 * 2.0
            + 16 * atari_expert.Agent.parameter_count(atari_nets.MAX_ACTIONS, frame_stack))


def test_atari_expert_counts_its_network_in_memory(tmp_path, capsys, monkeypatch):
    """At 1 env and 1 step the rollout of a deep frame stack fits and its network does not: the
    network alone is refused; at the edge of a smaller memory the frame stack passes, and one more
    frame is refused."""
    argv = ["--num-envs", "1", "--num-steps", "1", "--total-timesteps", "32",
            "--run-dir", str(tmp_path / "run"), "--out-dir", str(tmp_path / "experts")]
    memory = atari_env.memory_bytes()
    deep = memory // (16 * 32 * 64) + 1
    assert deep * 64 * 64 * 2.0 < memory  # without the network, this frame stack would pass
    refused_in_one_line(capsys, tmp_path, atari_expert.cli, argv + ["--frame-stack", str(deep)],
                        "--frame-stack")
    monkeypatch.setattr(atari_env, "memory_bytes", lambda: expert_bytes(1000))
    assert expert_checks(parse_cli(atari_expert.Args, argv + ["--frame-stack", "1000"])
                         ).frame_stack == 1000
    refused_in_one_line(capsys, tmp_path, atari_expert.cli, argv + ["--frame-stack", "1001"],
                        "--frame-stack 1001")


def test_device_memory_is_the_machines_for_cpu_and_the_gpus_for_cuda():
    assert atari_nets.device_memory("cpu") == atari_env.memory_bytes() > 0
    if torch.cuda.is_available():
        total = torch.cuda.get_device_properties(0).total_memory
        assert atari_nets.device_memory("cuda") == atari_nets.device_memory("cuda:0") == total
