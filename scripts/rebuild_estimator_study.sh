#!/usr/bin/env bash
# Rebuild the tables and figures of results/mujoco/hopper_estimators/ and results/mujoco/defaults_check/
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
$PY scripts/mujoco_study.py --env-id Hopper-v4 --out $S/hopper_seed0_150k --group "ME-IRL=$S/runs/gail_gp10_seed0"
$PY scripts/hopper_diagnostics.py $S/runs/*/ $R/*/seed0/ > $S/diagnostics.md
$PY scripts/expert_saturation.py --env-id Hopper-v4 > $S/expert_saturation.md
$PY scripts/mujoco_study.py --env-id InvertedPendulum-v4 --max-step 30000 --out $D/inverted_pendulum --group \
    "ME-IRL=$D/runs/ip_defaults_seed*" "ME-IRL former defaults=results/mujoco/paper_budget/runs/InvertedPendulum-v4/ME-IRL/seed*"
$PY scripts/mujoco_study.py --env-id InvertedDoublePendulum-v4 --max-step 30000 --out $D/inverted_double_pendulum --group \
    "ME-IRL=$D/runs/idp_defaults_seed*" \
    "ME-IRL former defaults=results/mujoco/paper_budget/runs/InvertedDoublePendulum-v4/ME-IRL/seed*" \
    "DAC flag, former defaults=results/mujoco/paper_budget/runs/InvertedDoublePendulum-v4/DAC/seed*"
if compgen -G "$D/runs/cheetah_defaults_seed*" > /dev/null; then
    $PY scripts/mujoco_study.py --env-id HalfCheetah-v4 --out $D/half_cheetah --group "ME-IRL=$D/runs/cheetah_defaults_seed*"
fi
