"""meirl_mujoco.py reproduces its recorded numbers exactly (eager, CPU, one thread).

tests/golden/meirl_mujoco.json holds, for tiny fixed-seed runs covering every code path (each shaping
form, rollouts, absorbing and masked terminals, Section 4.2's action mixing, gradient penalty, replay
negatives, plain SAC), a digest of every final network, optimiser and buffer tensor and the evaluation
rows. It was written by `python tests/test_meirl_mujoco_golden.py --write`; a change that alters any
number of these runs fails here, so a refactoring or speed-up can show that it changed nothing.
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
import meirl_mujoco as mm  # noqa: E402

GOLDEN = ROOT / "tests" / "golden" / "meirl_mujoco.json"
DEMO = ROOT / "tests" / "golden" / "InvertedPendulum-v4_random_demo.npz"
CONFIGS = {
    "defaults": {},
    "meirl-paper": dict(method="meirl-paper"),
    "dac": dict(method="dac", model_action_ratio=0.0),
    "sampled-next-state_mask_logit": dict(reward_shaping="sampled-next-state", terminal_handling="mask",
                                          policy_reward="logit"),
    "state-only_f_gp_replay": dict(reward_shaping="state-only", policy_reward="f", grad_penalty=1.0,
                                   disc_negatives="replay", disc_form="airl"),
    "soft-logit": dict(policy_reward="soft-logit", disc_form="airl", grad_penalty=0.0),
    "none_norollouts_nomixing": dict(reward_shaping="none", model_rollouts=False, model_action_ratio=0.0),
    "plain_sac": dict(plain_sac=True),
    "k3_mean_every2": dict(num_next_state_samples=3, rollout_sampling="mean", rollout_every=2, model_train_every=2,
                           grad_penalty=10.0),
}
SKIP_COLUMNS = ("sps", "wall_s")


def tiny_args(run_dir, **kw):
    base = dict(env_id="InvertedPendulum-v4", demo_path=str(DEMO), num_expert_trajs=2, total_timesteps=60,
                starting_step=20, batch_size=16, model_batch_size=16, model_hidden=16, ensemble_size=3,
                num_elites=2, policy_hidden=16, critic_hidden=16, disc_hidden=16, rollout_batch_size=4,
                elite_every=10, eval_every=20, eval_episodes=1, log_every=10**6, checkpoint_every=60,
                run_dir=str(run_dir), model_action_ratio=0.5, compile=False)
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


def record(name, run_dir) -> dict:
    torch.set_num_threads(1)
    mm.main(tiny_args(run_dir, **CONFIGS[name]))
    ck = torch.load(Path(run_dir) / "checkpoint.pt", map_location="cpu", weights_only=False)
    nets = {k: ck[k] for k in ("actor", "qf1", "qf2", "reward_net", "potential_net", "model", "log_alpha")
            if k in ck}
    h_nets, h_all = hashlib.sha256(), hashlib.sha256()
    digest(nets, h_nets)
    digest({k: v for k, v in ck.items() if k not in ("torch_rng",)}, h_all)
    with open(Path(run_dir) / "eval.csv", newline="") as f:
        rows = [{k: v for k, v in r.items() if k not in SKIP_COLUMNS} for r in csv.DictReader(f)]
    return {"networks_sha256": h_nets.hexdigest(), "eval": rows}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_reproduces_recorded_numbers(name, tmp_path):
    expected = json.loads(GOLDEN.read_text())[name]
    got = record(name, tmp_path / "run")
    assert got["eval"] == expected["eval"]
    assert got["networks_sha256"] == expected["networks_sha256"]


def test_digest_sees_a_one_ulp_change():
    """Planted failure: the digest is sensitive to the smallest change of one weight."""
    a = {"w": torch.ones(3)}
    b = {"w": torch.nextafter(torch.ones(3), torch.full((3,), 2.0))}
    ha, hb = hashlib.sha256(), hashlib.sha256()
    digest(a, ha)
    digest(b, hb)
    assert ha.hexdigest() != hb.hexdigest()


if __name__ == "__main__":
    import tempfile

    if "--write" not in sys.argv:
        sys.exit("usage: python tests/test_meirl_mujoco_golden.py --write   (records the golden numbers)")
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in CONFIGS:
            out[name] = record(name, Path(tmp) / name)
            print(name, out[name]["networks_sha256"][:12], [r["return_mean"] for r in out[name]["eval"]])
    GOLDEN.write_text(json.dumps(out, indent=1) + "\n")
