#!/usr/bin/env bash
# The benchmark suite at GPU sizes, float32 and float64, in a few minutes.
#
#   pip install -e ".[plot]" "jax[cuda12]"   # on the GPU machine
#   bash benchmarks/gpu_suite.sh              # writes benchmarks/results/gpu/*.json
#
# The scripts record the device name (environment() in _common.py); the same code runs
# on CPU and GPU unchanged. Batches go up to 10⁶ plans.
set -euo pipefail
cd "$(dirname "$0")/.."
out=benchmarks/results/gpu
mkdir -p "$out"
python -c "import jax; print(jax.devices())"
for dtype in float32 float64; do
  python benchmarks/throughput.py --dtype "$dtype" --batches 1 100 10000 100000 1000000 \
      --times-batch 10000 --scipy-plans 50 --out "$out/throughput_$dtype.json"
  python benchmarks/scaling.py --dtype "$dtype" --batches 1 100 10000 100000 1000000 \
      --sweep-batch 10000 --out "$out/scaling_$dtype.json"
  python benchmarks/gradient.py --dtype "$dtype" --batch 100000 --risk-batch 4096 \
      --out "$out/gradient_$dtype.json"
done
python benchmarks/baselines.py --dtype float64 --batch 100000 --scipy-plans 50 \
    --ode-plans 5 --mc-plans 1 --out "$out/baselines_float64.json"
python benchmarks/planner.py --chunked 1000000 --only-chunked --out "$out/planner_float64.json"
