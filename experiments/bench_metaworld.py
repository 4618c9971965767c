"""MetaWorld env steps/s: our host-callback env stepped from jitted code vs plain Python loops.

    python -m experiments.bench_metaworld --task mw-hammer --batch 1,4,16 [--steps N] [--json F]

Paths per batch size B, with the same random actions: `gym`, a loop over B envs
`gymnasium.make("Meta-World/MT1", env_name=<task>-v3)` (what a PyTorch agent does); `raw`, that
loop over bare simulators in our lanes' episodes (the cost floor); `cb/serialx1` and
`cb/processx<W>`, jit(scan(vmap(env.step))) with the lanes in 1 shard or W worker processes.
Paths are interleaved, the best of `--repeats` counts, and resets and compilation are not timed.
"""

from __future__ import annotations

import os
import platform
import time
import warnings

import jax
import numpy as np

from envs.registry import make, names
from experiments import Parser, check_output, positive_int, positive_ints, run_main
from experiments.runlog import write_json_atomic


def _keys(rep: int, batch: int):
    return jax.random.split(jax.random.key(rep), batch)


def _time_plain(envs, actions: np.ndarray, seeds=None) -> tuple[float, float]:
    """actions [steps, B, 4]; steps every env once per env step, as a sequential loop does.

    seeds [B, 2] (raw simulators only) start each env in the episode our lane b starts in.
    Returns (wall seconds, CPU seconds of this process)."""
    from envs.metaworld_host import seed_simulator

    for b, e in enumerate(envs):
        if seeds is not None:
            seed_simulator(e, seeds[b])
        e.reset()
    c0, t0 = time.process_time(), time.perf_counter()
    for a_t in actions:
        for e, a in zip(envs, a_t):
            e.step(a)
    return time.perf_counter() - t0, time.process_time() - c0


def _callback_runner(task: str, batch: int, steps: int, repeat: int, workers: int):
    env = make(f"mw-{task}", action_repeat=repeat, episode_env_steps=steps, workers=workers)

    def rollout(state, actions):  # actions [decisions, B, 4]
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s.reward
        return jax.lax.scan(body, state, actions)

    reset = jax.jit(jax.vmap(env.reset))
    run = jax.jit(rollout)

    def timed(actions: np.ndarray, rep: int) -> tuple[float, float]:
        # One decision per `repeat` env steps (the actions are held that long).
        decisions = jax.numpy.asarray(actions[::repeat])
        state = jax.block_until_ready(reset(_keys(rep, batch)))
        c0, t0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(run(state, decisions))
        return time.perf_counter() - t0, time.process_time() - c0

    return env, timed


def main(argv=None) -> None:
    p = Parser(prog="python -m experiments.bench_metaworld", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="mw-hammer", choices=names("metaworld"))
    p.add_argument("--batch", type=positive_ints, default=[1, 4, 16],
                   help="comma-separated batch sizes")
    p.add_argument("--steps", type=positive_int, default=200,
                   help="env steps per env (one episode: 200)")
    p.add_argument("--action-repeat", type=positive_int, default=2)
    p.add_argument("--workers", type=positive_ints, default=[1, 2],
                   help="comma-separated worker-process counts to try")
    p.add_argument("--repeats", type=positive_int, default=3,
                   help="timed runs per path (best is kept)")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    if args.steps % args.action_repeat:
        p.error("--steps must be a multiple of --action-repeat")
    if args.steps > 500:  # the plain-gymnasium reference is one episode, which MetaWorld caps
        p.error(f"--steps {args.steps}: accepted values are integers up to 500, MetaWorld's "
                "episode length, which the plain-gymnasium reference steps without a reset")
    if args.json is not None:
        try:
            check_output(args.json, "--json")
        except ValueError as e:
            p.error(str(e))
    task = args.task[len("mw-"):]
    warnings.simplefilter("ignore")
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers Meta-World/MT1)

    from envs.metaworld_host import make_simulator

    results = []
    for batch in args.batch:
        rng = np.random.default_rng(batch)
        held = rng.uniform(-1, 1, (args.steps // args.action_repeat, batch, 4)).astype(np.float32)
        actions = np.repeat(held, args.action_repeat, axis=0)  # [steps, B, 4], each held `repeat`
        seeds = {r: np.asarray(jax.vmap(lambda k: jax.random.bits(k, (2,), jax.numpy.uint32))(
            _keys(r, batch))) for r in range(-1, args.repeats)}
        gym_envs = [gym.make("Meta-World/MT1", env_name=f"{task}-v3", seed=i)
                    for i in range(batch)]
        raw_envs = [make_simulator(task, 10**9) for _ in range(batch)]
        # raw: the same episodes (seeds) and actions as the callback path, the same physics work
        paths = {"gym": lambda r: _time_plain(gym_envs, actions),
                 "raw": lambda r: _time_plain(raw_envs, actions, seeds[r])}
        closers = []
        for w in args.workers:
            env, timed = _callback_runner(task, batch, args.steps, args.action_repeat, w)
            timed(actions, -1)  # compile, create the lanes, start the workers
            paths[f"cb/{'serial' if w == 1 else 'process'}x{w}"] = lambda r, t=timed: t(actions, r)
            closers.append(env.unwrapped.close)
        times = {name: [] for name in paths}
        for r in range(args.repeats):
            for name, fn in paths.items():
                times[name].append(fn(r))
        for close in closers:
            close()
        env_steps = batch * args.steps
        row = {"batch": batch, "env_steps": env_steps}
        for name, ts in times.items():
            walls = sorted(w for w, _ in ts)
            row[name] = {"env_steps_per_s": env_steps / walls[0],
                         "median_env_steps_per_s": env_steps / float(np.median(walls)),
                         "wall_s": walls, "cpu_s_this_process": sorted(c for _, c in ts)}
        results.append(row)
        gym_rate = row["gym"]["env_steps_per_s"]
        line = "  ".join(f"{n} {row[n]['env_steps_per_s']:6.0f} "
                         f"({row[n]['env_steps_per_s'] / gym_rate:4.2f}x)" for n in times)
        print(f"batch {batch:3d}: {line}", flush=True)
        cpu_line = "  ".join(f"{n} {min(row[n]['cpu_s_this_process']) / env_steps * 1e6:6.0f}"
                             for n in times)
        print(f"  CPU us per env step in this process (worker processes not counted): {cpu_line}",
              flush=True)
        meta = save(args, results)  # after each batch, so that a run cut short keeps it
    print("env steps/s per path; (x) relative to the plain gymnasium loop; "
          f"load average {meta['load_avg_1min']:.1f} on {meta['cpu_count']} CPUs")


def save(args, results: list[dict]) -> dict:
    """Write --json (if given) with the machine's description; returns that description."""
    meta = {"task": args.task, "steps": args.steps, "action_repeat": args.action_repeat,
            "repeats": args.repeats, "cpu_count": os.cpu_count(), "machine": platform.processor()
            or platform.machine(), "load_avg_1min": os.getloadavg()[0]}
    if args.json:
        write_json_atomic(args.json, {"meta": meta, "results": results})
    return meta


if __name__ == "__main__":
    run_main(main)
