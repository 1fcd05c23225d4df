"""The tables and figures of the estimator studies, rebuilt from their committed eval logs (no
training).

    python scripts/estimator_studies.py            # every study below
    python scripts/estimator_studies.py --only results/mujoco/hopper_estimators/hopper_300k

Each study is one call of mujoco_study.py: the table OUT.md and the figure OUT.png of the groups of
run folders, cut at MAX_STEP where runs were extended beyond a common budget. STUDIES is the one
list of them: scripts/rebuild_estimator_study.sh runs it and the tests check that every committed
table is what it makes of the committed logs.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mujoco_study  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
S = "results/mujoco/hopper_estimators"
D = "results/mujoco/defaults_check"
R = "results/mujoco/reduced_budget/runs/Hopper-v4"
P = "results/mujoco/paper_budget/runs"
F = "studies/mujoco/idp_falling/runs"


@dataclasses.dataclass(frozen=True)
class Study:
    out: str
    """OUT of OUT.md and OUT.png, relative to the repository root"""
    env_id: str
    groups: tuple[str, ...]
    """LABEL=GLOB of run folders"""
    max_step: int | None = None


STUDIES = (
    Study(f"{S}/hopper", "Hopper-v4", (
        f"ME-IRL={S}/runs/gail_gp10_seed*", f"DAC={S}/runs/dac_seed*",
        f"ME-IRL former defaults={R}/ME-IRL/seed*",
        f"ME-IRL former defaults + GP 10={R}/ME-IRL-GP10/seed*"), 100_000),
    Study(f"{S}/hopper_seed0_150k", "Hopper-v4", (f"ME-IRL={S}/runs/gail_gp10_seed0",), 150_000),
    Study(f"{S}/hopper_300k", "Hopper-v4",
          (f"ME-IRL={S}/runs/gail_gp10_seed*", f"DAC={S}/runs/dac_seed*"), 300_000),
    Study(f"{D}/inverted_pendulum", "InvertedPendulum-v4", (
        f"ME-IRL={D}/runs/ip_defaults_seed*",
        f"ME-IRL former defaults={P}/InvertedPendulum-v4/ME-IRL/seed*"), 30_000),
    Study(f"{D}/inverted_pendulum_100k", "InvertedPendulum-v4", (
        f"ME-IRL --max-synthetic-ratio 0.5={D}/runs/ip_100k_seed*",
        f"DAC={D}/runs/dac_ip_100k_seed*",
        f"ME-IRL former defaults={P}/InvertedPendulum-v4/ME-IRL/seed*"), 100_000),
    Study(f"{D}/inverted_pendulum_50k", "InvertedPendulum-v4", (
        f"ME-IRL at --total-timesteps 50000, seed 5={D}/runs/ip_50k_seed5",
        f"ME-IRL at the paper's 100k, seed 5={D}/runs/ip_100k_seed5",
        f"ME-IRL at --total-timesteps 50000, seed 10={D}/runs/ip_50k_seed10",
        f"ME-IRL at the paper's 100k, seed 10={D}/runs/ip_100k_seed10")),
    Study(f"{D}/inverted_pendulum_150k", "InvertedPendulum-v4", (
        f"ME-IRL at --total-timesteps 150000, seed 5={D}/runs/ip_150k_seed5",
        f"ME-IRL at the paper's 100k, seed 5={D}/runs/ip_100k_seed5",
        f"ME-IRL at --total-timesteps 50000, seed 5={D}/runs/ip_50k_seed5")),
    Study(f"{D}/inverted_pendulum_share025", "InvertedPendulum-v4", (
        f"ME-IRL at InvertedPendulum's default share 0.25={D}/runs/ip_100k_share025_seed*",
        f"ME-IRL --max-synthetic-ratio 0.5={D}/runs/ip_100k_seed*")),
    Study(f"{D}/hopper_share025", "Hopper-v4", (
        f"ME-IRL --max-synthetic-ratio 0.25={D}/runs/hopper_100k_share025_seed*",
        f"ME-IRL at the defaults (0.5)={S}/runs/gail_gp10_seed*",
        f"ME-IRL at the defaults (0.5), seed 0 at commit 4dc4d2b={D}/runs/hopper_100k_seed0"),
          100_000),
    Study(f"{D}/inverted_double_pendulum", "InvertedDoublePendulum-v4", (
        f"ME-IRL before the normaliser fix={D}/runs/idp_defaults_seed*",
        f"ME-IRL={D}/runs/idp_100k_seed*",
        f"ME-IRL former defaults={P}/InvertedDoublePendulum-v4/ME-IRL/seed*",
        f"DAC flag, former defaults={P}/InvertedDoublePendulum-v4/DAC/seed*"), 30_000),
    Study(f"{D}/inverted_double_pendulum_100k", "InvertedDoublePendulum-v4", (
        f"ME-IRL={D}/runs/idp_100k_seed*", f"DAC={D}/runs/dac_idp_100k_seed*",
        f"ME-IRL former defaults={P}/InvertedDoublePendulum-v4/ME-IRL/seed*",
        f"DAC flag, former defaults={P}/InvertedDoublePendulum-v4/DAC/seed*"), 100_000),
    Study(f"{D}/inverted_double_pendulum_share025", "InvertedDoublePendulum-v4", (
        f"ME-IRL --max-synthetic-ratio 0.25, 30k budget={D}/runs/idp_30k_share025_seed0",
        f"ME-IRL at the defaults (0.5), 30k budget={D}/runs/idp_30k_seed0",
        f"ME-IRL at the defaults (0.5), 100k budget={D}/runs/idp_100k_seed0"), 30_000),
    Study(f"{D}/inverted_double_pendulum_100k_share025", "InvertedDoublePendulum-v4", (
        f"ME-IRL --max-synthetic-ratio 0.25, seed 0={D}/runs/idp_100k_share025_seed0",
        f"ME-IRL at the defaults (0.5), seed 0={D}/runs/idp_100k_seed0",
        f"ME-IRL at the defaults (0.5), seeds 0 5 10={D}/runs/idp_100k_seed*"), 100_000),
    Study(f"{D}/inverted_double_pendulum_100k_share025_60k", "InvertedDoublePendulum-v4", (
        f"ME-IRL --max-synthetic-ratio 0.25, seeds 0 5={D}/runs/idp_100k_share025_seed*",
        f"ME-IRL at the defaults (0.5), seeds 0 5={D}/runs/idp_100k_seed[05]"), 60_000),
    Study(f"{D}/half_cheetah", "HalfCheetah-v4", (f"ME-IRL={D}/runs/cheetah_defaults_seed*",)),
    Study(f"{D}/half_cheetah_300k", "HalfCheetah-v4", (
        f"ME-IRL={D}/runs/cheetah_300k_seed0", f"DAC={D}/runs/dac_cheetah_100k_seed0")),
    Study(f"{D}/half_cheetah_100k", "HalfCheetah-v4", (
        f"ME-IRL={D}/runs/cheetah_[13]00k_seed*", f"DAC={D}/runs/dac_cheetah_100k_seed*"), 100_000),
    Study(f"{D}/half_cheetah_share025", "HalfCheetah-v4", (
        f"ME-IRL --max-synthetic-ratio 0.25, seed 0={D}/runs/cheetah_100k_share025_seed0",
        f"ME-IRL at the defaults (0.5), seeds 5 10 (100k budget)={D}/runs/cheetah_100k_seed*",
        f"ME-IRL at the defaults (0.5), seed 0 (300k budget)={D}/runs/cheetah_300k_seed0"),
          100_000),
    Study(f"{D}/walker2d", "Walker2d-v4", (f"ME-IRL={D}/runs/walker_defaults_seed*",)),
    Study(f"{D}/walker2d_share025", "Walker2d-v4", (
        f"ME-IRL --max-synthetic-ratio 0.25, 100k budget={D}/runs/walker_100k_share025_seed0",
        f"ME-IRL at the defaults (0.5), 100k budget={D}/runs/walker_control_100k_seed0",
        f"ME-IRL at the defaults (0.5), 200k budget={D}/runs/walker_200k_seed0"), 100_000),
    Study(f"{D}/walker2d_100k", "Walker2d-v4", (
        f"ME-IRL={D}/runs/walker_100k_seed*", f"DAC={D}/runs/dac_walker_100k_seed*"), 100_000),
    Study(f"{D}/walker2d_200k", "Walker2d-v4", (
        f"ME-IRL={D}/runs/walker_200k_seed*", f"DAC={D}/runs/dac_walker_200k_seed*")),
    Study(f"{D}/walker2d_200k_share025", "Walker2d-v4", (
        "ME-IRL --max-synthetic-ratio 0.25, seed 10, 200k "
        f"budget={D}/runs/walker_200k_share025_seed10",
        f"ME-IRL at the defaults (0.5), seed 10, 200k budget={D}/runs/walker_200k_seed10"),
          150_000),
    Study(f"{D}/walker2d_300k", "Walker2d-v4", (
        f"ME-IRL (seed 0, extended from 200k)={D}/runs/walker_300k_seed0",
        f"DAC (seed 0, extended from 200k)={D}/runs/dac_walker_300k_seed0")),
    Study("studies/mujoco/idp_falling/idp", "InvertedDoublePendulum-v4", (
        f"defaults={D}/runs/idp_defaults_seed0", f"mask={F}/idp_mask_seed0",
        f"target-centred={F}/idp_centred_seed0", f"mask, target-centred={F}/idp_mask_centred_seed0",
        f"mask, no entropy term={F}/idp_mask_noent_seed0", f"alpha fixed at 1={F}/idp_alpha1_seed0",
        f"gradient penalty 0={F}/idp_gp0_seed0", f"airl, soft-logit={F}/idp_airl_softlogit_seed0",
        f"former estimator={F}/idp_former_seed0", f"no model rollouts={F}/idp_norollouts_seed*",
        f"discriminator sees D_gen={F}/idp_discsyn_seed0",
        f"constant coordinates at unit scale (the fix)={F}/idp_unitscale_seed0",
        f"former estimator, commit 3051216={F}/former_commit_3051216_seed0",
        f"former estimator, commit 3f85a0c~1={F}/former_commit_3f85a0c_1_seed0",
        f"former estimator, committed 100k runs={P}/InvertedDoublePendulum-v4/ME-IRL/seed*")),
)


def rebuild(study: Study, out: Path | None = None) -> int:
    """mujoco_study.py on one study; OUT under the repository root unless `out` is given."""
    groups = tuple(f"{label}={ROOT / pattern}"
                   for label, pattern in (g.split("=", 1) for g in study.groups))
    return mujoco_study.main(
        mujoco_study.Cli(group=groups, env_id=study.env_id, max_step=study.max_step,
                                              out=str(out if out is not None
                                                      else ROOT / study.out)))


@dataclasses.dataclass
class Cli:
    only: tuple[str, ...] = ()
    """rebuild only these studies (their OUT, as in STUDIES); default all"""


def main(cli: Cli) -> int:
    known = {s.out: s for s in STUDIES}
    unknown = [o for o in cli.only if o not in known]
    if unknown:
        print(f"error: unknown study {unknown[0]!r}; known: {', '.join(known)}", file=sys.stderr)
        return 2
    for study in (known[o] for o in cli.only) if cli.only else STUDIES:
        rc = rebuild(study)
        if rc:
            return rc
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Cli)))
