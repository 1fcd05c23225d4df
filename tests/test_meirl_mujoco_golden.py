"""meirl_mujoco.py reproduces its recorded numbers (eager, CPU, one thread), to float rounding.

tests/golden/meirl_mujoco.json holds, for tiny fixed-seed runs covering every code path (each
shaping form, rollouts, absorbing and masked terminals, Section 4.2's action mixing, gradient
penalty, replay negatives, plain SAC), a fingerprint of every final network tensor (its sum and its
sum of absolute values, in float64) and the evaluation rows. It was written by `python
tests/test_meirl_mujoco_golden.py
--write`; a change that alters the numbers of these runs fails here, so a refactoring or speed-up
can show that it changed nothing.

Why a tolerance and not a hash: CPUs with different vector units round float32 matmuls differently
(oneDNN picks its kernels by instruction set). The same code on an Intel AVX-512 machine and an AMD
AVX2 machine gave network sums that differ by at most 1.8e-7 of each tensor's sum of |x| after
sac_expert.py's tiny golden run (test_sac_expert.py compares it the same way); RTOL is 500 times
that. Real changes of one hyper-parameter move these runs' sums by 8e-4 to 2.5e-3 of it, and
test_tolerance_sees_a_real_change plants one. Bit-exact equality on one machine is what the resume
tests check.
"""

import csv
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import meirl_mujoco as teaching  # noqa: E402
import variants.mujoco_variants as mm  # noqa: E402

GOLDEN = ROOT / "tests" / "golden" / "meirl_mujoco.json"
# meirl_mujoco.py's own tiny run, with its own flags only (full network sizes)
TEACHING = ROOT / "tests" / "golden" / "meirl_mujoco_teaching.json"
DEMO = ROOT / "tests" / "golden" / "InvertedPendulum-v4_random_demo.npz"
CONFIGS = {
    "defaults": {},
    "meirl-paper": dict(method="meirl-paper"),
    "dac": dict(method="dac", model_action_ratio=0.0),
    "sampled-next-state_mask_logit": dict(reward_shaping="sampled-next-state",
                                          terminal_handling="mask", policy_reward="logit"),
    "state-only_f_gp_replay": dict(reward_shaping="state-only", policy_reward="f", grad_penalty=1.0,
                                   disc_negatives="replay", disc_form="airl"),
    "soft-logit": dict(policy_reward="soft-logit", disc_form="airl", grad_penalty=0.0),
    "none_norollouts_nomixing": dict(reward_shaping="none", model_rollouts=False,
                                     model_action_ratio=0.0),
    "plain_sac": dict(plain_sac=True),
    "k3_mean_every2": dict(num_next_state_samples=3, rollout_sampling="mean", rollout_every=2,
                           model_train_every=2, grad_penalty=10.0),
}
SKIP_COLUMNS = ("sps", "wall_s")
NETS = ("actor", "qf1", "qf2", "reward_net", "potential_net", "model", "log_alpha")
RTOL = 1e-4


def tiny_args(run_dir, **kw):
    base = dict(env_id="InvertedPendulum-v4", demo_path=str(DEMO), num_expert_trajs=2,
                total_timesteps=60, starting_step=20, batch_size=16, model_batch_size=16,
                model_hidden=16, ensemble_size=3, num_elites=2, policy_hidden=16, critic_hidden=16,
                disc_hidden=16, rollout_batch_size=4, elite_every=10, eval_every=20,
                eval_episodes=1, log_every=10**6, checkpoint_every=60, run_dir=str(run_dir),
                model_action_ratio=0.5, max_synthetic_ratio=0.5, compile=False)
    base.update(kw)
    fields = {f.name for f in mm.dataclasses.fields(mm.Args)}
    return mm.Args(**{k: v for k, v in base.items() if k in fields})


def digest(obj, h) -> None:
    """Feed every tensor / array / number of a checkpoint into h, in a fixed key order."""
    if isinstance(obj, dict):
        for k in sorted(obj, key=str):
            if k in ("args",):
                continue
            h.update(str(k).encode())
            digest(obj[k], h)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            digest(v, h)
    elif isinstance(obj, torch.Tensor):
        h.update(obj.detach().contiguous().cpu().numpy().tobytes())
    elif isinstance(obj, np.ndarray):
        h.update(np.ascontiguousarray(obj).tobytes())
    else:
        h.update(repr(obj).encode())


def fingerprint(obj, prefix="") -> dict:
    """{path: [sum, sum of |x|]} in float64 of every tensor / array under obj, in a fixed key
    order."""
    if isinstance(obj, dict):
        return {k: v for key in sorted(obj, key=str)
                for k, v in fingerprint(obj[key], f"{prefix}{key}.").items()}
    if isinstance(obj, (list, tuple)):
        return {k: v for i, x in enumerate(obj) for k, v in fingerprint(x, f"{prefix}{i}.").items()}
    if isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu().double().numpy()  # numpy has no bfloat16
    if isinstance(obj, np.ndarray):
        x = obj.astype(np.float64)
        return {prefix.rstrip("."): [float(x.sum()), float(np.abs(x).sum())]}
    return {prefix.rstrip("."): [float(obj), abs(float(obj))]}


