"""GAIL and AIRL, the paper's on-policy baselines, through the imitation library on this project's
tasks.

    .venv-imitation/bin/python scripts/imitation_baselines.py --algo airl --env-id Hopper-v4 \
        --seed 0 --num-expert-trajs 10 --total-timesteps 2000000 \
        --run-dir runs/imitation/airl_hopper_s0

It runs in its own virtual environment (requirements-imitation.txt: imitation 1.0.1 needs gymnasium
0.29; docs/reproduce.md has the command that makes it). The algorithms are the library's
(imitation.algorithms.adversarial.{gail,airl} on stable-baselines3 PPO), with the hyper-parameters
the library ships as its tuned ones for the seals version of the task
(imitation/scripts/config/tuned_hps; the pendulums, which have none, use Hopper's). This script only
connects them to the project: the demonstrations are meirl_mujoco.py's
(mujoco_demos.get_demonstrations: same file, same first N episodes), the environment is the same
stochastic one (mujoco_demos.make_env: same noise wrapper, which imports and behaves the same under
gymnasium 0.29), and eval.csv has meirl_mujoco.py's leading columns (step, return_mean, return_std,
best_return) plus sps and wall_s, evaluated the same way (deterministic policy, the episodes reset
with seeds 10,000,000 + i). Episodes end early (Hopper, Walker2d falling), so the trainers run with
allow_variable_horizon=True.
--resume continues from the last evaluation's checkpoint (policy, reward net and their optimisers;
the PPO rollout in progress and the generator replay buffer start afresh).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# the same noise wrapper and demonstrations as meirl_mujoco.py
import mujoco_demos as md  # noqa: E402
import runfiles as rf  # noqa: E402
from runfiles import UsageError  # noqa: E402

CHECKPOINT_KEYS = ("ppo_zip", "reward_net", "disc_opt", "step", "best_return", "wall_s")

ALGOS = ("gail", "airl")
TUNED_TASK = {"Hopper-v4": "hopper", "HalfCheetah-v4": "half_cheetah", "Walker2d-v4": "walker",
              "InvertedPendulum-v4": "hopper", "InvertedDoublePendulum-v4": "hopper"}
NUM_ENVS = 8  # imitation's train_adversarial default (environment ingredient num_vec)
EVAL_SEED = 10_000_000  # meirl_mujoco.py's evaluation episodes
EVAL_FIELDS = ["step", "return_mean", "return_std", "best_return", "sps", "wall_s"]


# ----------------------------------------------------------------------------------------------
# Pure parts (no imitation import): demonstrations, settings, schedule, log
# ----------------------------------------------------------------------------------------------
def run_info(demos: dict, num_trajs: int) -> dict:
    """rf.run_info with the mean return of the first num_trajs demonstrations, as
    meirl_mujoco.py records it."""
    return rf.run_info(float(np.mean(demos["episode_returns"][:num_trajs])))


def episodes_from_demos(demos: dict, num_trajs: int) -> list[dict]:
    """The first num_trajs episodes of a demonstration file as (obs[T+1], acts[T], terminal)."""
    starts = list(demos["episode_starts"])
    if len(starts) < num_trajs:
        raise UsageError(f"demonstrations hold {len(starts)} trajectories, --num-expert-trajs asks "
                         f"for {num_trajs}")
    ends = starts[1:] + [len(demos["observations"])]
    out = []
    for s, e in list(zip(starts, ends))[:num_trajs]:
        obs = np.concatenate([demos["observations"][s:e], demos["next_observations"][e - 1:e]])
        out.append({"obs": obs, "acts": demos["actions"][s:e],
                    "terminal": bool(demos["terminated"][e - 1])})
    return out


def settings_from_tuned(blob: dict) -> dict:
    """The fields of one of imitation's tuned_hps JSON files that this script uses, as plain values.

    The policy is an SB3 MlpPolicy with the file's net_arch and activation, or imitation's
    FeedForward32Policy (HalfCheetah's files): two hidden layers of 32 per network at SB3's default
    Tanh."""
    net = blob["reward"]["net_cls"]["py/type"].rsplit(".", 1)[1]
    policy = blob["policy"]
    kwargs = policy["policy_kwargs"]
    cls = policy.get("policy_cls", "MlpPolicy")
    if isinstance(cls, dict) and cls.get("py/type", "").endswith(".FeedForward32Policy"):
        net_arch, activation = [32, 32], "Tanh"
    elif cls == "MlpPolicy":
        net_arch = kwargs["net_arch"][0]
        activation = kwargs.get("activation_fn", {}).get("py/type", "Tanh").rsplit(".", 1)[-1]
    else:
        raise UsageError(f"imitation's tuned policy {cls!r} is not one this script builds")
    return {"reward_net": net, "rl_batch_size": int(blob["rl"]["batch_size"]),
            "ppo": dict(blob["rl"]["rl_kwargs"]), "algo": dict(blob["algorithm_kwargs"]),
            "net_arch": net_arch, "activation": activation}


def eval_points(total: int, eval_every: int, round_steps: int) -> list[int]:
    """Env steps after which to evaluate: whole training rounds, every ~eval_every, the last at >=
    total."""
    every = max(1, math.ceil(eval_every / round_steps)) * round_steps
    last = math.ceil(total / round_steps) * round_steps
    return sorted({*range(every, last, every), last})


def read_rows(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def keep_rows_until(path: Path, step: int) -> None:
    """On resume, drop evaluations written after the checkpoint."""
    rows = [r for r in read_rows(path) if int(r["step"]) <= step]
    write_rows(path, rows)


def write_rows(path: Path, rows: list[dict]) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=EVAL_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def parse(argv=None) -> argparse.Namespace:
    class Parser(argparse.ArgumentParser):
        def error(self, message):
            raise UsageError(message)

    p = Parser(description="GAIL / AIRL from the imitation library on this project's stochastic "
                           "MuJoCo tasks.")
    p.add_argument("--algo", required=True, choices=ALGOS, help="gail or airl")
    p.add_argument("--env-id", default="Hopper-v4", choices=sorted(TUNED_TASK),
                   help="one of the five MuJoCo v4 tasks")
    p.add_argument("--noise-std", type=float, default=0.5,
                   help="std of the agent-unknown dynamics noise")
    p.add_argument("--num-expert-trajs", type=int, default=10, help="expert trajectories used")
    p.add_argument("--demo-path",
                   help="demonstration .npz (default: meirl_mujoco.py's cached rollouts)")
    p.add_argument("--seed", type=int, default=0, help="seed of PPO, the reward net and the envs")
    p.add_argument("--total-timesteps", type=int, default=10_000_000,
                   help="env steps (the paper's: 10M)")
    p.add_argument("--eval-every", type=int, default=100_000, help="env steps between evaluations")
    p.add_argument("--eval-episodes", type=int, default=10,
                   help="deterministic-policy episodes per evaluation")
    p.add_argument("--rl-batch-size", type=int,
                   help="PPO steps per round over all envs (default: tuned)")
    p.add_argument("--num-envs", type=int, default=NUM_ENVS, help="parallel training envs")
    p.add_argument("--run-dir", required=True, help="output folder")
    p.add_argument("--resume", action="store_true", help="continue from run_dir/checkpoint.pt")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    a = p.parse_args(argv)
    for name in ("num_expert_trajs", "total_timesteps", "eval_every", "eval_episodes", "num_envs",
                 "threads"):
        if getattr(a, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(a, name)}")
    rf.check_seed(a.seed)
    if a.rl_batch_size is not None and a.rl_batch_size < a.num_envs:
        raise UsageError(f"--rl-batch-size must be >= --num-envs ({a.num_envs}), got "
                         f"{a.rl_batch_size}")
    if not (math.isfinite(a.noise_std) and a.noise_std >= 0):
        raise UsageError(f"--noise-std must be a finite number >= 0, got {a.noise_std}")
    run_dir = Path(a.run_dir)
    if a.resume and not (run_dir / "checkpoint.pt").is_file():
        raise UsageError(f"--resume given but {run_dir / 'checkpoint.pt'} does not exist")
    if not a.resume and run_dir.exists() and any(run_dir.iterdir()):
        raise UsageError(f"{run_dir} already holds a run: pass --resume to continue it or choose "
                         "another --run-dir")
    return a


# ----------------------------------------------------------------------------------------------
# Training (imitation venv)
# ----------------------------------------------------------------------------------------------
def tuned(algo: str, env_id: str) -> dict:
    import imitation.scripts.config as cfg

    path = (Path(cfg.__file__).parent / "tuned_hps"
            / f"{algo}_seals_{TUNED_TASK[env_id]}_best_hp_eval.json")
    return settings_from_tuned(json.loads(path.read_text()))


def ppo_generator(a: argparse.Namespace, s: dict, venv, ck: dict | None, run_dir: Path,
                  demos: dict):
    """The PPO generator: the checkpoint's on --resume, else a fresh one at the tuned settings
    `s`, with the run's args.json and run_info.json written beside it."""
    import torch
    from imitation.policies.base import NormalizeFeaturesExtractor
    from imitation.util.networks import RunningNorm
    from stable_baselines3 import PPO

    if ck is not None:
        return PPO.load(io.BytesIO(ck["ppo_zip"]), env=venv, device="cpu")
    batch = a.rl_batch_size or s["rl_batch_size"]
    learner = PPO("MlpPolicy", venv, n_steps=batch // a.num_envs, seed=a.seed, device="cpu",
                  verbose=0, policy_kwargs=dict(
                      activation_fn=getattr(torch.nn, s["activation"]), net_arch=s["net_arch"],
                      features_extractor_class=NormalizeFeaturesExtractor,
                      features_extractor_kwargs=dict(normalize_class=RunningNorm)),
                  **s["ppo"])
    (run_dir / "args.json").write_text(json.dumps({**vars(a), "tuned": s}, indent=2) + "\n")
    (run_dir / "run_info.json").write_text(
        json.dumps(run_info(demos, a.num_expert_trajs), indent=2) + "\n")
    return learner


def adversarial_trainer(a: argparse.Namespace, s: dict, trajs: list, venv, learner,
                        run_dir: Path):
    """(GAIL or AIRL trainer of `learner` on `trajs`, its normalised reward net), at the tuned
    settings `s`, logging to run_dir/imitation_log."""
    from imitation.algorithms.adversarial.airl import AIRL
    from imitation.algorithms.adversarial.gail import GAIL
    from imitation.rewards.reward_nets import (BasicRewardNet, BasicShapedRewardNet,
                                               NormalizedRewardNet)
    from imitation.util import logger as imit_logger
    from imitation.util.networks import RunningNorm

    net_cls = {"BasicRewardNet": BasicRewardNet,
               "BasicShapedRewardNet": BasicShapedRewardNet}[s["reward_net"]]
    reward_net = NormalizedRewardNet(net_cls(venv.observation_space, venv.action_space,
                                             normalize_input_layer=RunningNorm),
                                     normalize_output_layer=RunningNorm)
    trainer_cls = GAIL if a.algo == "gail" else AIRL
    trainer = trainer_cls(demonstrations=trajs, venv=venv, gen_algo=learner, reward_net=reward_net,
                          allow_variable_horizon=True, init_tensorboard=False,
                          custom_logger=imit_logger.configure(str(run_dir / "imitation_log"),
                                                              ["csv"]), **s["algo"])
    return trainer, reward_net


def train(a: argparse.Namespace) -> None:
    import torch
    from imitation.data import types
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(a.threads)
    np.random.seed(a.seed)
    torch.manual_seed(a.seed)
    run_dir = Path(a.run_dir)
    demos = md.get_demonstrations(a.env_id, a.noise_std, a.num_expert_trajs, 0, path=a.demo_path)
    trajs = [types.Trajectory(obs=e["obs"], acts=e["acts"], infos=None, terminal=e["terminal"])
             for e in episodes_from_demos(demos, a.num_expert_trajs)]
    s = tuned(a.algo, a.env_id)
    # the discriminator's demo batch cannot exceed the demonstrations (10 short Hopper episodes can
    # hold fewer)
    s["algo"]["demo_batch_size"] = min(s["algo"]["demo_batch_size"],
                                       sum(len(t.acts) for t in trajs))
    venv = DummyVecEnv([lambda: md.make_env(a.env_id, a.noise_std) for _ in range(a.num_envs)])
    venv.seed(a.seed)
    ckpt = run_dir / "checkpoint.pt"
    run_dir.mkdir(parents=True, exist_ok=True)
    ck = rf.load_checkpoint(ckpt) if a.resume else None
    if ck is not None and not set(CHECKPOINT_KEYS) <= set(ck):
        raise UsageError(f"{ckpt} is not a checkpoint of this script: it cannot be resumed")
    learner = ppo_generator(a, s, venv, ck, run_dir, demos)
    trainer, reward_net = adversarial_trainer(a, s, trajs, venv, learner, run_dir)
    step, best, wall_before = 0, -math.inf, 0.0
    if ck is not None:
        reward_net.load_state_dict(ck["reward_net"])
        trainer._disc_opt.load_state_dict(ck["disc_opt"])
        step, best, wall_before = ck["step"], ck["best_return"], ck["wall_s"]
        keep_rows_until(run_dir / "eval.csv", step)
        print(f"resumed {ckpt} at step {step}", flush=True)
    writer = rf.tb_writer(run_dir, step, ck is not None, a)  # a Namespace: no --track here
    eval_env = md.make_env(a.env_id, a.noise_std)
    round_steps = learner.n_steps * a.num_envs
    rows = read_rows(run_dir / "eval.csv")
    t0 = time.time()
    for target in (p for p in eval_points(a.total_timesteps, a.eval_every, round_steps)
                   if p > step):
        t_chunk = time.time()
        trainer.train(target - step)
        sps = (target - step) / max(1e-9, time.time() - t_chunk)
        step = target
        rets = [episode_return(learner, eval_env, EVAL_SEED + i) for i in range(a.eval_episodes)]
        best = max(best, float(np.mean(rets)))
        wall = wall_before + time.time() - t0
        rows.append({"step": step, "return_mean": f"{np.mean(rets):.6g}",
                     "return_std": f"{np.std(rets):.6g}", "best_return": f"{best:.6g}",
                     "sps": f"{sps:.6g}", "wall_s": f"{wall:.6g}"})
        # the log first, then one checkpoint file (PPO inside it): a kill anywhere leaves a
        # checkpoint whose policy and reward net belong to the same step, and a resume cuts the log
        # back to that step
        write_rows(run_dir / "eval.csv", rows)
        rf.tb_eval(writer, {"step": step, "return_mean": float(np.mean(rets)),
                            "return_std": float(np.std(rets)), "best_return": best})
        writer.add_scalar("charts/SPS", sps, step)
        writer.flush()  # on disk before the checkpoint, which a resume purges back to
        ppo_zip = io.BytesIO()
        learner.save(ppo_zip)
        rf.atomic_save({"ppo_zip": ppo_zip.getvalue(), "reward_net": reward_net.state_dict(),
                        "disc_opt": trainer._disc_opt.state_dict(), "step": step,
                        "best_return": best, "wall_s": wall},
                       ckpt)
        print(f"step {step}/{a.total_timesteps}: return {np.mean(rets):.1f} +- {np.std(rets):.1f} "
              f"(best {best:.1f}), {sps:.0f} sps, ETA "
              f"{(a.total_timesteps - step) / max(sps, 1e-9) / 60:.0f} min", flush=True)
    writer.close()
    eval_env.close()
    venv.close()


def episode_return(learner, env, seed: int) -> float:
    obs, _ = env.reset(seed=seed)
    done, ret = False, 0.0
    while not done:
        action, _ = learner.predict(obs, deterministic=True)
        obs, r, term, trunc, _ = env.step(action)
        ret += float(r)
        done = term or trunc
    return ret


def main(argv=None) -> int:
    try:
        a = parse(argv)
        train(a)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ImportError as e:
        print(f"error: {e.name} is missing: run this script with the imitation venv "
              "(docs/reproduce.md)",
              file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
