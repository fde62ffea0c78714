#!/usr/bin/env bash
# One GPU session of benchmarks (sim, render, decode, train), each bounded in time.
# Results go to $OUT (JSON per benchmark, logs); a summary is printed last.
#   OUT=/tmp/out bash tools/gpu_bench.sh
set -u
OUT=${OUT:-/tmp/ecot_bench}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
S_SIM=${S_SIM:-90} S_RENDER=${S_RENDER:-70} S_DECODE=${S_DECODE:-100} S_TRAIN=${S_TRAIN:-100}
run() {  # name seconds cmd...
  local name=$1 secs=$2; shift 2
  echo "=== $name: $*"
  local t0=$(date +%s)
  timeout "$secs" "$@" > "$OUT/$name.log" 2>&1
  local rc=$?
  echo "=== $name rc=$rc $(( $(date +%s) - t0 ))s"
}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
run sim "$S_SIM" python3 tools/bench_sim.py --suite core --scene kitchen_table --batch 1024 8192 --steps 20 --json "$OUT/sim.json"
run render "$S_RENDER" python3 tools/bench_render.py --scene kitchen_table --batch 1024 --size 64 128 --json "$OUT/render.json"
run decode "$S_DECODE" python3 tools/bench_decode.py --presets minivla --out "$OUT/decode.json"
run train "$S_TRAIN" python3 tools/bench_train.py --presets minivla --batch 32 --seq 256 --image-size 224 --steps 6 --json "$OUT/train.json"
for f in sim render decode train; do echo "----- $f"; tail -n 14 "$OUT/$f.log"; done
