"""How much of the model's held-out error is the task's own noise? Reads checkpoints and steps the
simulator.

    python scripts/model_error_floor.py results/mujoco/defaults_check/runs/walker_200k_seed0
    # the floor on the expert's states
    python scripts/model_error_floor.py --demo-env-ids Hopper-v4 Walker2d-v4

`model_error` in a run's eval.csv is the elites' mean squared error of their mean prediction against
the observed s' of held-out real transitions. Under the action noise even the true conditional mean
E[s'|s,a] has an error: the variance of s' given (s,a), which no model can remove. For held-out rows
of the checkpoint's D_env this script puts the simulator back in each state (the observation holds
every joint but the root's x, which the dynamics do not depend on), steps it --draws times with
fresh noise on the same action, and prints one row per run:

- the floor: the noise's variance of s', averaged over coordinates and rows (the least possible
  MSE);
- the observed s' against the simulated mean (about the floor times 1 + 1/draws, a check that the
  simulator was put back in the right state);
- the elites' MSE against the observed s' (the logged `model_error`) and against the simulated
  mean, with the draws' own error subtracted: the part of the error the model could still remove;
- the elites' predicted variance against the simulated one (the model's calibration), both averaged
  over coordinates.

Rows whose velocities sit at the observation's clip (|v| = 10 in Hopper and Walker2d) cannot be put
back exactly and are skipped; the table says how many. With --demo-env-ids the rows are the 10
demonstrations' (s, a) of each task at noise std 0.5, and only the floor is printed (no model).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import meirl_mujoco as mm  # noqa: E402
from mujoco_nets import ELITE_SCORING_ROWS, GaussianEnsemble, real_split  # noqa: E402
from mujoco_demos import get_demonstrations, make_env  # noqa: E402
from runfiles import UsageError, load_checkpoint, run_cli  # noqa: E402

# observation = qpos without the root's x, then qvel (clipped at this bound where gymnasium clips
# it)
ROOT_X_DROPPED = {"Hopper-v4": 10.0, "Walker2d-v4": 10.0, "HalfCheetah-v4": None}
FULL_STATE = {"InvertedPendulum-v4": None}  # observation = qpos, qvel


@dataclasses.dataclass
class Cli:
    run_dirs: tyro.conf.Positional[list[Path]] = dataclasses.field(default_factory=list)
    """meirl_mujoco.py (or variants/mujoco_variants.py) run folders holding checkpoint.pt"""
    demo_env_ids: tuple[str, ...] = ()
    """tasks whose demonstrations (10, noise std 0.5) to score instead: the floor alone"""
    rows: int = 300
    """held-out transitions per run"""
    draws: int = 32
    """simulated next states per transition"""
    seed: int = 0
    """seed of the row choice and the noise"""


def check_supported(env_id: str) -> None:
    """Refuse a task whose observation does not determine the simulator state."""
    if env_id not in ROOT_X_DROPPED and env_id not in FULL_STATE:
        raise UsageError(f"{env_id}: its observation does not determine the simulator state; "
                         f"supported: {', '.join([*ROOT_X_DROPPED, *FULL_STATE])}")


def state_from_obs(env_id: str, obs: np.ndarray, nq: int):
    """(qpos, qvel) that produce obs, or None where obs does not determine them (a clipped
    velocity)."""
    check_supported(env_id)
    if env_id in ROOT_X_DROPPED:
        qpos, qvel = np.concatenate([[0.0], obs[:nq - 1]]), obs[nq - 1:]
        clip = ROOT_X_DROPPED[env_id]
    else:
        qpos, qvel, clip = obs[:nq], obs[nq:], FULL_STATE[env_id]
    if clip is not None and np.any(np.abs(qvel) >= clip - 1e-6):
        return None
    return qpos.astype(np.float64), qvel.astype(np.float64)


def simulate_next(env, qpos, qvel, action, std: float, draws: int, rng) -> np.ndarray:
    """`draws` next observations from (qpos, qvel) under clip(action + N(0, std^2)): [draws,
    obs]."""
    u = env.unwrapped
    low, high = u.action_space.low, u.action_space.high
    out = []
    for _ in range(draws):
        u.set_state(qpos, qvel)
        u.data.qacc_warmstart[:] = 0.0  # the solver's warm start must not carry over between draws
        noisy = np.clip(action + std * rng.standard_normal(action.shape), low, high)
        obs, *_ = u.step(noisy)
        out.append(obs)
    return np.asarray(out)


def elite_predictions(ck: dict, obs: np.ndarray, act: np.ndarray):
    """The elites' predicted mean of s' and variance of s' - s: [elites, rows, obs] each."""
    a = ck["args"]
    hidden = a.get("model_hidden", mm.MODEL_HIDDEN)  # a flag of the engine only
    model = GaussianEnsemble(a["ensemble_size"], obs.shape[1], act.shape[1], hidden,
                             a["num_elites"])
    model.load_state_dict(ck["model"])
    elites = model.elites
    o = torch.as_tensor(obs, dtype=torch.float32)[None].expand(len(elites), -1, -1)
    u = torch.as_tensor(act, dtype=torch.float32)[None].expand(len(elites), -1, -1)
    with torch.no_grad():
        mean, log_var = model(o, u, members=elites)
    return (o + mean).numpy(), log_var.exp().numpy()


