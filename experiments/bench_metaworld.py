"""MetaWorld env steps/s: our host-callback env stepped from jitted code vs plain Python loops.

    python -m experiments.bench_metaworld --task mw-hammer --batch 1,4,16 [--steps N] [--json out.json]

For each batch size B it times, on this machine and in the same process:
- `gym`: a plain gymnasium loop over B `gymnasium.make("Meta-World/MT1", env_name=<task>-v3, seed=i)`
  envs, `env.step(a)` for every env and env step (what a PyTorch agent does);
- `raw`: the same loop over B bare `<task>-v3-goal-observable` simulators (no gymnasium wrappers,
  the simulator our lanes run), the cost floor of stepping MetaWorld from Python;
- `cb/<parallel>x<workers>`: `jax.jit` of a `lax.scan` over decisions of `jax.vmap(env.step)`
  (one ordered host call per decision for the whole batch, `action_repeat` env steps fused),
  with the pool's lanes in 1 shard or spread over worker threads/processes.
All runs use the same uniform random actions; each path is timed `--repeats` times, interleaved so
that a load change on the machine hits every path alike, and the best time is reported
(env steps/s = B * steps / seconds; resets and compilation are outside the timed region).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import warnings

import numpy as np


def _plain_envs(task: str, batch: int, kind: str):
    if kind == "gym":
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers Meta-World/MT1)

        return [gym.make("Meta-World/MT1", env_name=f"{task}-v3", seed=i) for i in range(batch)]
    from envs.metaworld_host import make_simulator

    return [make_simulator(task, 10**9) for _ in range(batch)]


def _time_plain(envs, actions: np.ndarray) -> float:
    """actions [steps, B, 4]; steps every env once per env step, as a sequential loop does."""
    for e in envs:
        e.reset()
    t0 = time.perf_counter()
    for a_t in actions:
        for e, a in zip(envs, a_t):
            e.step(a)
    return time.perf_counter() - t0


def _callback_runner(task: str, batch: int, steps: int, repeat: int, workers: int, parallel: str):
    import jax

    import envs

    env = envs.make(f"mw-{task}", action_repeat=repeat, episode_env_steps=steps,
                    workers=workers, parallel=parallel)

    def rollout(state, actions):  # actions [decisions, B, 4]
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s.reward
        return jax.lax.scan(body, state, actions)

    reset = jax.jit(jax.vmap(env.reset))
    run = jax.jit(rollout)
    counter = [0]

    def timed(actions: np.ndarray) -> float:
        # One env step per decision of the fused repeat: take every repeat-th row of actions.
        decisions = jax.numpy.asarray(actions[::repeat])
        counter[0] += 1
        keys = jax.random.split(jax.random.key(counter[0]), batch)
        state = jax.block_until_ready(reset(keys))
        t0 = time.perf_counter()
        jax.block_until_ready(run(state, decisions))
        return time.perf_counter() - t0

    return env, timed


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="mw-hammer", help="registry name, e.g. mw-hammer")
    p.add_argument("--batch", default="1,4,16", help="comma-separated batch sizes")
    p.add_argument("--steps", type=int, default=200, help="env steps per env (one episode: 200)")
    p.add_argument("--action-repeat", type=int, default=2)
    p.add_argument("--workers", default="1,2", help="comma-separated shard counts to try")
    p.add_argument("--parallel", default="thread,process",
                   help="how shards beyond the first run: thread and/or process")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per path (best is kept)")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)

    from envs.metaworld import TASKS

    if args.task not in TASKS:
        p.error(f"--task must be one of {', '.join(TASKS)}")
    if args.steps % args.action_repeat:
        p.error("--steps must be a multiple of --action-repeat")
    task = TASKS[args.task]
    batches = [int(b) for b in args.batch.split(",")]
    workers = [int(w) for w in args.workers.split(",")]
    kinds = [k for k in args.parallel.split(",") if k]
    warnings.simplefilter("ignore")

    results = []
    for batch in batches:
        rng = np.random.default_rng(batch)
        actions = rng.uniform(-1, 1, (args.steps, batch, 4)).astype(np.float32)
        paths = {}
        for kind in ("gym", "raw"):
            envs_ = _plain_envs(task, batch, kind)
            paths[kind] = (lambda es=envs_: _time_plain(es, actions), envs_)
        closers = []
        for w in workers:
            for kind in (kinds if w > 1 else ["serial"]):
                env, timed = _callback_runner(task, batch, args.steps, args.action_repeat, w,
                                              "thread" if kind == "serial" else kind)
                timed(actions)  # compile, create the lanes, start the workers
                paths[f"cb/{kind}x{w}"] = (lambda t=timed: t(actions), None)
                closers.append(env.unwrapped.close)
        times = {name: [] for name in paths}
        for _ in range(args.repeats):
            for name, (fn, _) in paths.items():
                times[name].append(fn())
        for close in closers:
            close()
        env_steps = batch * args.steps
        row = {"batch": batch, "env_steps": env_steps}
        for name, ts in times.items():
            row[name] = {"env_steps_per_s": env_steps / min(ts), "seconds": sorted(ts)}
        results.append(row)
        gym_rate = row["gym"]["env_steps_per_s"]
        line = "  ".join(f"{n} {row[n]['env_steps_per_s']:7.0f} ({row[n]['env_steps_per_s'] / gym_rate:4.2f}x)"
                         for n in times)
        print(f"batch {batch:3d}: {line}", flush=True)

    meta = {"task": args.task, "steps": args.steps, "action_repeat": args.action_repeat,
            "repeats": args.repeats, "cpu_count": os.cpu_count(), "machine": platform.processor()
            or platform.machine(), "load_avg_1min": os.getloadavg()[0]}
    print("env steps/s per path; (x) relative to the plain gymnasium loop; "
          f"load average {meta['load_avg_1min']:.1f} on {meta['cpu_count']} CPUs")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "results": results}, f, indent=2)


if __name__ == "__main__":
    main()
