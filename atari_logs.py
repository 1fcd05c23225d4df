"""The Atari learners' run-folder formats: the columns of eval.csv and progress.csv, what a resume
may change, the checkpoint check, the ETA and the last line (meirl_atari.py and
variants/atari_variants.py)."""

from __future__ import annotations

import time
from pathlib import Path

from runfiles import UsageError, load_checkpoint

EVAL_COLUMNS = ["global_step", "frames", "wall_s", "return_mean", "return_std", "returns",
                "length_mean", "lengths", "greedy_return_mean", "greedy_return_std",
                "greedy_returns", "greedy_lengths"]
PROGRESS_COLUMNS = ["global_step", "wall_s", "sps", "episode_return", "disc_loss", "q_loss",
                    "actor_loss", "entropy", "alpha", "reward_mean", "wm_loss", "kl",
                    "episode_length", "prior_grad_norm"]
# fields a resumed run may change: they do not alter what the run computes up to its budget
RESUME_IGNORES = ("resume", "run_dir", "threads", "checkpoint_every")
GROW_NOTE = " (args.json keeps the original; resumes.jsonl records this)"


def read_run_checkpoint(path: Path, device) -> dict:
    """runfiles.load_checkpoint plus the check that it is a checkpoint of this learner."""
    ck = load_checkpoint(path, map_location=device)
    if not isinstance(ck, dict) or any(k not in ck for k in ("args", "global_step", "buffer")):
        raise UsageError(f"{path} is not a meirl_atari.py checkpoint")
    return ck


def eval_scalars(row: dict) -> dict:
    """An evaluation row as runfiles.tb_eval takes it: the sampled policy's return_mean and length
    (eval/return, eval/length), every other number under its name; the step counters and the
    lists of returns and lengths stay in eval.csv."""
    numbers = {k: v for k, v in row.items() if isinstance(v, (int, float))
               and k not in ("global_step", "frames", "length_mean")}
    return dict(numbers, step=row["global_step"], length=row["length_mean"])


def eta_text(step: int, total: int, learn_step0, learn_t0, now: float | None = None) -> str:
    """The time left at the wall-clock rate since the first update; none before it."""
    if learn_step0 is None or step <= learn_step0:
        return "ETA after the first update"
    rate = (step - learn_step0) / max((time.time() if now is None else now) - learn_t0, 1e-9)
    return f"ETA {(total - step) / rate / 60:.0f} min"


def done_line(summary: dict) -> str:
    """The last line of a run: its steps and the learning-phase speed of summary.json."""
    if not summary["learning_steps"]:
        return f"done: {summary['global_step']} steps, no learning steps timed"
    return (f"done: {summary['global_step']} steps, learning-phase SPS "
            f"{summary['learning_sps_wall']:.3g} (wall), "
            f"{summary['learning_sps_cpu']:.3g} (per CPU second)")
