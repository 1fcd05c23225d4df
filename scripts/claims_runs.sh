#!/usr/bin/env bash
# Runs one lane of the ablation (results/claims/README.md): bash scripts/claims_runs.sh TASK LANE [SET]
# SET shaping (the default): defaults and --reward-shaping none; SET components: --no-model-rollouts
# and faithful DAC. A finished run (final.json) is skipped; an interrupted one (checkpoint.pt)
# continues with --resume.
set -euo pipefail
if [[ ${1:-} == -h || ${1:-} == --help ]]; then
  echo "usage: claims_runs.sh TASK LANE [SET] (TASK: idp or hopper; LANE: 0 or 1;"\
    "SET: shaping or components, default shaping)"; exit 0
fi
task=${1:?task: idp or hopper}; lane=${2:?lane: 0 or 1}; set=${3:-shaping}
case $task in
  idp) env_id=InvertedDoublePendulum-v4; steps=100000 ;;
  hopper) env_id=Hopper-v4; steps=300000 ;;
  *) echo "claims_runs.sh: unknown task $task (idp or hopper)" >&2; exit 2 ;;
esac
case $set in
  shaping) first=defaults; second=no-shaping ;;
  components) first=no-rollouts; second=dac ;;
  *) echo "claims_runs.sh: unknown set $set (shaping or components)" >&2; exit 2 ;;
esac
case $lane in
  0) queue="$first:0 $second:5 $first:10 $second:15 $first:20" ;;
  1) queue="$second:0 $first:5 $second:10 $first:15 $second:20" ;;
  *) echo "claims_runs.sh: unknown lane $lane (0 or 1)" >&2; exit 2 ;;
esac
for item in $queue; do
  variant=${item%%:*}; seed=${item##*:}
  dir=results/claims/runs/$task/${variant}_seed$seed
  [[ -f $dir/final.json ]] && continue
  # the defaults run the teaching file; every other variant is one flag of the engine
  trainer=variants/mujoco_variants.py
  case $variant in
    defaults) trainer=meirl_mujoco.py; extra=() ;;
    no-shaping) extra=(--reward-shaping none) ;;
    no-rollouts) extra=(--no-model-rollouts) ;;
    dac) extra=(--method dac) ;;
  esac
  resume=(); [[ -f $dir/checkpoint.pt ]] && resume=(--resume)
  python "$trainer" --env-id "$env_id" --seed "$seed" --total-timesteps "$steps" --compile \
    --run-dir "$dir" "${extra[@]}" "${resume[@]}"
done
