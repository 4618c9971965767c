"""Environment throughput: decisions/s and env steps/s of `jit(vmap(step))` in a `lax.scan`.

    python -m experiments.bench_envs --task walker-walk --batch 1,64,1024,4096 --json out.json
    python -m experiments.bench_envs --all-dmc --batch 1,64

B reset envs run `--steps` decisions of uniform random actions drawn inside the program (no host
transfer is timed), compiled ahead of time (`compile_s`), warmed up, timed `--repeats` times: the
best gives decisions/s = B * steps / seconds and env steps/s = that * action_repeat. Episodes are
not reset unless `--autoreset` (past the limit the simulation goes on, which costs the same).
"""

from __future__ import annotations

import itertools
import json
import time

import jax
import jax.numpy as jnp

import envs
from envs.core import AutoReset
from envs.registry import SIMULATORS
from experiments import (Parser, check_output, fail, inform, int_in, names_of, positive_int,
                         positive_ints, run_main)
from experiments.gpuprofile import compiled
from experiments.runlog import write_json_atomic


def bench_task(task: str, batches: list[int], steps: int, repeats: int, autoreset: bool,
               seed: int, ls_iterations: int | None, simulator: str, on_row) -> dict:
    """The report of `task` at each batch; `on_row(report so far)` after each measured row."""
    overrides = {"simulator": simulator, "ls_iterations": ls_iterations}
    env = envs.make(task, **overrides)
    d = jax.devices()[0]
    report = {"device": f"{d.platform}:{getattr(d, 'device_kind', d.platform)}", "task": task,
              "action_repeat": env.action_repeat, "autoreset": autoreset, **overrides,
              "results": []}
    results = report["results"]
    if autoreset:
        env = AutoReset(env)
    n = env.action_size

    def rollout(states, key):
        def body(s, t):
            a = jax.random.uniform(jax.random.fold_in(key, t), (s.obs.shape[0], n), jnp.float32,
                                   -1.0, 1.0)
            s = jax.vmap(env.step)(s, a)
            return s, s.reward

        states, rewards = jax.lax.scan(body, states, jnp.arange(steps))
        return states, rewards.sum()

    for batch in batches:
        keys = jax.random.split(jax.random.key(seed), batch)
        reset, reset_compile_s = compiled(jax.vmap(env.reset), keys)
        states = jax.block_until_ready(reset(keys))
        key = jax.random.key(seed + 1)
        run, compile_s = compiled(rollout, states, key)
        states, total = jax.block_until_ready(run(states, key))  # warm-up
        best = float("inf")
        for r in range(repeats):
            k = jax.random.fold_in(key, r + 1)
            t0 = time.perf_counter()
            states, total = jax.block_until_ready(run(states, k))
            best = min(best, time.perf_counter() - t0)
        dps = batch * steps / best
        results.append({
            "batch": batch, "steps": steps, "run_s": best, "decisions_per_s": dps,
            "env_steps_per_s": dps * env.action_repeat, "compile_s": compile_s,
            "reset_compile_s": reset_compile_s, "finite": bool(jnp.isfinite(total)),
        })
        # each row as it is measured, so a run stopped by a time limit keeps what it had
        inform(json.dumps({"task": task, **overrides, **results[-1]}))
        on_row(report)
    return report


def _table(report: dict) -> str:
    head = (f"{report['task']}  (action repeat {report['action_repeat']}, "
            f"{report.get('simulator', 'mjx')}, "
            f"line search {report.get('ls_iterations') or 'model'}, "
            f"{'autoreset, ' if report['autoreset'] else ''}device {report['device']})")
    lines = [head, f"{'batch':>7} {'decisions/s':>13} {'env steps/s':>13} {'compile s':>10} "
             f"{'run s':>8}"]
    for r in report["results"]:
        lines.append(f"{r['batch']:>7} {r['decisions_per_s']:>13.1f} {r['env_steps_per_s']:>13.1f}"
                     f" {r['compile_s']:>10.1f} {r['run_s']:>8.3f}"
                     + ("" if r["finite"] else "  (non-finite rewards!)"))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog="python -m experiments.bench_envs", description=__doc__.split("\n")[0])
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--task", choices=envs.names("dmc"),
                       help="a DMC task (MetaWorld's benchmark is experiments.bench_metaworld)")
    which.add_argument("--all-dmc", action="store_true",
                       help="walker-walk, cheetah-run and reacher-easy in turn")
    p.add_argument("--batch", type=positive_ints, default=[1, 64],
                   help="comma-separated batch sizes")
    p.add_argument("--steps", type=positive_int, default=100, help="decisions per timed scan")
    p.add_argument("--repeats", type=positive_int, default=2, help="timed runs; the best is kept")
    p.add_argument("--autoreset", action="store_true", help="wrap the env in AutoReset")
    p.add_argument("--seed", type=int_in(0, 2**32 - 1), default=0)
    p.add_argument("--ls-iterations", type=positive_ints,
                   help="comma-separated solver line-search caps to compare (default: the model's)")
    p.add_argument("--simulator", type=names_of(*SIMULATORS), default=["mjx"],
                   help="comma-separated DMC simulators to compare: mjx, mujoco (MuJoCo C)")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    try:
        if args.json is not None:
            check_output(args.json, "--json")
    except ValueError as e:
        return fail(e)

    tasks = envs.names("dmc") if args.all_dmc else [args.task]
    runs = list(itertools.product(tasks, args.simulator, args.ls_iterations or [None]))
    reports = []

    def dump(report):  # after each row, so that a run cut short keeps what it measured
        if args.json:  # one report as itself, several as a list
            done = reports + [report]
            write_json_atomic(args.json, done[0] if len(runs) == 1 else done)

    for task, simulator, ls in runs:
        report = bench_task(task, args.batch, args.steps, args.repeats, args.autoreset,
                            args.seed, ls, simulator, on_row=dump)
        print(_table(report), flush=True)
        reports.append(report)
    return 0


if __name__ == "__main__":
    run_main(main)
