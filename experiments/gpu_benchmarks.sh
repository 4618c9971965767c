#!/usr/bin/env bash
# The GPU figures of BENCHMARKS.md in one command; each step's time limit is sized to the H100
# compile times recorded there. Rows print as JSON lines to each step's log under $OUT (default
# bench-out) as they finish (a run cut short keeps what it measured).
#   bash experiments/gpu_benchmarks.sh [full|envs|short|compare|agent-step]
# `envs` stops after the simulator's steps; `short` (a lease of under 20 minutes) runs the steps
# no lease has measured yet (as of 2026-12-22); `full` adds float32 planning at every batch, batch 8,
# horizon 9 and the no-cache variant.
set -uo pipefail
OUT=$(realpath -m "${OUT:-bench-out}")  # absolute: the baseline runs from its own directory
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
full=${1:-}
step() {  # name, time limit (s), command...
  local name=$1 limit=$2; shift 2
  echo "=== $name ($(date +%T))"
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  echo "rc=$?"; grep -v -E "^(W|I|E)[0-9]{4}|warp|GLFW|warn" "$OUT/$name.log" | tail -12
}
python -c "import jax; print(jax.__version__, jax.devices())"
# first the simulator: MJX at batch 1 (one seed's env), 16 and 1024, MuJoCo C on the host
# (env.simulator=mujoco), and MJX at batch 1 with XLA's while loops inside CUDA graphs
E="python -m experiments.bench_envs --task walker-walk --steps 50"
P="python -m experiments.bench_planning --task walker-walk --decisions 10 --repeats 5 --profile"
envs() { step envs 200 $E --batch 1,16,1024 --json "$OUT/envs.json"; }
envs_host() { step envs_host 60 $E --batch 1,8,16 --simulator mujoco --json "$OUT/envs_host.json"; }
envs_graphs() {
  step envs_graphs 120 env XLA_FLAGS=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE \
    $E --batch 1 --json "$OUT/envs_graphs.json"
}
planning_bf16() {
  step planning_bf16 240 $P --batch 1,64 --precision bfloat16 --json "$OUT/planning_bf16.json" --plot "$OUT/planning_bf16.png"
}
train() {
  step train 300 python -m experiments.bench_train --task walker-walk --seeds 1,8 --precision bfloat16 \
    --updates 20 --decisions 10 --profile --json "$OUT/train.json"
}
planning_f32() { step planning_f32 150 $P --batch 64,1 --precision float32 --json "$OUT/planning_f32.json"; }
# the agent step measured whole (one training iteration: 500 decisions, each with its update),
# not summed from the two rows above; the preset's float32, as a run trains
train_loop() {  # [name limit extra flags...]: by default MJX, as the preset
  local name=${1:-train_loop} limit=${2:-420}; shift $(( $# < 2 ? $# : 2 ))
  step "$name" "$limit" python -m experiments.bench_train --task walker-walk --seeds 1 --precision float32 \
    --updates 20 --decisions 10 --loop 1 --repeats 2 "$@" --json "$OUT/$name.json"
}
# the agent step whole on MuJoCo C (the faster simulator for few seeds, BENCHMARKS.md), and 8
# seeds first (its row never fit a limit)
train_loop_c() { train_loop train_loop_c 300 --set env.simulator=mujoco; }
train8() {
  step train8 300 python -m experiments.bench_train --task walker-walk --seeds 8 --precision bfloat16 \
    --updates 20 --decisions 10 --json "$OUT/train8.json"
}
# batch-64 bf16 planning profiled with XLA's optimised HLO dumped by the same process, so that the
# profile's fusion names (BENCHMARKS.md names the largest) can be read as ops
planning_hlo() {
  step planning_hlo 200 env XLA_FLAGS="--xla_dump_to=$OUT/hlo --xla_dump_hlo_as_text" \
    $P --batch 64 --precision bfloat16 --json "$OUT/planning_hlo.json"
  find "$OUT/hlo" -type f ! -name "*after_optimizations.txt" -delete 2>/dev/null
  find "$OUT/hlo" -type d -empty -delete 2>/dev/null
}
# Rows side by side, each timed alone: every row's process compiles at once (the host's 16
# cores), waits at a barrier until all have compiled, then times in its turn on the card
# (gpuprofile.gpu_turn). One program per row: a second compile would run beside another's timing
# (a compile beside a timed call slows it: BENCHMARKS.md).
side_by_side() {  # "name|command" ...
  export QTTDM_BENCH_BARRIER=$OUT/barrier:$# QTTDM_BENCH_LOCK=$OUT/gpu.lock XLA_PYTHON_CLIENT_PREALLOCATE=false
  rm -rf "$OUT/barrier"
  local s
  for s in "$@"; do step "${s%%|*}" 1500 ${s#*|} --json "$OUT/${s%%|*}.json" & done
  wait
  unset QTTDM_BENCH_BARRIER QTTDM_BENCH_LOCK XLA_PYTHON_CLIENT_PREALLOCATE
}
D="python -m experiments.bench_planning --task walker-walk --decisions 10"
U="python -m experiments.bench_train --task walker-walk --seeds 1 --decisions 0 --updates 20 --repeats 5"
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
# `agent-step`: the agent step measured whole on MuJoCo C (one training iteration, here of 200
# decisions, each with its update and env step), float32 (the preset's) and bf16, 1 and 8 seeds,
# and its parts alone
agent_step() {
  local L="python -m experiments.bench_train --task walker-walk --updates 0 --decisions 0 --loop 1 --set env.simulator=mujoco --set env.episode_env_steps=400"
  side_by_side "dec_bf16|$D --batch 1 --precision bfloat16 --repeats 5" \
    "dec_bf16_b64|$D --batch 64 --precision bfloat16 --repeats 3" \
    "dec_f32|$D --batch 1 --precision float32 --repeats 5" \
    "dec_f32_b64|$D --batch 64 --precision float32 --repeats 3" \
    "upd_bf16|$U --precision bfloat16" "upd_f32|$U --precision float32" \
    "loop_f32|$L --seeds 1 --precision float32" "loop_f32_s8|$L --seeds 8 --precision float32" \
    "loop_bf16|$L --seeds 1 --precision bfloat16" "loop_bf16_s8|$L --seeds 8 --precision bfloat16"
}
if [[ $full == compare ]]; then compare; exit; fi
if [[ $full == agent-step ]]; then agent_step; exit; fi
if [[ $full == short ]]; then  # a lease of under 20 minutes: what no lease has measured yet first
  train_loop_c; train8; planning_hlo; planning_f32; envs_graphs
  exit 0
fi
envs; envs_host; envs_graphs
[[ $full == envs ]] && exit 0
planning_bf16; train; planning_f32; train_loop; train_loop_c; train8
if [[ $full == full ]]; then
  step planning_more 480 $P --batch 8,64,256 --precision float32,bfloat16 --horizons 3,9 --json "$OUT/planning_more.json"
  step planning_nocache 150 $P --batch 1,64 --precision bfloat16 --kv-cache off --json "$OUT/planning_nocache.json"
  step train_f32 300 python -m experiments.bench_train --task walker-walk --seeds 1,8 --precision float32 --json "$OUT/train_f32.json"
  step envs_all 300 python -m experiments.bench_envs --all-dmc --batch 1,64,1024,4096 --steps 50 --json "$OUT/envs_all.json"
fi
