"""Throughput of the training loop: updates/s, decisions/s and env steps/s, for 1..S seeds.

    python -m experiments.bench_train --task walker-walk --seeds 1,8 [--precision float32]
        [--set section.key=value ...] [--preset tiny] [--loop N] [--json out.json]

Per (seeds, precision), each timed after a warm-up around a blocking call of a jitted,
seed-vmapped program: update, a `lax.scan` of `--updates` TDM+QT updates from random episodes;
decision, a scan of `--decisions` training decisions (exploration on); with `--loop N`, N whole
training iterations (collect, store, one update per decision): env steps/s, ms per agent step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

import envs
from experiments import check_output, fail, int_in, positive_ints, run_main
from experiments.bench_planning import decision_scan, dump, parser, refuse_set_of, report
from experiments.gpuprofile import compiled, device_profile, per_call, timed
from qttdm_jax import flops, replay
from qttdm_jax import train as train_lib
from qttdm_jax.config import make_config


def _random_buffer(trainer, key, episodes: int):
    s, M, N, K = trainer.schedule, trainer.obs_size, trainer.action_size, trainer.config.agent.num_bins
    buf = replay.init(episodes, s.episode_length, M, N, num_bins=K)  # as training stores them
    for e in range(episodes):
        k1, k2, k3 = jax.random.split(jax.random.fold_in(key, e), 3)
        buf = replay.add(buf, jax.random.normal(k1, (s.episode_length + 1, M)),
                         jax.random.randint(k2, (s.episode_length, N), 0, K),
                         jax.random.uniform(k3, (s.episode_length,)))
    return buf


def bench(trainer, num_seeds: int, updates: int, decisions: int, loop: int, repeats: int,
          profile: bool = False):
    config, env = trainer.config, trainer.env
    keys = train_lib.seed_keys(range(num_seeds))
    states = jax.jit(jax.vmap(trainer.init))(keys)
    buffer = _random_buffer(trainer, jax.random.PRNGKey(1), 4)
    buffers = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_seeds,) + x.shape), buffer)
    s = trainer.schedule
    row = {"seeds": num_seeds, "precision": config.agent.compute_dtype}

    def many_updates(learner, buf, key):
        def one(l, j):
            return trainer.learner_fns.update(l, buf, jax.random.fold_in(key, j))
        return jax.lax.scan(one, learner, jnp.arange(updates))

    if updates:
        f_upd, compile_s = compiled(jax.vmap(many_updates), states.learner, buffers, keys)
        t = timed(f_upd, states.learner, buffers, keys, repeats=repeats)
        row.update(update_compile_s=compile_s, ms_per_update=1e3 * t / updates,
                   updates_per_s=num_seeds * updates / t,
                   update_tflops=num_seeds * updates * flops.update(
                       trainer.tdm_spec if config.agent.uses_tdm else None,
                       trainer.qt_spec if config.agent.uses_qt else None)["flops"] / t / 1e12)
        if profile:
            prof = device_profile(f_upd, states.learner, buffers, keys, hlo_text=f_upd.as_text())
            if prof:
                row.update(update_kernels=prof["kernels"] / updates,
                           update_gpu_busy_fraction=prof["busy_ms"] / prof["wall_ms"],
                           update_top_kernels=prof["top_kernels"],
                           update_by_scope=per_call(prof["by_scope"], updates))

    if decisions:
        obs = jax.vmap(lambda k: env.reset(k).obs)(keys)
        f_act, compile_s = compiled(
            jax.vmap(decision_scan(config, trainer.models, trainer.action_size, decisions)),
            states.learner.acting_params, obs, keys)
        t = timed(f_act, states.learner.acting_params, obs, keys, repeats=repeats)
        row.update(decision_compile_s=compile_s, ms_per_decision=1e3 * t / decisions,
                   decisions_per_s=num_seeds * decisions / t)

    if loop:
        # Start past the seed phase so every iteration plans and updates.
        start = jnp.int32(-(-config.train.seed_steps // (s.episode_length * s.envs)))
        states = states.replace(buffer=jax.vmap(replay.add_batch, in_axes=(0, None, None, None))(
            states.buffer, buffer.obs, buffer.action_bins, buffer.reward))
        run, compile_s = compiled(
            jax.vmap(lambda st, i: trainer.run(st, i, loop), in_axes=(0, None)), states, start)
        t = timed(run, states, start, repeats=1, warmups=1)
        agent_steps = loop * s.episode_length * s.envs
        row.update(loop_compile_s=compile_s, ms_per_agent_step=1e3 * t / agent_steps,
                   env_steps_per_s=num_seeds * agent_steps * s.action_repeat / t)
    return row


COLUMNS = ("seeds", "precision", "ms_per_update", "updates_per_s", "update_tflops",
           "ms_per_decision", "decisions_per_s", "ms_per_agent_step", "env_steps_per_s")


def main(argv=None) -> int:
    p = parser("experiments.bench_train", __doc__, precision="float32,bfloat16", decisions=20,
               least_decisions=0,
               repeats=3, profile="also trace one update call: kernels, GPU-busy fraction, "
                                  "top kernels")
    p.add_argument("--seeds", type=positive_ints, default=[1, 8],
                   help="comma-separated seed counts")
    p.add_argument("--updates", type=int_in(0), default=20,
                   help="updates per timed call (0: none timed)")
    p.add_argument("--loop", type=int_in(0), default=0,
                   help="training iterations to time (0: skip)")
    args = p.parse_args(argv)
    try:
        if not (args.updates or args.decisions or args.loop):
            raise ValueError("--updates 0, --decisions 0 and --loop 0 time nothing: give one of "
                             "them a positive count")
        refuse_set_of(args, {"agent.compute_dtype": "--precision"})
        configs = [make_config(args.task, args.agent, args.preset,
                               list(args.set) + [f"agent.compute_dtype={pr}"])
                   for pr in args.precision.split(",")]
        if args.json is not None:
            check_output(args.json, "--json")
        env = envs.make(args.task, **configs[0].env.overrides())
        trainers = [train_lib.make_train(c, env) for c in configs]  # the budget, the backend
    except ValueError as e:
        return fail(e)
    results = []
    for trainer in trainers:
        for n in args.seeds:
            results.append(bench(trainer, n, args.updates, args.decisions, args.loop, args.repeats,
                                 args.profile))
            dump(args, results)
    report(args, results, COLUMNS)
    return 0


if __name__ == "__main__":
    run_main(main)
