"""A learned reward as a file: exported from a ME-IRL run (any of its checkpoints), frozen, and
SAC's only reward, to judge it as a reward: does it teach a fresh agent?

    python learned_reward.py --reward-from RUN_DIR --export-only   # RUN_DIR/reward.pt
    python learned_reward.py --env-id Hopper-v4 --reward-from RUN_DIR --reward-part f

The second trains sac_expert.py's SAC from scratch on the frozen reward (every sac_expert.py flag
applies), with no discriminator and no access to the env's reward, which is only logged.

reward.pt holds what the reward needs and nothing of the policy: R and phi with their input
normaliser, the absorbing state's logit, the run's arguments (shaping form, gamma, widths) and,
for f = R + gamma E_T[phi(s')] - phi(s), the transition model with its elites.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Literal

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import sac_expert as se  # noqa: E402
import variants.mujoco_variants as vm  # noqa: E402
from mujoco_demos import make_env, terminal_fn  # noqa: E402
from mujoco_nets import GaussianEnsemble  # noqa: E402
from runfiles import UsageError, atomic_save, load_checkpoint, run_cli  # noqa: E402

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


@dataclasses.dataclass
class Args(se.Args):
    """SAC from scratch on a frozen learned reward: sac_expert.py's flags and these."""

    reward_from: str = ""  # a ME-IRL run folder (its reward.pt is exported if absent), or reward.pt
    reward_part: Literal["R", "f"] = "f"  # R(s, a) alone, or f = R + gamma E_T[phi(s')] - phi(s)
    export_only: bool = False  # write the run's reward.pt and stop


def main(args: Args) -> int:
    if not args.reward_from or not Path(args.reward_from).exists():
        raise UsageError(f"--reward-from {args.reward_from or '(none)'} does not exist")
    if args.ship:
        raise UsageError("--ship publishes experts of the true reward; drop it here")
    path = reward_file(args.reward_from)
    if args.export_only:
        print(path)
        return 0
    learned = FrozenReward(path, args.reward_part, args.seed)
    if learned.env_id != args.env_id:
        raise UsageError(f"--reward-from {args.reward_from} learned a reward on {learned.env_id}, "
                         f"not on --env-id {args.env_id}")
    if args.run_dir is None:
        name = path.parent.name
        args = dataclasses.replace(args, run_dir=f"runs/reoptimised/{name}__{args.reward_part}"
                                                 f"__std{args.noise_std:g}__seed{args.seed}")
    return se.main(args, learned)


if __name__ == "__main__":
    sys.exit(run_cli(main, Args))
