"""How much the expert side of the discriminator can learn at the start of a run.

    python scripts/expert_saturation.py --env-id Hopper-v4 --seeds 0 5 10

For a freshly initialised actor (the run's seed) and f = 0, the discriminator's expert term
-log D(s_E, a_E) has gradient -(1 - D) with respect to f. Under the paper's form D = exp f / (exp f
+ pi) = sigmoid(f - log pi(a_E|s_E)), an expert action that the fresh policy finds unlikely has D
near 1, so that row pushes f up hardly at all; under D = sigmoid(f) (--disc-form gail) every row has
D = 0.5. Prints, per seed, the distribution of log pi(a_E|s_E) and the share of expert rows whose
gradient is below 0.01 in magnitude (D > 0.99).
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
import mujoco_demos as md  # noqa: E402
from mujoco_nets import make_sac  # noqa: E402


@dataclasses.dataclass
class Cli:
    env_id: str = "Hopper-v4"
    """task whose demonstrations are read"""
    seeds: tuple[int, ...] = (0, 5, 10)
    """actor initialisation seeds (as meirl_mujoco.py --seed)"""
    num_expert_trajs: int = 10
    """expert trajectories, as in the run"""


def saturation(env_id: str, seed: int, num_expert_trajs: int) -> dict:
    args = mm.resolve_defaults(mm.Args(env_id=env_id, seed=seed, num_expert_trajs=num_expert_trajs))
    env = md.make_env(args.env_id, args.noise_std)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    expert = mm.load_expert(args.env_id, args.noise_std, args.num_expert_trajs, args.demo_path)
    # the same initialisation as the run: the actor is the first network built
    torch.manual_seed(seed)
    sac = make_sac(obs_dim, act_dim, env.action_space.low.astype(np.float32),
                   env.action_space.high.astype(np.float32), (mm.POLICY_HIDDEN, mm.CRITIC_HIDDEN),
                   (args.policy_lr, args.q_lr, mm.ALPHA_LR), mm.INITIAL_ALPHA, "cpu")
    with torch.no_grad():
        log_pi = sac.actor.log_prob(*sac.actor(expert["obs"]), expert["actions"]).squeeze(-1)
        d_airl = torch.sigmoid(-log_pi)  # f = 0
    return {"seed": seed, "rows": len(log_pi), "log_pi_median": float(log_pi.median()),
            "log_pi_min": float(log_pi.min()),
            "share_D_above_0.99": float((d_airl > 0.99).float().mean()),
            "mean_grad_airl": float((1 - d_airl).mean()), "mean_grad_gail": 0.5}


def main(cli: Cli) -> int:
    try:
        rows = [saturation(cli.env_id, s, cli.num_expert_trajs) for s in cli.seeds]
    except md.DemoError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{cli.env_id}, {cli.num_expert_trajs} demonstrations, fresh actor, f = 0")
    print("| seed | expert rows | median log pi(a_E|s_E) | min | share with D > 0.99 (airl) | mean "
          "|df| airl | gail |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['seed']} | {r['rows']} | {r['log_pi_median']:.1f} | {r['log_pi_min']:.0f} | "
              f"{r['share_D_above_0.99']:.2f} | {r['mean_grad_airl']:.3f} | "
              f"{r['mean_grad_gail']:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Cli)))
