"""What an atari_expert.py policy does: one whole game's actions, score and lost lives, and the
spread of its value and entropy over frames of uniform-random play.

    python scripts/atari_policy_probe.py \
        results/atari/expert_training/battlezone_lifeloss_best/best_agent.pt \
        --game BattleZone --seed 1000001

The game is played as atari_expert.py's evaluation plays it (the same env and frame stack, actions
sampled with torch seeded by --seed) but capped at --max-steps agent steps (ALE's own cap, 27,000,
by default) instead of the demonstrations' 10,000. The probe frames are --probe-frames steps of
uniform-random play (reset seed --seed + 1, numpy's generator seeded with --seed): a policy whose
value barely moves and whose entropy is near 0 on them ignores what it sees.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import atari_expert  # noqa: E402
from runfiles import UsageError, run_cli  # noqa: E402


@dataclasses.dataclass
class Args:
    policy: tyro.conf.Positional[str]
    """policy weights written by atari_expert.py (best_agent.pt, agent.pt or ppo_agent.pt)"""
    game: str = "BattleZone"
    """Atari game, SpaceInvaders or BattleZone"""
    seed: int = 1_000_001
    """reset and action-draw seed (atari_expert.py's final episodes use seed + 1e6 + i)"""
    max_steps: int = 27_000
    """cap on the game in agent steps"""
    probe_frames: int = 400
    """steps of uniform-random play whose observations probe the value and the entropy"""


def play_game(agent: atari_expert.Agent, args: Args) -> dict:
    """One game with sampled actions: score, length, lost lives and how often each action was
    taken."""
    torch.manual_seed(args.seed)
    env = atari_expert.StackedEnv(args.game, args.seed, 4)
    obs, counts, lives_lost = env.reset(), np.zeros(agent.actor.out_features, np.int64), 0
    for _ in range(args.max_steps):
        with torch.no_grad():
            logits, _ = agent(torch.as_tensor(obs)[None])
        a = int(torch.distributions.Categorical(logits=logits).sample())
        counts[a] += 1
        obs, _, term, trunc = env.step(a)
        lives_lost += env.life_lost
        if term or trunc:
            break
    return dict(game_return=env.ret, steps=int(counts.sum()), lives_lost=int(lives_lost),
                action_counts=counts.tolist(), most_frequent_action=int(counts.argmax()),
                most_frequent_share=float(counts.max() / counts.sum()))


def probe(agent: atari_expert.Agent, args: Args) -> dict:
    """Value and entropy of the policy over frames of uniform-random play."""
    env = atari_expert.StackedEnv(args.game, args.seed + 1, 4)
    rng, frames = np.random.default_rng(args.seed), [env.reset()]
    n_actions = agent.actor.out_features
    for _ in range(args.probe_frames):
        obs, _, term, trunc = env.step(int(rng.integers(n_actions)))
        frames.append(env.reset() if term or trunc else obs)
    with torch.no_grad():
        logits, value = agent(torch.as_tensor(np.stack(frames)))
    entropy = torch.distributions.Categorical(logits=logits).entropy()
    return dict(probe_frames=len(frames), value_mean=float(value.mean()),
                value_std=float(value.std()), entropy_mean=float(entropy.mean()),
                entropy_max=float(np.log(n_actions)))


def main(args: Args) -> None:
    if args.game not in atari_expert.PAPER_EXPERT_RETURN:
        raise UsageError(f"unknown game {args.game!r}; choose one of "
                         f"{', '.join(atari_expert.PAPER_EXPERT_RETURN)}")
    if args.max_steps < 1 or args.probe_frames < 1:
        raise UsageError("--max-steps and --probe-frames must be >= 1")
    if not Path(args.policy).is_file():
        raise UsageError(f"{args.policy} is not a file")
    torch.set_num_threads(1)
    n_actions = int(atari_expert.make_env(args.game, args.seed).action_space.n)
    agent = atari_expert.load_agent(Path(args.policy), n_actions, 4)
    print(json.dumps(dict(policy=args.policy, game=args.game, seed=args.seed,
                          **play_game(agent, args), **probe(agent, args))))


if __name__ == "__main__":
    sys.exit(run_cli(main, Args))