def mismatches(got: dict, expected: dict, rtol: float = RTOL) -> list[str]:
    """What differs between two record() results beyond rtol: a tensor's sums measured against its
    sum of |x| (so a sum near zero is not held to a relative error of itself), an evaluation number
    relative to itself; anything else (keys, text, nan) exactly."""
    out = []
    if got["networks"].keys() != expected["networks"].keys():
        return [f"tensors {sorted(set(got['networks']) ^ set(expected['networks']))}"]
    for k, (s_exp, a_exp) in expected["networks"].items():
        s_got, a_got = got["networks"][k]
        scale = max(a_exp, 1e-12)
        if abs(s_got - s_exp) > rtol * scale or abs(a_got - a_exp) > rtol * scale:
            out.append(f"{k}: {[s_got, a_got]} != {[s_exp, a_exp]}")
    if len(got["eval"]) != len(expected["eval"]):
        return out + [f"{len(got['eval'])} evaluation rows != {len(expected['eval'])}"]
    for row_got, row_exp in zip(got["eval"], expected["eval"]):
        for col in row_exp.keys() | row_got.keys():
            a, b = row_got.get(col), row_exp.get(col)
            try:
                x, y = float(a), float(b)
                same = (np.isnan(x) and np.isnan(y)) or abs(x - y) <= rtol * max(abs(y), 1e-12)
            except (TypeError, ValueError):
                same = a == b
            if not same:
                out.append(f"step {row_exp.get('step')} {col}: {a} != {b}")
    return out


def record(name, run_dir, **override) -> dict:
    torch.set_num_threads(1)
    mm.main(tiny_args(run_dir, **{**CONFIGS[name], **override}))
    ck = torch.load(Path(run_dir) / "checkpoint.pt", map_location="cpu", weights_only=False)
    with open(Path(run_dir) / "eval.csv", newline="") as f:
        rows = [{k: v for k, v in r.items() if k not in SKIP_COLUMNS} for r in csv.DictReader(f)]
    return {"networks": fingerprint({k: ck[k] for k in NETS if k in ck}), "eval": rows}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_reproduces_recorded_numbers(name, tmp_path):
    expected = json.loads(GOLDEN.read_text())[name]
    assert mismatches(record(name, tmp_path / "run"), expected) == []


def test_compiled_run_agrees_with_eager_and_never_recompiles(tmp_path, capsys, monkeypatch):
    """--compile reproduces the eager golden numbers to float rounding, and every compiled step
    keeps its
    shapes: with error_on_recompile a second compilation of any step would fail it and fall back to
    eager with a warning, which is refused here."""
    import torch._dynamo

    torch._dynamo.reset()
    monkeypatch.setattr(torch._dynamo.config, "error_on_recompile", True)
    expected = json.loads(GOLDEN.read_text())["defaults"]
    got = record("defaults", tmp_path / "run", compile=True)
    assert "torch.compile failed" not in capsys.readouterr().err
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] > 0  # it did compile
    assert mismatches(got, expected) == []


@pytest.mark.skipif(torch.cuda.is_available(), reason="auto picks the GPU here")
def test_device_auto_without_a_gpu_is_the_cpu_run(tmp_path):
    expected = json.loads(GOLDEN.read_text())["defaults"]
    assert mismatches(record("defaults", tmp_path / "run", device="auto"), expected) == []


def test_a_changing_shape_is_caught_as_a_recompilation(monkeypatch):
    """Planted failure for the test above: rollouts from 8 and then 9 states recompile, and
    error_on_recompile turns that into an error."""
    import torch._dynamo

    torch._dynamo.reset()
    monkeypatch.setattr(torch._dynamo.config, "error_on_recompile", True)
    torch.manual_seed(0)
    model = teaching.GaussianEnsemble(3, 4, 1, 8, 2)
    actor = teaching.Actor(4, 1, -np.ones(1, np.float32), np.ones(1, np.float32), 8)
    rollout = torch.compile(teaching.rollout_steps, dynamic=False)
    is_terminal = teaching.terminal_fn("InvertedPendulum-v4")
    rollout(actor, model, is_terminal, torch.zeros(8, 4), 2, True)
    with pytest.raises(Exception, match="[Rr]ecompil"):
        rollout(actor, model, is_terminal, torch.zeros(9, 4), 2, True)


def test_tolerance_sees_a_real_change(tmp_path):
    """Planted failure: a discount of 0.985 instead of 0.99 in the default run is caught."""
    expected = json.loads(GOLDEN.read_text())["defaults"]
    assert mismatches(record("defaults", tmp_path / "run", gamma=0.985), expected) != []


