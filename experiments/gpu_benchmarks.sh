#!/usr/bin/env bash
# The GPU figures of BENCHMARKS.md in one command. Rows print as JSON lines to each step's log
# under $OUT (default bench-out) as they finish (a run cut short keeps what it measured).
#   bash experiments/gpu_benchmarks.sh [envs|agent-step|full|compare]
# By default the simulator's rows, then `agent-step`; `envs` or `agent-step` runs one of the two;
# `full` adds planning at batch 8 and 256, horizon 9, without the KV cache, with XLA's optimised
# HLO dumped, and every DMC task's simulator; `compare` times a change against a baseline.
set -uo pipefail
OUT=$(realpath -m "${OUT:-bench-out}")  # absolute: the baseline runs from its own directory
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
mode=${1:-}
step() {  # name, time limit (s), command...
  local name=$1 limit=$2; shift 2
  echo "=== $name ($(date +%T))"
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  echo "rc=$?"; grep -v -E "^(W|I|E)[0-9]{4}|warp|GLFW|warn" "$OUT/$name.log" | tail -12
}
python -c "import jax; print(jax.__version__, jax.devices())"
E="python -m experiments.bench_envs --task walker-walk --steps 50"
D="python -m experiments.bench_planning --task walker-walk --decisions 10"
U="python -m experiments.bench_train --task walker-walk --seeds 1 --decisions 0 --updates 20 --repeats 5"
# The simulator: MJX at batch 1 (one seed's env), 16 and 1024, MuJoCo C on the host
# (env.simulator=mujoco), and MJX at batch 1 with XLA's while loops inside CUDA graphs.
envs() {
  step envs 200 $E --batch 1,16,1024 --json "$OUT/envs.json"
  step envs_host 60 $E --batch 1,8,16 --simulator mujoco --json "$OUT/envs_host.json"
  step envs_graphs 120 env XLA_FLAGS=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE \
    $E --batch 1 --json "$OUT/envs_graphs.json"
}
# Rows side by side, each timed alone: every row's process compiles at once (the host's 16
# cores), waits at a barrier until all have compiled, then times in its turn on the card
# (gpuprofile.gpu_turn). One program per row: a second compile would run beside another's timing
# (a compile beside a timed call slows it: BENCHMARKS.md).
side_by_side() {  # "name|command" ...
  export QTTDM_BENCH_BARRIER=$OUT/barrier:$# QTTDM_BENCH_LOCK=$OUT/gpu.lock XLA_PYTHON_CLIENT_PREALLOCATE=false
  rm -rf "$OUT/barrier" && mkdir -p "$OUT/barrier"
  local s n
  for s in "$@"; do
    n=${s%%|*}
    # a row counts itself in when its command ends, however it ends (a failed import, a kill)
    ( export QTTDM_BENCH_ROW=$n; step "$n" 1500 ${s#*|} --json "$OUT/$n.json"; touch "$OUT/barrier/$n" ) &
  done
  wait
  unset QTTDM_BENCH_BARRIER QTTDM_BENCH_LOCK XLA_PYTHON_CLIENT_PREALLOCATE
}
# The agent step measured whole on MuJoCo C (one training iteration, here of 200 decisions, each
# with its update and env step), float32 (the preset's) and bf16, 1 and 8 seeds, and its parts
# alone (the bf16 ones profiled: kernels, GPU-busy time, model part of each kernel).
agent_step() {
  local L="python -m experiments.bench_train --task walker-walk --updates 0 --decisions 0 --loop 1 --set env.simulator=mujoco --set env.episode_env_steps=400"
  side_by_side "dec_bf16|$D --batch 1 --precision bfloat16 --repeats 5 --profile" \
    "dec_bf16_b64|$D --batch 64 --precision bfloat16 --repeats 3 --profile" \
    "dec_f32|$D --batch 1 --precision float32 --repeats 5" \
    "dec_f32_b64|$D --batch 64 --precision float32 --repeats 3" \
    "upd_bf16|$U --precision bfloat16 --profile" "upd_f32|$U --precision float32" \
    "loop_f32|$L --seeds 1 --precision float32" "loop_f32_s8|$L --seeds 8 --precision float32" \
    "loop_bf16|$L --seeds 1 --precision bfloat16" "loop_bf16_s8|$L --seeds 8 --precision bfloat16"
}
# Planning beyond the preset, and batch-64 bf16 planning with XLA's optimised HLO dumped by the
# same process (as text, its default), so that the profile's fusion names can be read as ops.
more() {
  side_by_side "planning_b8|$D --batch 8 --precision bfloat16 --repeats 3" \
    "planning_b256|$D --batch 256 --precision bfloat16 --repeats 3" \
    "planning_h9|$D --batch 1 --precision bfloat16 --repeats 5 --horizons 9" \
    "planning_nocache|$D --batch 1 --precision bfloat16 --repeats 5 --kv-cache off" \
    "planning_hlo|env XLA_FLAGS=--xla_dump_to=$OUT/hlo $D --batch 64 --precision bfloat16 --repeats 3 --profile"
  find "$OUT/hlo" -type f ! -name "*after_optimizations.txt" -delete 2>/dev/null
  find "$OUT/hlo" -type d -empty -delete 2>/dev/null
  step envs_all 300 python -m experiments.bench_envs --all-dmc --batch 1,64,1024,4096 --steps 50 --json "$OUT/envs_all.json"
}
# `compare`: before/after rows of one change. The baseline is the package in .lease-baseline/
# (e.g. `git archive REV qttdm_jax | tar x -C .lease-baseline`), under this checkout's benchmarks.
compare() {
  if [[ ! -d .lease-baseline/qttdm_jax ]]; then
    echo "compare: no baseline package in .lease-baseline/qttdm_jax (git archive REV qttdm_jax | tar x -C .lease-baseline)" >&2
    return 2
  fi
  # `python -m` puts the working directory first on sys.path (before PYTHONPATH), so the
  # baseline runs from its own directory, holding its package and this checkout's benchmarks
  cp -r experiments envs .lease-baseline/  # each row's JSON names the package it timed
  local base="env -C $PWD/.lease-baseline"
  side_by_side "upd_bf16|$U --precision bfloat16" "upd_bf16_base|$base $U --precision bfloat16" \
    "dec_bf16|$D --batch 1 --precision bfloat16 --repeats 5" \
    "dec_bf16_base|$base $D --batch 1 --precision bfloat16 --repeats 5" \
    "dec_bf16_b64|$D --batch 64 --precision bfloat16 --repeats 3" \
    "dec_bf16_b64_base|$base $D --batch 64 --precision bfloat16 --repeats 3"
}
case $mode in
  "") envs; agent_step ;;
  envs) envs ;;
  agent-step) agent_step ;;
  full) envs; agent_step; more ;;
  compare) compare ;;
  *) echo "usage: bash experiments/gpu_benchmarks.sh [envs|agent-step|full|compare]" >&2; exit 2 ;;
esac