def simulated(env_id: str, noise_std: float, obs: np.ndarray, act: np.ndarray, draws: int, rng):
    """Simulated next states [rows, draws, obs] of the rows whose state the observation determines,
    the kept rows' indices and the number skipped."""
    env = make_env(env_id, 0.0)
    env.reset(seed=0)
    nq = env.unwrapped.model.nq
    kept, sims = [], []
    for i in range(len(obs)):
        state = state_from_obs(env_id, obs[i].astype(np.float64), nq)
        if state is not None:
            sims.append(
                simulate_next(env, *state, act[i].astype(np.float64), noise_std, draws, rng))
            kept.append(i)
    if not kept:
        raise UsageError(f"{env_id}: every chosen row has a clipped velocity")
    return np.asarray(sims), np.asarray(kept), len(obs) - len(kept)


def floor_stats(sims: np.ndarray, observed: np.ndarray) -> dict:
    """The noise floor (mean variance of s' over coordinates and rows) and the observed s' against
    the simulated mean."""
    return {"floor": float(sims.var(1, ddof=1).mean()),
            "observed_vs_sim_mean": float(((observed - sims.mean(1)) ** 2).mean())}


def run_row(run: Path, cli: Cli) -> dict:
    """The floor and the elites' errors on held-out rows of a run's D_env."""
    ck = load_checkpoint(run / "checkpoint.pt")
    a = ck["args"]
    if a.get("noise_mode", "action") != "action":
        raise UsageError(f"{run}: only the action-noise mode is supported")
    rb = ck["rb"]
    _, held = real_split(rb["size"], a.get("holdout_every", mm.HOLDOUT_EVERY))
    held = held[-ELITE_SCORING_ROWS:]  # the rows refresh_model scores the elites on
    if len(held) == 0:
        raise UsageError(f"{run}: its D_env has no held-out rows yet")
    rng = np.random.default_rng(cli.seed)
    pick = rng.choice(held, size=min(cli.rows, len(held)), replace=False)
    sims, kept, skipped = simulated(a["env_id"], a["noise_std"], rb["obs"][pick],
                                    rb["actions"][pick], cli.draws, rng)
    rows = pick[kept]
    observed = rb["next_obs"][rows].astype(np.float64)
    stats = floor_stats(sims, observed)
    pred_mean, pred_var = elite_predictions(ck, rb["obs"][rows], rb["actions"][rows])
    return {"source": str(run), "step": ck["step"], "rows": len(rows), "skipped": skipped, **stats,
            "model_vs_observed": float(((pred_mean - observed) ** 2).mean()),
            "model_vs_sim_mean": float(((pred_mean - sims.mean(1)) ** 2).mean() - stats["floor"]
                                       / cli.draws),
            "model_var": float(pred_var.mean())}


def demo_row(env_id: str, cli: Cli) -> dict:
    """The floor on the expert's (s, a) of a task's 10 demonstrations at noise std 0.5."""
    d = get_demonstrations(env_id, 0.5, 10)
    rng = np.random.default_rng(cli.seed)
    pick = rng.choice(len(d["observations"]), size=min(cli.rows, len(d["observations"])),
                      replace=False)
    sims, kept, skipped = simulated(env_id, 0.5, d["observations"][pick], d["actions"][pick],
                                    cli.draws, rng)
    stats = floor_stats(sims, d["next_observations"][pick[kept]].astype(np.float64))
    return {"source": f"{env_id} demonstrations", "step": "", "rows": len(kept), "skipped": skipped,
            **stats}


def main(cli: Cli) -> int:
    if not cli.run_dirs and not cli.demo_env_ids:
        raise UsageError("give run folders or --demo-env-ids")
    missing = [str(d) for d in cli.run_dirs if not (d / "checkpoint.pt").is_file()]
    if missing:
        raise UsageError(f"no checkpoint.pt in {', '.join(missing)}")
    if cli.rows < 1 or cli.draws < 2:
        raise UsageError(f"--rows must be >= 1 and --draws >= 2, got {cli.rows} and {cli.draws}")
    for env_id in cli.demo_env_ids:
        check_supported(env_id)
    print("| source | step | rows (skipped) | noise floor | observed s' vs simulated mean | elites "
          "vs observed s' | elites vs simulated mean (reducible) | elites' predicted variance |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    rows = [demo_row(e, cli) for e in cli.demo_env_ids] + [run_row(r, cli) for r in cli.run_dirs]
    for r in rows:
        model = (f"{r['model_vs_observed']:.4g} | {r['model_vs_sim_mean']:.4g} | "
                 f"{r['model_var']:.4g}"
                 if "model_var" in r else " | | ")
        print(f"| {r['source']} | {r['step']} | {r['rows']} ({r['skipped']}) | {r['floor']:.4g} | "
              f"{r['observed_vs_sim_mean']:.4g} | {model} |")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main, Cli))