def test_tolerance_sees_one_perturbed_weight():
    """Planted failure: in a tensor of 101 weights, one moved by 5% of their mean |x| is caught;
    rounding noise (1e-6 relative on every weight) is not. The sums see a shift of all weights far
    better than one weight's: a single weight must move by more than RTOL times the tensor's sum of
    |x|."""
    w = torch.linspace(-1.0, 1.0, 101)
    base = {"networks": fingerprint({"w": w}), "eval": []}
    moved = w.clone()
    moved[7] += 0.05 * w.abs().mean()
    noisy = w * (1 + 1e-6 * torch.randn(101, generator=torch.Generator().manual_seed(0)))
    assert mismatches({"networks": fingerprint({"w": moved}), "eval": []}, base) != []
    assert mismatches({"networks": fingerprint({"w": noisy.double()}), "eval": []}, base) == []


def test_digest_sees_a_one_ulp_change():
    """Planted failure: the digest the resume tests use is sensitive to the smallest change of one
    weight."""
    a = {"w": torch.ones(3)}
    b = {"w": torch.nextafter(torch.ones(3), torch.full((3,), 2.0))}
    ha, hb = hashlib.sha256(), hashlib.sha256()
    digest(a, ha)
    digest(b, hb)
    assert ha.hexdigest() != hb.hexdigest()


def record_teaching(module, run_dir) -> dict:
    """The teaching golden run through `module` (meirl_mujoco or the engine), fingerprinted with
    its final.json returns."""
    torch.set_num_threads(1)
    flags = json.loads(TEACHING.read_text())["flags"] | {"demo_path": str(DEMO)}
    module.main(module.Args(**flags, run_dir=str(run_dir)))
    ck = torch.load(Path(run_dir) / "checkpoint.pt", map_location="cpu", weights_only=False)
    with open(Path(run_dir) / "eval.csv", newline="") as f:
        rows = [{k: v for k, v in r.items() if k not in SKIP_COLUMNS} for r in csv.DictReader(f)]
    final = json.loads((Path(run_dir) / "final.json").read_text())
    return {"networks": fingerprint({k: ck[k] for k in NETS if k in ck}), "eval": rows,
            "final": final["returns"]}


@pytest.mark.parametrize("module", [teaching, mm], ids=["meirl_mujoco", "engine"])
def test_teaching_file_and_engine_reproduce_the_teaching_run(module, tmp_path):
    """meirl_mujoco.py reproduces its recorded tiny run, and the engine at ME-IRL's defaults
    reproduces the same numbers (the parity of the two files)."""
    expected = json.loads(TEACHING.read_text())["record"]
    got = record_teaching(module, tmp_path / "run")
    assert got["final"] == expected["final"]["returns"]
    assert mismatches(got, expected) == []


def test_teaching_parity_sees_a_variant(tmp_path):
    """Planted failure: the engine with the shaping off is not the teaching run."""
    expected = json.loads(TEACHING.read_text())["record"]
    torch.set_num_threads(1)
    flags = json.loads(TEACHING.read_text())["flags"] | {"demo_path": str(DEMO)}
    mm.main(mm.Args(**flags, reward_shaping="none", run_dir=str(tmp_path / "run")))
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", map_location="cpu", weights_only=False)
    got = {"networks": fingerprint({k: ck[k] for k in NETS if k in ck}), "eval": expected["eval"]}
    assert mismatches(got, expected) != []


def test_compiled_teaching_run_agrees_and_never_recompiles(tmp_path, capsys, monkeypatch):
    """meirl_mujoco.py --compile reproduces its eager golden run to float rounding, each step one
    graph that never recompiles."""
    import torch._dynamo

    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    monkeypatch.setattr(torch._dynamo.config, "error_on_recompile", True)
    expected = json.loads(TEACHING.read_text())["record"]
    flags = json.loads(TEACHING.read_text())["flags"] | {"demo_path": str(DEMO), "compile": True}
    torch.set_num_threads(1)
    teaching.main(teaching.Args(**flags, run_dir=str(tmp_path / "run")))
    assert "torch.compile failed" not in capsys.readouterr().err
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] > 0
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", map_location="cpu", weights_only=False)
    with open(tmp_path / "run" / "eval.csv", newline="") as f:
        rows = [{k: v for k, v in r.items() if k not in SKIP_COLUMNS} for r in csv.DictReader(f)]
    got = {"networks": fingerprint({k: ck[k] for k in NETS if k in ck}), "eval": rows}
    assert mismatches(got, expected) == []


if __name__ == "__main__":
    import tempfile

    if "--write" not in sys.argv:
        sys.exit("usage: python tests/test_meirl_mujoco_golden.py --write   (records the golden "
                 "numbers)")
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in CONFIGS:
            out[name] = record(name, Path(tmp) / name)
            print(name, len(out[name]["networks"]), "tensors",
                  [r["return_mean"] for r in out[name]["eval"]])
    GOLDEN.write_text(json.dumps(out, indent=1) + "\n")
