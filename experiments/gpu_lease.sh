#!/usr/bin/env bash
# One GPU lease used whole: the benchmark set, then the paper-size walker-walk run, in one
# detached driver that outlives the device tool's calls; each call only starts or polls it.
#
#   bash experiments/gpu_lease.sh start [BENCH_ARG]   # unpack .gpu-site.tar.gz, start the driver
#   bash experiments/gpu_lease.sh poll [SECONDS]      # wait (default 540 s, or until the driver
#                                                     # ends), then copy logs and results to $OUT
#   bash experiments/gpu_lease.sh stop [SECONDS]      # SIGINT the run (it checkpoints), end the driver
#
# First call of a lease:  bash experiments/gpu_lease.sh start && bash experiments/gpu_lease.sh poll 470
# Every next call, at once after the last returns:  bash experiments/gpu_lease.sh poll 540
# (carry .gpu-site.tar.gz, built by ../shared/gpu/make_gpu_site.sh; for "compare" also the
# gitignored .lease-baseline/ holding the package to compare against). BENCH_ARG: "full", "compare", "agent-step" or "envs"
# passes to gpu_benchmarks.sh for the long set or the simulator's steps alone, "none" skips the
# benchmarks, "metaworld" runs the MetaWorld worker-process benchmark on the CPU cores alone,
# "metaworld-run" it and then the run, without the GPU set. The run's command is LEASE_TRAIN_ARGS (default: the paper preset,
# qt-tdm, 3 seeds, 500K env steps, on MuJoCo C, the faster simulator at few seeds; an evaluation
# of 4 episodes every 5K env steps, as one of the paper's 10 costs iterations: BENCHMARKS.md),
# the MetaWorld benchmark's LEASE_MW_ARGS.
# What comes back: $OUT/summary.txt (also printed) and $OUT/lease.tar.gz (benchmark JSONs and
# logs, the run's config.json, metrics.csv, eval.csv and log).
set -uo pipefail
cmd=${1:-poll}
L=/tmp/qttdm-lease
OUT=${OUT:-$L/out}
mkdir -p "$L" "$OUT"
export PYTHONUNBUFFERED=1 MUJOCO_GL=disable
if [[ -d /tmp/site && -z ${LEASE_NO_SITE:-} ]]; then export PYTHONPATH=/tmp/site:$L/code; fi

