#!/usr/bin/env bash
# The GPU check of meirl_mujoco.py, on a machine with a CUDA device and a CUDA build of torch:
# the golden tiny runs on the CPU, a short ME-IRL run on the GPU, then the steady-state benchmark
# of ME-IRL eager and compiled on the GPU. Writes into ${OUT:-runs/gpu_check}.
#   bash scripts/gpu_check.sh            # about 10 min on one GPU
set -euo pipefail
case "${1:-}" in
  "") ;;
  -h|--help)
    echo "usage: bash scripts/gpu_check.sh"
    sed -n 2,4p "$0" | sed 's/^# \{0,1\}//'
    exit 0 ;;
  *) echo "error: scripts/gpu_check.sh takes no arguments (got '$1')" >&2; exit 2 ;;
esac
cd "$(dirname "$0")/.."
out="${OUT:-runs/gpu_check}"
mkdir -p "$out"
if ! python -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  echo "error: no CUDA device visible to torch: nothing to check" >&2
  exit 2
fi
nvidia-smi --query-gpu=name,memory.total --format=csv > "$out/gpu.txt" 2>&1 || true
python -m pytest -q tests/test_meirl_mujoco_golden.py 2>&1 | tail -3 | tee "$out/golden.txt"
python meirl_mujoco.py --env-id InvertedPendulum-v4 --device cuda --total-timesteps 3000 \
  --run-dir "$out/smoke_cuda" 2>&1 | tail -3 | tee "$out/smoke.txt"
python scripts/bench_speed.py --device cuda --steps 2000 --warmup-steps 1000 \
  --variants "ME-IRL (paper settings)" "ME-IRL --compile" "plain SAC (meirl_mujoco --plain-sac)" \
  "plain SAC (meirl_mujoco --plain-sac --compile)" --machine-note "GPU check" \
  --out "$out/bench_speed_cuda" --force
echo "results in $out"
