#!/usr/bin/env bash
# The GPU figures of BENCHMARKS.md, in one command (about 9 minutes on one H100 from cold).
# Each step writes its JSON/PNG under $OUT (default ./bench-out) as it finishes, so a run cut
# short still returns what it measured. Steps: planning, training, environments.
#   bash experiments/gpu_benchmarks.sh [planning|train|envs|all]
set -uo pipefail
OUT=${OUT:-bench-out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
what=${1:-all}
step() {  # name, time limit (s), command...
  local name=$1 limit=$2; shift 2
  echo "=== $name ($(date +%T))"
  timeout "$limit" "$@" 2>&1 | grep -v -E "^(W|I)[0-9]{4}|Failed to import (warp|mujoco_warp)" | tee "$OUT/$name.log" | tail -25
}
python -c "import jax; print(jax.__version__, jax.devices())"
if [[ $what == all || $what == planning ]]; then
  step planning 240 python -m experiments.bench_planning --task walker-walk --batch 1,8,64,256 \
    --precision float32,bfloat16 --profile --json "$OUT/planning.json" --plot "$OUT/planning.png"
  step planning_unrolled 60 python -m experiments.bench_planning --task walker-walk --batch 1 \
    --precision bfloat16 --unroll --profile --json "$OUT/planning_unrolled.json"
  step planning_h9_nocache 120 python -m experiments.bench_planning --task walker-walk --batch 1,64 \
    --precision bfloat16 --horizons 3,9 --kv-cache off --json "$OUT/planning_nocache.json"
fi
if [[ $what == all || $what == train ]]; then
  step train 150 python -m experiments.bench_train --task walker-walk --seeds 1,8 \
    --precision bfloat16,float32 --updates 20 --decisions 20 --json "$OUT/train.json"
fi
if [[ $what == all || $what == envs ]]; then
  for t in walker-walk cheetah-run reacher-easy; do
    step "envs_$t" 60 python -m experiments.bench_envs --task "$t" --batch 1,64,1024,4096 \
      --json "$OUT/envs_$t.json"
  done
fi