summary() {
  {
    echo "== $(date +%T) driver: $(cat $L/phase 2>/dev/null || echo none)"
    # each benchmark step's start and exit status (rc=124: its time limit)
    [[ -f $L/bench.log ]] && grep -E "^(===|rc=)" "$L/bench.log" | paste -sd ' ' | fold -w 100
    nvidia-smi --query-gpu=name,utilization.gpu,memory.used --format=csv,noheader 2>/dev/null
    for f in "$L"/bench/*.log; do
      [[ -f $f ]] || continue
      echo "-- $(basename "$f")"
      grep -v -E "^(W|I|E)[0-9]{4}|warp|GLFW|warn|^ *$" "$f" | grep -v '^{' | tail -14
    done
    if [[ -f $L/run.log ]]; then
      echo "-- run.log"; grep -v -E "warp|GLFW|warn" "$L/run.log" | tail -8
    fi
    if [[ -f $L/run/eval.csv ]]; then echo "-- eval.csv"; cat "$L/run/eval.csv"; fi
  } > "$OUT/summary.txt" 2>&1
  cat "$OUT/summary.txt"
  tar czf "$OUT/lease.tar.gz" -C "$L" --exclude=run/checkpoints --exclude=run/tb --exclude=out \
    $(cd "$L" && ls -d bench bench.log run run.log phase 2>/dev/null) 2>/dev/null
}

case $cmd in
start)
  if [[ -f $L/driver.pid ]] && kill -0 "$(cat $L/driver.pid)" 2>/dev/null; then
    echo "driver already running (pid $(cat $L/driver.pid))"; exit 0
  fi
  if [[ -z ${LEASE_NO_SITE:-} ]]; then  # LEASE_NO_SITE=1: use the installed packages (a CPU check)
    mkdir -p /tmp/site && tar xzf .gpu-site.tar.gz -C /tmp/site || exit 1
  fi
  # The device tool copies the working tree afresh on every call, replacing the directory this
  # runs from; the driver runs from its own copy, or MetaWorld's process pool (which needs a
  # working directory) and any relative path break at the next poll (seen 2026-12-15).
  rm -rf "$L/code" && mkdir -p "$L/code" && cp -r qttdm_jax envs experiments pyproject.toml $(ls -d .lease-baseline 2>/dev/null) "$L/code/"
  cd "$L/code" || exit 1
  if [[ -z ${LEASE_NO_SITE:-} ]]; then export PYTHONPATH=/tmp/site:$PWD; fi
  python -c "import jax, mujoco; print('jax', jax.__version__, jax.devices(), 'mujoco', mujoco.__version__)"
  bench=${2:-}
  train_args=${LEASE_TRAIN_ARGS:---task walker-walk --agent qt-tdm --seeds 3 --env-steps 500000 --set env.simulator=mujoco --set train.eval_every=5000 --set train.eval_episodes=4}
  mw_args=${LEASE_MW_ARGS:---task mw-hammer --batch 16,64 --steps 100 --workers 1,8,16 --repeats 2}
  cat > "$L/driver.sh" <<EOF
cd "$PWD"
mkdir -p $L/bench
if [[ "$bench" == metaworld* ]]; then
  # CPU only, alone on the machine's cores: MetaWorld's host pool, serial vs worker processes
  echo metaworld > $L/phase
  JAX_PLATFORMS=cpu timeout 200 python -m experiments.bench_metaworld $mw_args \
    --json $L/bench/metaworld.json > $L/bench/metaworld.log 2>&1
  [[ "$bench" == metaworld ]] && { echo "done rc=0" > $L/phase; exit 0; }
elif [[ "$bench" != none ]]; then
  echo bench > $L/phase
  OUT=$L/bench bash experiments/gpu_benchmarks.sh $bench > $L/bench.log 2>&1
fi
echo run > $L/phase
python -m experiments.train $train_args --out $L/run --no-progress --no-tensorboard --force > $L/run.log 2>&1
echo "done rc=\$?" > $L/phase
EOF
  setsid nohup bash "$L/driver.sh" > /dev/null 2>&1 < /dev/null &
  echo $! > "$L/driver.pid"
  then_train=", then train $train_args"; [[ $bench == metaworld ]] && then_train=""
  echo "driver started (pid $(cat $L/driver.pid)): benchmarks '${bench:-default}'$then_train"
  ;;
poll)
  limit=${2:-540}
  t0=$SECONDS i=0
  while (( SECONDS - t0 < limit )); do
    phase=$(cat $L/phase 2>/dev/null)
    [[ $phase == done* ]] && break
    sleep 10
    # a call cut short by the device's time limit still returns what $OUT holds
    (( i++ % 6 == 0 )) && summary > /dev/null
  done
  summary
  ;;
stop)  # [SECONDS]: how long the run may take to checkpoint (default 480)
  pid=$(cat $L/driver.pid 2>/dev/null)
  if [[ -n $pid ]] && kill -0 "$pid" 2>/dev/null; then
    if [[ $(cat $L/phase 2>/dev/null) == run ]]; then
      # one SIGINT: the run checkpoints after its chunk (and its evaluation), then ends; a
      # second signal would stop it at once, without the checkpoint
      pkill -INT -s "$pid" -f "experiments.train"
      for _ in $(seq "${2:-480}"); do [[ $(cat $L/phase 2>/dev/null) == done* ]] && break; sleep 1; done
    fi
    # the rest of the driver's session (setsid): each benchmark step runs under timeout(1),
    # which puts it in a process group of its own
    pkill -TERM -s "$pid"
    [[ $(cat $L/phase 2>/dev/null) == done* ]] || echo "done: stopped" > $L/phase
  fi
  summary
  ;;
*)
  echo "usage: bash experiments/gpu_lease.sh start [full|compare|agent-step|envs|none|metaworld|metaworld-run] | poll [SECONDS] | stop" >&2
  exit 2
  ;;
esac
