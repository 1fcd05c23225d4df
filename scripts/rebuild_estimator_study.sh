#!/usr/bin/env bash
# Rebuild the tables and figures of results/mujoco/hopper_estimators/, results/mujoco/defaults_check/ and
# studies/mujoco/idp_falling/ from their committed logs (no training). The tables of learning curves are
# the studies listed in scripts/estimator_studies.py.
set -euo pipefail
case "${1:-}" in
  -h|--help) echo "usage: bash scripts/rebuild_estimator_study.sh"; echo
             sed -n '2,4s/^# //p' "$0"; exit 0 ;;
  "") ;;
  *) echo "error: rebuild_estimator_study.sh takes no arguments (see --help)" >&2; exit 2 ;;
esac
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
S=results/mujoco/hopper_estimators
D=results/mujoco/defaults_check
R=results/mujoco/reduced_budget/runs/Hopper-v4
$PY scripts/estimator_studies.py
$PY scripts/hopper_diagnostics.py $S/runs/*/ $R/*/seed0/ > $S/diagnostics.md
$PY scripts/expert_saturation.py --env-id Hopper-v4 > $S/expert_saturation.md
for run in $D/runs/idp_defaults_seed0 studies/mujoco/idp_falling/runs/idp_mask_seed0 studies/mujoco/idp_falling/runs/idp_mask_centred_seed0 \
        studies/mujoco/idp_falling/runs/idp_norollouts_seed0 studies/mujoco/idp_falling/runs/idp_unitscale_seed0; do
    $PY studies/mujoco/idp_falling/learned_reward_along_episodes.py $run
    echo
done > studies/mujoco/idp_falling/learned_reward.md
