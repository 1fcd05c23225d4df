#!/usr/bin/env bash
# Train and ship the SAC experts, one queue per CPU core; safe to rerun: a queue entry whose
# checkpoint exists is resumed (and, if it already reached its budget, only re-shipped).
#   nohup bash scripts/train_experts.sh A > runs/experts_A.log 2>&1 &
#   nohup bash scripts/train_experts.sh B > runs/experts_B.log 2>&1 &
# Budgets are what two CPU cores shared with other jobs allowed (15-60 env steps/s per queue while
# other jobs ran; about 80 on an idle core); the paper's experts train for 1M steps.
set -u
case "${1:-A}" in
  -h|--help) echo "usage: bash scripts/train_experts.sh [A|B]"; echo
             sed -n '2,7s/^# //p' "$0"; exit 0 ;;
  A|B) ;;
  *) echo "error: unknown queue '$1': give A or B (see --help)" >&2; exit 2 ;;
esac
cd "$(dirname "$0")/.."
PY=${PY:-python}
run() {  # env noise steps [extra args]
  local env=$1 std=$2 steps=$3; shift 3
  local dir="runs/experts/${env}__std${std}__seed1"
  # already shipped at this budget: nothing to do
  $PY -c "import json,sys; m=json.load(open('experts/manifest.json')); e=m.get('${env}__std${std}.pt');
sys.exit(0 if e and e['trained_steps'] >= $steps else 1)" 2>/dev/null && return
  local resume=""; [ -f "$dir/checkpoint.pt" ] && resume="--resume"
  $PY sac_expert.py --env-id "$env" --noise-std "$std" --seed 1 --total-timesteps "$steps" $resume "$@"
}
case "${1:-A}" in
  A)
    run InvertedPendulum-v4 0.5 20000 --learning-starts 1000 --eval-every 2000
    run InvertedPendulum-v4 0 20000 --learning-starts 1000 --eval-every 2000
    run InvertedDoublePendulum-v4 0.5 30000 --learning-starts 1000 --eval-every 2000
    run HalfCheetah-v4 0.5 60000
    run InvertedDoublePendulum-v4 0 20000 --learning-starts 1000
    run HalfCheetah-v4 0 40000
    ;;
  B)
    run Hopper-v4 0.5 130000   # ran to 80k in the queue, then resumed to 130k
    run Walker2d-v4 0.5 300000
    run Hopper-v4 0 300000     # 40k at first, then 300k from scratch (results/mujoco/expert_training/)
    run Walker2d-v4 0 300000   # the same
    ;;
esac
