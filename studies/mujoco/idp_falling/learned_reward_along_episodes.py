"""Does a run's learned reward pay for ending the episode early? Reads a run's checkpoint, no
training.

    python studies/mujoco/idp_falling/learned_reward_along_episodes.py runs/idp/idp_mask_seed0 \
        --episodes 10
    # keep what it reads (small)
    python studies/mujoco/idp_falling/learned_reward_along_episodes.py RUN --extract RUN/nets.pt

Scores, under the run's learned SAC reward, (1) the expert's demonstrations, (2) episodes of the
run's own deterministic policy on the true noisy env, and prints per source: episode length, the
learned reward per step (split into the first steps of the episode and its last three), and the
discounted learned return sum_t gamma^t r_t including the absorbing state's value after a fall
(--terminal-handling absorbing) or nothing (mask), and the run's critic Q on the expert's (s, a):
the value it should approximate is of the size of those returns. A source whose discounted learned
return is higher while its episodes are shorter is the evidence that falling pays under that reward.

f here uses the observed next state, f = R + gamma (1 - done) phi(s') - phi(s) (the
sampled-next-state estimate), not the model's expectation E_T[phi(s')] the run trained with: an
approximation, stated in the output.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
import meirl_mujoco as mm  # noqa: E402
import mujoco_demos as md  # noqa: E402
import variants.mujoco_variants as vm  # noqa: E402
from mujoco_nets import make_sac  # noqa: E402
from runfiles import UsageError, atomic_save, load_checkpoint, run_cli  # noqa: E402


@dataclasses.dataclass
class Cli:
    run_dir: tyro.conf.Positional[Path]
    """a run folder of meirl_mujoco.py or variants/mujoco_variants.py holding args.json and
    checkpoint.pt (or the nets.pt --extract wrote)"""
    episodes: int = 10
    """episodes of the run's policy to score (seeds from the evaluation's base)"""
    extract: Path | None = None
    """also write the actor and reward networks (all this script reads) to this new file"""


NETS = ("step", "actor", "qf1", "reward_net", "potential_net", "absorbing", "disc_norm")


def learned_rewards(shaped, actor, args, obs, act, next_obs, term):
    """The run's SAC reward of each transition (the observed s' stands in for E_T)."""
    with torch.no_grad():
        f = shaped(obs, act, next_obs[None], term.view(1, -1))
        return vm.sac_reward(f, actor.log_prob(*actor(obs), act), args).squeeze(-1).numpy()


def summarise(name, episodes, r_abs, gamma):
    """episodes: list of (rewards [T], terminated at the end)."""
    lengths = [len(r) for r, _ in episodes]
    disc = [float(np.sum(r * gamma ** np.arange(len(r))))
            + (gamma ** len(r) * r_abs / (1 - gamma) if t else 0.0)
            for r, t in episodes]
    early = np.concatenate([r[:-3] for r, _ in episodes if len(r) > 3] or [np.array([np.nan])])
    late = np.concatenate([r[-3:] for r, _ in episodes])
    return (f"| {name} | {len(episodes)} | {np.mean(lengths):.1f} | {np.mean(early):.3f} | "
            f"{np.mean(late):.3f} | {np.mean(disc):.2f} +- {np.std(disc):.2f} |")


def critic_line(qf1, expert, starts, low, high) -> str:
    """The critic's Q at the expert's (s, a), beside the discounted learned returns it should match,
    and Q at the expert's first states for constant actions from the lower to the upper bound (all
    dimensions alike)."""
    obs0 = expert["obs"][starts]
    with torch.no_grad():
        q_expert = float(qf1(expert["obs"], expert["actions"]).mean())
        sweep = [float(qf1(obs0, torch.as_tensor(low + c * (high - low),
                                                 dtype=torch.float32).expand(len(obs0), -1)).mean())
                 for c in np.linspace(0.0, 1.0, 5)]
    return (f"critic: mean Q(s_E, a_E) {q_expert:.1f}; at the expert's first states, constant "
            f"actions from the lower to the upper bound: {', '.join(f'{q:.1f}' for q in sweep)}")


def main(cli: Cli) -> int:
    ckpt = next(
        (p for p in (cli.run_dir / "checkpoint.pt", cli.run_dir / "nets.pt") if p.is_file()), None)
    if not (cli.run_dir / "args.json").is_file() or ckpt is None:
        raise UsageError(f"{cli.run_dir} holds no args.json and checkpoint.pt (or nets.pt) of an "
                         f"ME-IRL run")
    if cli.extract is not None and cli.extract.exists():
        raise UsageError(f"{cli.extract} exists; choose a new file for --extract")
    args = vm.stored_args(cli.run_dir)  # the engine's Args: a teaching-file run at its defaults
    ck = load_checkpoint(ckpt) if ckpt.name == "checkpoint.pt" else torch.load(ckpt,
                                                                               weights_only=True)
    if cli.extract is not None:
        atomic_save({k: ck[k] for k in NETS}, cli.extract, checkpoint=False)
    env = md.make_env(args.env_id, args.noise_std, args.noise_mode)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    # the run's network sizes, as it built them
    sac = make_sac(obs_dim, act_dim, low, high, (args.policy_hidden, args.critic_hidden),
                   (args.policy_lr, args.q_lr, args.alpha_lr), args.alpha, "cpu")
    actor, qf1 = sac.actor, sac.qf1
    actor.load_state_dict(ck["actor"])
    qf1.load_state_dict(ck["qf1"])
    shaped = vm.VariantReward(obs_dim, act_dim, args.disc_hidden, args.reward_shaping, args.gamma,
                              actor.action_scale, actor.action_bias)
    for name, module in shaped.parts().items():
        module.load_state_dict(ck[name])
    absorbing = args.terminal_handling == "absorbing"
    logit = shaped.absorbing.logit.detach()
    r_abs = float(vm.absorbing_reward(logit, args.policy_reward)) if absorbing else 0.0

    expert = mm.load_expert(args.env_id, args.noise_std, args.num_expert_trajs, args.demo_path,
                            args.noise_mode, args.demo_seed)
    term_exp = expert["terminated"].view(-1).numpy()
    starts = expert["episode_starts"]
    ends = np.r_[starts[1:] - 1, len(term_exp) - 1]
    r_exp = learned_rewards(shaped, actor, args, expert["obs"], expert["actions"],
                            expert["next_obs"], expert["terminated"])
    exp_eps = [(r_exp[s:e + 1], bool(term_exp[e])) for s, e in zip(starts, ends)]

    pol_eps = []
    for ep in md.policy_episodes(env, actor.act, cli.episodes, mm.EVAL_SEED_BASE):
        cols = [torch.as_tensor(ep[k], dtype=torch.float32) for k in ("obs", "act", "next_obs")]
        term = torch.as_tensor(ep["term"], dtype=torch.bool)
        pol_eps.append((learned_rewards(shaped, actor, args, *cols, term), bool(ep["term"][-1])))

    print(f"{cli.run_dir}: step {ck['step']}, {args.env_id}, --terminal-handling "
          f"{args.terminal_handling}, --policy-reward {args.policy_reward}; absorbing reward per "
          f"step {r_abs:.3f}; f from the observed s'")
    print(critic_line(qf1, expert, starts, low, high))
    print("| source | episodes | mean length | reward per step, before the last 3 | last 3 steps | "
          "discounted learned return |")
    print("|---|---:|---:|---:|---:|---:|")
    print(summarise("expert demonstrations", exp_eps, r_abs, args.gamma))
    print(summarise("the run's policy, deterministic", pol_eps, r_abs, args.gamma))
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main, Cli))
