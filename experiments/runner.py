"""The host loop of a training run: compile once, run chunks, log, checkpoint, stop cleanly.

Kept apart from the flag parsing in `experiments/train.py`; everything inside a chunk runs on
the device, and metrics come back only at chunk boundaries.
"""

from __future__ import annotations

import dataclasses
import platform
import signal
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.runlog import (EVAL_COLUMNS, METRICS_COLUMNS, CsvLog, TensorBoard,
                                rows_from_eval, rows_from_metrics, write_json_atomic)
from qttdm_jax import checkpoint, replay, sharding
from qttdm_jax import train as train_lib
from qttdm_jax.config import ExperimentConfig

FORMAT = 1


class _Stop:
    """Turns the first SIGINT/SIGTERM into a request to checkpoint and stop after this chunk."""

    def __init__(self):
        self.signal = None
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.signal is not None:  # a second signal: stop now
            raise KeyboardInterrupt
        self.signal = signum
        print(f"\nreceived {signal.Signals(signum).name}: checkpointing after this chunk "
              "(send again to stop at once)", file=sys.stderr)

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


class Runner:
    def __init__(self, args, config: ExperimentConfig, seeds, env, schedule, out: Path,
                 resumed_config: ExperimentConfig | None = None):
        self.args, self.config, self.seeds, self.env = args, config, list(seeds), env
        self.schedule, self.out = schedule, out
        self.resumed_config = resumed_config
        self.ckpt_dir = out / "checkpoints"

    def _say(self, msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    def _restore(self, trainer, init_fn, keys):
        step = checkpoint.latest_step(self.ckpt_dir)
        if step is None:
            from experiments.train import UsageError

            raise UsageError(f"nothing to resume: no checkpoint in {self.ckpt_dir}")
        old = self.resumed_config or self.config
        old_trainer = train_lib.make_train(old, self.env)
        template = jax.jit(jax.vmap(old_trainer.init))(keys)
        states, meta = checkpoint.restore(self.ckpt_dir, template, step)
        want = self.schedule.buffer_episodes
        if old_trainer.schedule.buffer_episodes != want:
            states = states.replace(buffer=jax.vmap(lambda b: replay.grow(b, want))(states.buffer))
        return states, int(meta["iteration"])

    def _write_config(self) -> None:
        write_json_atomic(self.out / "config.json", {
            "format": FORMAT,
            "config": self.config.to_dict(),
            "seeds": self.seeds,
            "schedule": dataclasses.asdict(self.schedule),
            "env": {"observation_size": self.env.observation_size,
                    "action_size": self.env.action_size,
                    "action_repeat": self.env.action_repeat,
                    "episode_length": self.env.episode_length},
            "devices": [str(d) for d in jax.devices()],
            "versions": {"python": platform.python_version(), "jax": jax.__version__},
        })

    def _checkpoint(self, states, iteration: int) -> None:
        checkpoint.save(self.ckpt_dir, iteration, states, {
            "format": FORMAT, "iteration": iteration, "seeds": self.seeds,
            "env_steps": iteration * self.schedule.env_steps_per_iteration,
            "config": self.config.to_dict()})

    def run(self) -> int:
        cfg, s, args = self.config, self.schedule, self.args
        if args.distributed:
            jax.distributed.initialize()
        trainer = train_lib.make_train(cfg, self.env)
        keys = train_lib.seed_keys(self.seeds)
        init_fn = jax.jit(jax.vmap(trainer.init))
        start = 0
        if args.resume:
            states, start = self._restore(trainer, init_fn, keys)
        else:
            states = init_fn(keys)
        self._write_config()
        if start >= s.iterations:
            self._say(f"run already complete: {start} of {s.iterations} iterations done; give a "
                      "larger --env-steps to continue it")
            return 0

        mesh = sharding.seed_mesh(len(self.seeds))
        if mesh.devices.size > 1:  # one device: leave placement alone (same program as a test's)
            states = sharding.shard_seeds(states, mesh)
        run_fn = jax.jit(jax.vmap(trainer.run, in_axes=(0, None, None)), static_argnums=2)
        eval_fn = jax.jit(jax.vmap(trainer.evaluate, in_axes=(0, None)))
        evals_at = set(s.eval_iterations)

        def chunk_at(it: int) -> int:  # chunks end at evaluation points
            nxt = min(e for e in s.eval_iterations if e >= it)
            return min(args.chunk, nxt - it + 1)

        chunk = chunk_at(start)

        metrics_log = CsvLog(self.out / "metrics.csv", METRICS_COLUMNS)
        eval_log = CsvLog(self.out / "eval.csv", EVAL_COLUMNS)
        if args.resume:
            metrics_log.truncate_to(start)
            eval_log.truncate_to(start)
        tb = None if args.no_tensorboard else TensorBoard(self.out, self.seeds)

        self._say(f"{cfg.task} / {cfg.agent.kind}: {len(self.seeds)} seed(s) on "
                  f"{mesh.devices.size} device(s) [{jax.devices()[0].platform}], "
                  f"{s.iterations} iterations of {s.env_steps_per_iteration} env steps, "
                  f"{s.updates_per_iteration} updates each; starting at iteration {start}")
        t0 = time.perf_counter()
        compiled = {chunk: run_fn.lower(states, jnp.int32(start), chunk).compile()}
        eval_compiled = eval_fn.lower(states, jnp.int32(start)).compile()
        self._say(f"compiled in {time.perf_counter() - t0:.1f} s")

        progress = None
        if not args.no_progress:
            from tqdm import tqdm

            progress = tqdm(total=s.iterations * s.env_steps_per_iteration,
                            initial=start * s.env_steps_per_iteration, unit="step",
                            unit_scale=True, dynamic_ncols=True, file=sys.stderr)
        it, done_steps, t_run = start, 0, time.perf_counter()
        last_ckpt, last_line = start, time.perf_counter()
        with _Stop() as stop:
            try:
                while it < s.iterations:
                    n = chunk_at(it)
                    if n not in compiled:
                        compiled[n] = run_fn.lower(states, jnp.int32(it), n).compile()
                    states, m = compiled[n](states, jnp.int32(it))
                    m = jax.device_get(m)
                    rows = rows_from_metrics(m, self.seeds)
                    evals = []
                    if it + n - 1 in evals_at:
                        evals = rows_from_eval(jax.device_get(eval_compiled(states, jnp.int32(it + n - 1))),
                                               self.seeds)
                    metrics_log.append(rows)
                    eval_log.append(evals)
                    metrics_log.flush()
                    eval_log.flush()
                    if tb is not None:
                        tb.write(rows, evals)
                        tb.flush()
                    it += n
                    done_steps += n * s.env_steps_per_iteration
                    if progress is not None:
                        ret = np.nanmean(m["episode_return"][:, -1])
                        post = {"return": f"{ret:.1f}",
                                "steps/s": f"{done_steps / (time.perf_counter() - t_run):.0f}"}
                        if evals:
                            post["eval"] = f"{np.mean([e['return_mean'] for e in evals]):.1f}"
                        progress.set_postfix(post)
                        progress.update(n * s.env_steps_per_iteration)
                    elif evals or time.perf_counter() - last_line > 30 or it >= s.iterations:
                        # --no-progress (logs, detached runs): a plain line instead of a bar
                        last_line = time.perf_counter()
                        line = (f"iteration {it}/{s.iterations}: {it * s.env_steps_per_iteration} "
                                f"env steps, {done_steps / (last_line - t_run):.0f} env steps/s, "
                                f"return {np.nanmean(m['episode_return'][:, -1]):.1f}")
                        if evals:
                            line += ", eval " + " ".join(f"{e['return_mean']:.1f}" for e in evals)
                        self._say(line)
                    bad = np.asarray(m["skipped_consecutive"])[:, -1]
                    if np.any(bad >= cfg.train.max_skipped_updates):
                        seed = self.seeds[int(np.argmax(bad))]
                        raise FloatingPointError(
                            f"stopped: seed {seed} had {int(bad.max())} consecutive non-finite "
                            f"updates at iteration {it - 1} (train.max_skipped_updates="
                            f"{cfg.train.max_skipped_updates}); the last checkpoint is iteration "
                            f"{last_ckpt}")
                    every = cfg.train.checkpoint_every
                    due = it >= s.iterations or stop.signal is not None or (
                        every > 0 and it // every > (it - n) // every)
                    if due:
                        self._checkpoint(states, it)
                        last_ckpt = it
                    if stop.signal is not None:
                        self._say(f"stopped at iteration {it}; checkpoint saved: continue with "
                                  "--resume")
                        return 128 + stop.signal
            finally:
                if progress is not None:
                    progress.close()
                metrics_log.close()
                eval_log.close()
                if tb is not None:
                    tb.close()
        elapsed = time.perf_counter() - t_run
        self._say(f"done: {done_steps} env steps in {elapsed:.1f} s "
                  f"({done_steps / max(elapsed, 1e-9):.0f} env steps/s over {len(self.seeds)} seed(s))")
        return 0
