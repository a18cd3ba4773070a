#!/usr/bin/env bash
# The GPU path in one command (`make gpu-check`): the GPU test group, one evaluation cell batched on physx_cuda
# with 64 envs, and the bench's GPU rows. Prints every figure; exits 0 with a note where no CUDA GPU is visible.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/gpu-check}
if ! "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  echo "gpu-check: skipped, no CUDA GPU is visible to torch on this machine"
  exit 0
fi
command -v nvidia-smi >/dev/null && nvidia-smi -L
echo "== the GPU test group (pytest -m gpu)"
"$PY" -m pytest -q -m gpu tests
echo "== one evaluation cell: the expert on UR5eGrasp-v1, 64 validation seeds, 64 envs on physx_cuda"
"$PY" -m bvcf.evaluate --methods expert --tasks UR5eGrasp-v1 --trials 64 --seed-start 90000 --num-envs 64 \
  --sim-backend physx_cuda --device cuda --no-record --overwrite --out "$OUT/evaluation"
"$PY" -c "import json, sys; cells = json.load(open(sys.argv[1]))['cells']
for c in cells: print(f\"{c['method']} {c['task']} {c['level']}: {c['successes']}/{c['trials']} in {c['wall_s']} s of episode wall time\")" \
  "$OUT/evaluation/results.json"
echo "== the bench's GPU rows: env steps/s with 64 envs on physx_cuda"
"$PY" -m bvcf.bench --only env_steps --sim-backend physx_cuda --num-envs 64
