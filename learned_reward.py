"""A learned reward as a file: exported from a ME-IRL run (any of its checkpoints), frozen, and
used as SAC's only reward to judge it as a reward (issue: does it teach a fresh agent?).

    python learned_reward.py RUN_DIR                  # writes RUN_DIR/reward.pt from checkpoint.pt
    python sac_expert.py --env-id Hopper-v4 --reward-from RUN_DIR --reward-part f

reward.pt holds what the reward needs and nothing of the policy: R and phi with their input
normaliser, the absorbing state's logit, the run's arguments (shaping form, gamma, widths) and,
for f = R + gamma E_T[phi(s')] - phi(s), the transition model with its elites.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import variants.mujoco_variants as vm  # noqa: E402
from mujoco_demos import make_env, terminal_fn  # noqa: E402
from mujoco_nets import GaussianEnsemble  # noqa: E402
from runfiles import UsageError, atomic_save, load_checkpoint  # noqa: E402

FORMAT = "meirl-reward/1"
PARTS = ("reward_net", "potential_net", "absorbing", "disc_norm", "model")


def export(run_dir, checkpoint: str = "checkpoint.pt") -> Path:
    """RUN_DIR/reward.pt from one of the run's checkpoints."""
    run_dir = Path(run_dir)
    if not (run_dir / "args.json").is_file() or not (run_dir / checkpoint).is_file():
        raise UsageError(f"{run_dir} holds no ME-IRL run with {checkpoint} and args.json")
    args = vm.stored_args(run_dir)
    if args.plain_sac:
        raise UsageError(f"{run_dir} is a --plain-sac run: it learned no reward")
    ck = load_checkpoint(run_dir / checkpoint, map_location="cpu")
    out = {"format": FORMAT, "step": ck["step"], "args": dataclasses.asdict(args),
           **{k: ck[k] for k in PARTS}}
    atomic_save(out, run_dir / "reward.pt", checkpoint=False)
    return run_dir / "reward.pt"


class FrozenReward:
    """The exported reward, its weights never trained: R(s, a), or f with E_T over the run's model.
    f draws model samples from its own generator state, so it leaves the trainer's RNGs alone and
    a resumed trainer continues it exactly (`rng_state`)."""

    def __init__(self, path, part: str = "f", seed: int = 0):
        saved = torch.load(path, map_location="cpu", weights_only=False)
        if saved.get("format") != FORMAT:
            raise UsageError(f"{path} is not a learned-reward file ({FORMAT})")
        a = vm.Args(**saved["args"])
        env = make_env(a.env_id, 0.0)
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
        low, high = env.action_space.low, env.action_space.high
        env.close()
        scale = torch.as_tensor((high - low) / 2.0, dtype=torch.float32)
        bias = torch.as_tensor((high + low) / 2.0, dtype=torch.float32)
        with torch.random.fork_rng():  # building the modules draws initial weights: not ours
            self.shaped = vm.VariantReward(obs_dim, act_dim, a.disc_hidden, a.reward_shaping,
                                           a.gamma, scale, bias)
            self.model = GaussianEnsemble(a.ensemble_size, obs_dim, act_dim, a.model_hidden,
                                          a.num_elites)
        for k, m in {**self.shaped.parts(), "model": self.model}.items():
            m.load_state_dict(saved[k])
            m.requires_grad_(False)
        self.args, self.part, self.env_id, self.step = a, part, a.env_id, saved["step"]
        self.is_terminal = terminal_fn(a.env_id)
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.rng_state = torch.get_rng_state()

    def tensors(self) -> dict:
        """Every weight and buffer of the reward, for checking that nothing moved."""
        mods = {**self.shaped.parts(), "model": self.model}
        return {f"{k}.{n}": t for k, m in mods.items() for n, t in m.state_dict().items()}

    @torch.no_grad()
    def __call__(self, obs, act, next_obs, terminated) -> float:
        """The reward of one transition (numpy arrays; next_obs and terminated serve the
        sampled-next-state form)."""
        o, a, o2 = (torch.as_tensor(np.asarray(x), dtype=torch.float32)[None]
                    for x in (obs, act, next_obs))
        if self.part == "R":
            return float(self.shaped.R(o, a))
        d = torch.as_tensor([[bool(terminated)]])
        with torch.random.fork_rng():
            torch.set_rng_state(self.rng_state)
            nxt = vm.next_states_for_f(self.args.reward_shaping, self.model, self.is_terminal, o, a,
                                       o2, d, self.args.num_next_state_samples)
            self.rng_state = torch.get_rng_state()
        return float(self.shaped(o, a, *nxt))


def reward_file(source) -> Path:
    """reward.pt itself, or a run folder's reward.pt (exported from its checkpoint if absent)."""
    source = Path(source)
    if source.is_file():
        return source
    if (source / "reward.pt").is_file():
        return source / "reward.pt"
    return export(source)


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(description="Export a ME-IRL run's learned reward to reward.pt.")
    p.add_argument("run_dir", help="a run folder of meirl_mujoco.py or variants/mujoco_variants.py")
    p.add_argument("--checkpoint", default="checkpoint.pt", help="which checkpoint of the run")
    a = p.parse_args(argv)
    try:
        print(export(a.run_dir, a.checkpoint))
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
