#!/usr/bin/env bash
# Runs one lane of the shaping ablation (results/claims/README.md): bash scripts/claims_runs.sh TASK LANE
# A finished run (final.json) is skipped; an interrupted one (checkpoint.pt) continues with --resume.
set -euo pipefail
if [[ ${1:-} == -h || ${1:-} == --help ]]; then
  echo "usage: claims_runs.sh TASK LANE (TASK: idp or hopper; LANE: 0 or 1)"; exit 0
fi
task=${1:?task: idp or hopper}; lane=${2:?lane: 0 or 1}
case $task in
  idp) env_id=InvertedDoublePendulum-v4; steps=100000 ;;
  hopper) env_id=Hopper-v4; steps=300000 ;;
  *) echo "claims_runs.sh: unknown task $task (idp or hopper)" >&2; exit 2 ;;
esac
case $lane in
  0) queue="defaults:0 no-shaping:5 defaults:10 no-shaping:15 defaults:20" ;;
  1) queue="no-shaping:0 defaults:5 no-shaping:10 defaults:15 no-shaping:20" ;;
  *) echo "claims_runs.sh: unknown lane $lane (0 or 1)" >&2; exit 2 ;;
esac
for item in $queue; do
  variant=${item%%:*}; seed=${item##*:}
  dir=results/claims/runs/$task/${variant}_seed$seed
  [[ -f $dir/final.json ]] && continue
  # the defaults run the teaching file; --reward-shaping is a flag of the engine
  trainer=meirl_mujoco.py; extra=()
  if [[ $variant == no-shaping ]]; then
    trainer=variants/mujoco_variants.py; extra=(--reward-shaping none)
  fi
  resume=(); [[ -f $dir/checkpoint.pt ]] && resume=(--resume)
  python "$trainer" --env-id "$env_id" --seed "$seed" --total-timesteps "$steps" --compile \
    --run-dir "$dir" "${extra[@]}" "${resume[@]}"
done
