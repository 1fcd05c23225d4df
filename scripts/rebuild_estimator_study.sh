#!/usr/bin/env bash
# Rebuild the tables and figures of results/mujoco/hopper_estimators/, results/mujoco/defaults_check/ and
# results/mujoco/idp_falling/
# from their committed eval logs (no training).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
S=results/mujoco/hopper_estimators
D=results/mujoco/defaults_check
R=results/mujoco/reduced_budget/runs/Hopper-v4
$PY scripts/mujoco_study.py --env-id Hopper-v4 --max-step 100000 --out $S/hopper --group \
    "ME-IRL=$S/runs/gail_gp10_seed*" "DAC=$S/runs/dac_seed*" \
    "ME-IRL former defaults=$R/ME-IRL/seed*" "ME-IRL former defaults + GP 10=$R/ME-IRL-GP10/seed*"
$PY scripts/mujoco_study.py --env-id Hopper-v4 --max-step 150000 --out $S/hopper_seed0_150k --group "ME-IRL=$S/runs/gail_gp10_seed0"
$PY scripts/mujoco_study.py --env-id Hopper-v4 --max-step 300000 --out $S/hopper_300k --group \
    "ME-IRL=$S/runs/gail_gp10_seed*" "DAC=$S/runs/dac_seed*"
$PY scripts/hopper_diagnostics.py $S/runs/*/ $R/*/seed0/ > $S/diagnostics.md
$PY scripts/expert_saturation.py --env-id Hopper-v4 > $S/expert_saturation.md
$PY scripts/mujoco_study.py --env-id InvertedPendulum-v4 --max-step 30000 --out $D/inverted_pendulum --group \
    "ME-IRL=$D/runs/ip_defaults_seed*" "ME-IRL former defaults=results/mujoco/paper_budget/runs/InvertedPendulum-v4/ME-IRL/seed*"
$PY scripts/mujoco_study.py --env-id InvertedDoublePendulum-v4 --max-step 30000 --out $D/inverted_double_pendulum --group \
    "ME-IRL before the normaliser fix=$D/runs/idp_defaults_seed*" "ME-IRL=$D/runs/idp_100k_seed*" \
    "ME-IRL former defaults=results/mujoco/paper_budget/runs/InvertedDoublePendulum-v4/ME-IRL/seed*" \
    "DAC flag, former defaults=results/mujoco/paper_budget/runs/InvertedDoublePendulum-v4/DAC/seed*"
$PY scripts/mujoco_study.py --env-id InvertedDoublePendulum-v4 --max-step 100000 --out $D/inverted_double_pendulum_100k --group \
    "ME-IRL=$D/runs/idp_100k_seed*" \
    "ME-IRL former defaults=results/mujoco/paper_budget/runs/InvertedDoublePendulum-v4/ME-IRL/seed*" \
    "DAC flag, former defaults=results/mujoco/paper_budget/runs/InvertedDoublePendulum-v4/DAC/seed*"
if compgen -G "$D/runs/cheetah_defaults_seed*" > /dev/null; then
    $PY scripts/mujoco_study.py --env-id HalfCheetah-v4 --out $D/half_cheetah --group "ME-IRL=$D/runs/cheetah_defaults_seed*"
fi
if compgen -G "$D/runs/walker_defaults_seed*" > /dev/null; then
    $PY scripts/mujoco_study.py --env-id Walker2d-v4 --out $D/walker2d --group "ME-IRL=$D/runs/walker_defaults_seed*"
fi
for run in $D/runs/idp_defaults_seed0 results/mujoco/idp_falling/runs/idp_mask_seed0 results/mujoco/idp_falling/runs/idp_mask_centred_seed0 \
        results/mujoco/idp_falling/runs/idp_norollouts_seed0 results/mujoco/idp_falling/runs/idp_unitscale_seed0; do
    $PY scripts/learned_reward_along_episodes.py $run
    echo
done > results/mujoco/idp_falling/learned_reward.md
I=results/mujoco/idp_falling/runs
$PY scripts/mujoco_study.py --env-id InvertedDoublePendulum-v4 --out results/mujoco/idp_falling/idp --group \
    "defaults=$D/runs/idp_defaults_seed0" "mask=$I/idp_mask_seed0" "target-centred=$I/idp_centred_seed0" \
    "mask, target-centred=$I/idp_mask_centred_seed0" "mask, no entropy term=$I/idp_mask_noent_seed0" \
    "alpha fixed at 1=$I/idp_alpha1_seed0" "gradient penalty 0=$I/idp_gp0_seed0" \
    "airl, soft-logit=$I/idp_airl_softlogit_seed0" "former estimator=$I/idp_former_seed0" \
    "no model rollouts=$I/idp_norollouts_seed*" "discriminator sees D_gen=$I/idp_discsyn_seed0" \
    "constant coordinates at unit scale (the fix)=$I/idp_unitscale_seed0" "former estimator, commit 3051216=$I/former_commit_3051216_seed0" "former estimator, commit 3f85a0c~1=$I/former_commit_3f85a0c_1_seed0" \
    "former estimator, committed 100k runs=results/mujoco/paper_budget/runs/InvertedDoublePendulum-v4/ME-IRL/seed*"
