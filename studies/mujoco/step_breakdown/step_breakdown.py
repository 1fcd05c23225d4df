"""Where one ME-IRL environment step spends its time: wall-clock per call of each of Algorithm 1's
step functions, over a short Hopper-v4 run of variants/mujoco_variants.py (meirl_mujoco.py's loop
with the variant flags) at the paper's settings (1 torch thread).

    python studies/mujoco/step_breakdown/step_breakdown.py   # 300 pre-training + 500 training steps
    python studies/mujoco/step_breakdown/step_breakdown.py --model-bf16 --rollout-every 10
    python studies/mujoco/step_breakdown/step_breakdown.py --torch-profile 15  # + the top operators

`--torch-profile N` is the script's own flag; every other flag is a variants/mujoco_variants.py
flag. Demonstrations come from a randomly initialised actor (speed does not depend on their
quality).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import sys
import tempfile
import time
from pathlib import Path

import torch
import tyro

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
import bench_speed  # noqa: E402
import meirl_mujoco as mm  # noqa: E402
import variants.mujoco_variants as vm  # noqa: E402
from runfiles import UsageError  # noqa: E402

STEPS = ("interact", "update_model", "refresh_model", "synthetic_rollouts", "sample_batches",
         "discriminator_inputs", "update_discriminator", "learned_reward", "update_sac")


def operator_table(prof: torch.profiler.profile, top: int) -> list[str]:
    """Markdown rows of the `top` operators by self CPU time: the profile's top entries."""
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    rows = ["| operator | self CPU share | self CPU ms | calls |", "|---|---:|---:|---:|"]
    for e in events[:top]:
        rows.append(f"| `{e.key}` | {100 * e.self_cpu_time_total / total:.1f}% | "
                    f"{e.self_cpu_time_total / 1e3:.0f} | {e.count} |")
    return rows


def home(name: str):
    """The module the engine looks a step function up in when it calls it: its own globals (its
    steps, and what it imports by name), else meirl_mujoco's (the calls written mm.<name>)."""
    return vm if name in vars(vm) else mm


def main(argv: list[str]) -> int:
    own = argparse.ArgumentParser(add_help=False)
    own.add_argument("--torch-profile", type=int, default=0, metavar="N")
    ns, argv = own.parse_known_args(argv)
    if ns.torch_profile < 0:
        print("error: --torch-profile takes a number of operators >= 0", file=sys.stderr)
        return 2
    timed, calls = collections.Counter(), collections.Counter()
    originals = {name: getattr(home(name), name) for name in STEPS}
    homes = {name: home(name) for name in STEPS}
    try:
        return timed_run(argv, ns, timed, calls)
    finally:
        for name, fn in originals.items():  # the modules as they were, for whoever imports next
            setattr(homes[name], name, fn)


def timed_run(argv, ns, timed, calls) -> int:
    for name in STEPS:
        module = home(name)
        fn = getattr(module, name)

        def wrapper(*a, _fn=fn, _name=name, **kw):
            t = time.perf_counter()
            out = _fn(*a, **kw)
            timed[_name] += time.perf_counter() - t
            calls[_name] += 1
            return out

        setattr(module, name, wrapper)  # main() looks its step functions up at call time
    with tempfile.TemporaryDirectory() as tmp:
        demo = bench_speed.random_actor_demos("Hopper-v4", Path(tmp))
        defaults = vm.Args(env_id="Hopper-v4", demo_path=str(demo), total_timesteps=800,
                           starting_step=300,
                           eval_every=10**9, eval_episodes=1, log_every=10**9,
                           checkpoint_every=10**9, run_dir=str(Path(tmp) / "run"))
        try:
            args = tyro.cli(vm.Args, args=argv, default=defaults)
            torch.set_num_threads(1)
            profiler = (torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])
                        if ns.torch_profile
                        else contextlib.nullcontext())
            with profiler as prof:
                out = vm.main(args)
        except UsageError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    per_step = 1e3 / out["train_sps"]
    print(f"{out['train_sps']:.1f} env steps/s in the training phase ({per_step:.1f} ms per step)")
    print("| step function | ms per call | calls |")
    print("|---|---:|---:|")
    for name, total in timed.most_common():
        print(f"| {name} | {1e3 * total / calls[name]:.2f} | {calls[name]} |")
    if ns.torch_profile:
        print()
        print("\n".join(operator_table(prof, ns.torch_profile)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
