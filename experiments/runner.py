"""The host loop of a training run: run chunks on the device, log, checkpoint, stop cleanly.

Everything inside a chunk runs on the device; metrics come back only at chunk boundaries, which
end at every evaluation point.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import platform
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs import registry
from experiments import inform
from experiments.runlog import (EVAL_COLUMNS, METRICS_COLUMNS, CsvLog, TensorBoard,
                                rows_from_eval, rows_from_metrics, write_json_atomic)
from qttdm_jax import checkpoint, replay, sharding
from qttdm_jax.checkpoint import CheckpointError
from qttdm_jax.config import differences, flat
from qttdm_jax import train as train_lib

# The run's layout in config.json and each checkpoint's metadata. 2 (2026-12-18): the "qt" and
# "tdm" agents' learners hold only the model they train; "qt-tdm" checkpoints are unchanged.
FORMAT = 2


class _Stop:
    """The first SIGINT/SIGTERM asks to checkpoint and stop after this chunk; a second, a second
    or more later, exits at once, as SIGKILL would (the run directory survives that:
    checkpoints are written whole, and a resume names log rows torn past the last one). One
    during the compile exits at once: nothing new is there to save.

    A thread hears each signal as it comes, through the wakeup fd: Python runs handlers only
    between bytecodes, so a compiled chunk or a compile would hold them (and fold two signals
    into one) until it returns. Deliveries within `REPEAT_S` of the first are one request:
    timeout(1) signals its child, then its process group, and a shell may forward a Ctrl-C
    that the terminal sent the run as well."""

    REPEAT_S = 1.0

    def __init__(self, say: Callable[[str], None]):
        self.signal, self._old, self._at = None, {}, 0.0
        self.say = say  # where its lines go: the runner points it at the bar once there is one
        self.compiling = True  # then chunks, whose ends are where a run checkpoints
        self.saved = None  # the iteration of the newest checkpoint, once there is one
        self.logged = False  # whether metrics.csv holds rows (what a fresh start would delete)

    def __enter__(self):
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("run_training must run in the main thread: it answers "
                               "SIGINT/SIGTERM with a checkpoint, and only the main thread "
                               "may set signal handlers")
        for s in (signal.SIGINT, signal.SIGTERM):  # the C handler writes the wakeup fd
            self._old[s] = signal.signal(s, lambda signum, frame: None)
        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)
        self._old_fd = signal.set_wakeup_fd(self._w, warn_on_full_buffer=False)
        self._thread = threading.Thread(target=self._listen, daemon=True)
        self._thread.start()
        return self

    def _listen(self):
        while data := os.read(self._r, 64):  # b"" once __exit__ closes the write end
            for signum in data:
                if signum in self._old:
                    self._heard(signum)
                elif self._old_fd != -1:  # another's (asyncio's), passed on
                    try:
                        os.write(self._old_fd, bytes([signum]))
                    except OSError:
                        pass

    def _heard(self, signum: int) -> None:
        name, now = signal.Signals(signum).name, time.monotonic()
        if self.signal is None and self.compiling:  # nothing new to save: no wait for the compile
            self.say(f"\nreceived {name} during the compile: stopping now, nothing new to "
                     "checkpoint; " + self._next())
            os._exit(128 + signum)
        if self.signal is None:
            self.signal, self._at = signum, now
            self.say(f"\nreceived {name}: checkpointing after this chunk (send again, 1 s or "
                     "more later, to stop at once, losing the iterations since the last "
                     "checkpoint)")
        elif now - self._at >= self.REPEAT_S:
            self.say(f"received {name}, a second signal: stopping without a checkpoint; "
                     + self._next())
            os._exit(128 + signum)

    def _next(self) -> str:
        if self.saved is not None:
            return f"--resume continues from iteration {self.saved}"
        return ("none was saved yet: " + ("start the run again with --force (it deletes the "
                                          "iterations logged)" if self.logged else
                                          "the same command starts it again"))

    def __exit__(self, *exc):
        signal.set_wakeup_fd(self._old_fd)
        for s, h in self._old.items():
            signal.signal(s, h)
        os.close(self._w)
        self._thread.join()
        os.close(self._r)


def restore_run(trainer, saved_trainer, seeds, ckpt_dir: Path, say=inform):
    """(states, iteration) of the newest intact checkpoint in `ckpt_dir`, made to fit `trainer`.

    `saved_trainer` is the run as its config.json describes it. Each checkpoint records the
    buffer capacity it was saved with: config.json already holds a resumed run's larger budget
    while its last checkpoints still hold the smaller buffer (a run killed before its first
    checkpoint at the new budget, or a fallback past a damaged one). A larger budget grows the
    replay buffer, keeping every stored episode.
    """
    template = jax.eval_shape(jax.vmap(saved_trainer.init), train_lib.seed_keys(seeds))

    def fitting(metadata):  # leaves with an episode axis: [seeds, capacity, ...]
        agent = saved_trainer.config.agent
        if metadata.get("format", 1) < 2 and not agent.terminal_value:
            raise checkpoint.CheckpointRefused(
                f"it holds run format {metadata.get('format', 1)}, whose {agent.kind!r} agent also "
                "stored the model it does not train; this code reads format 2 (resume or "
                "evaluate it with qttdm-jax commit 12ed1b3, or start the run again: train's "
                "--force, or for a study's run, delete its directory)")
        capacity = metadata.get("buffer_episodes", saved_trainer.schedule.buffer_episodes)
        return template.replace(buffer=jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape[:1] + (capacity,) + x.shape[2:], x.dtype)
            if x.ndim > 1 else x, template.buffer))

    got = checkpoint.restore_newest(ckpt_dir, fitting)
    for step, reason in got.skipped:
        say(f"skipped checkpoint {step}: {reason}")
    _check_matches(got, saved_trainer, seeds, ckpt_dir.parent / "config.json")
    say(f"resuming from checkpoint {got.step} (iteration {got.metadata['iteration']})")
    states = got.state
    want = trainer.schedule.buffer_episodes
    if states.buffer.capacity != want:
        states = states.replace(buffer=jax.vmap(lambda b: replay.grow(b, want))(states.buffer))
    # uncommitted arrays, as a fresh run's `jit(vmap(init))` gives: orbax places each leaf on a
    # device, which on one device changes the lowered program's text, so the first resume
    # missed the compilation cache of the fresh run
    states = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), states)
    return states, int(got.metadata["iteration"])


def _check_matches(got, saved_trainer, seeds, config_path: Path) -> None:
    """CheckpointError unless checkpoint `got` was saved by the run that `config_path` describes
    (`saved_trainer`'s config; the budget aside, which may have grown since, and env.workers,
    which changes no result)."""
    meta, where = got.metadata, f"checkpoint {got.step}"
    fix = f"restore {config_path} as the run saved it"
    if [int(x) for x in meta.get("seeds", seeds)] != list(seeds):
        raise CheckpointError(f"{config_path} lists seeds {list(seeds)}, {where} holds seeds "
                              f"{meta['seeds']}: {fix}")
    saved, given = flat(meta.get("config", {})), flat(saved_trainer.config.to_dict())
    for key in differences(meta.get("config", {}), saved_trainer.config.to_dict())[:1]:
        raise CheckpointError(f"{key} is {given[key]!r} in {config_path} but {saved[key]!r} "
                              f"in {where}: {fix} (only --env-steps may change, upwards)")
    if meta["iteration"] > saved_trainer.schedule.iterations:
        raise CheckpointError(f"{where} is at iteration {meta['iteration']}, past the "
                              f"{saved_trainer.schedule.iterations} iterations of {config_path}'s "
                              f"train.env_steps={saved_trainer.config.train.env_steps}: {fix}")


# What a run's numbers depend on beyond the config: the simulators and the learning libraries.
_RECORDED_PACKAGES = ("jax", "jaxlib", "flax", "optax", "mujoco", "mujoco-mjx", "metaworld")


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def write_config(out: Path, trainer, seeds, command: dict, devices) -> None:
    """config.json: the run, and what this start of it ran on (`devices`: the seeds' mesh)."""
    env = trainer.env
    write_json_atomic(out / "config.json", {
        "format": FORMAT,
        "config": trainer.config.to_dict(),
        "seeds": list(seeds),
        "command": command,
        "schedule": dataclasses.asdict(trainer.schedule),
        "env": {"observation_size": env.observation_size, "action_size": env.action_size,
                "action_repeat": env.action_repeat, "episode_length": env.episode_length},
        "devices": [f"{d} ({d.device_kind})" for d in devices],
        "versions": {"python": platform.python_version(),
                     **{name: _version(name) for name in _RECORDED_PACKAGES}},
    })


class _Logs:
    """The run directory's logs, cut back to `start` iterations when a run is resumed."""

    def __init__(self, out: Path, seeds, start: int, resume: bool, tensorboard: bool, evals_at,
                 envs_per_seed: int, say):
        self.metrics = CsvLog(out / "metrics.csv", METRICS_COLUMNS)
        self.evals = CsvLog(out / "eval.csv", EVAL_COLUMNS)
        if resume:
            metrics_kept = self.metrics.truncate_to(start)[0]
            # an extended run drops the old budget's final evaluation where the new budget has
            # none: its eval.csv is then the larger run's from the start
            evals_kept, dropped = self.evals.truncate_to(start, among=evals_at)
            if steps := sorted({int(r["env_step"]) for r in dropped if r["env_step"].isdecimal()}):
                say(f"note: eval.csv's evaluation at {', '.join(map(str, steps))} env steps "
                    "(the old budget's last, not an evaluation point of the new one) is dropped")
            want = (start * envs_per_seed * len(seeds),
                    sum(e < start for e in evals_at) * len(seeds))
            for log, k, w in zip((self.metrics, self.evals), (metrics_kept, evals_kept), want):
                if k < w:  # damaged or edited outside a run: a run rewrites what it tore
                    say(f"warning: {log.path} lacks {w - k} of the {w} rows of the iterations "
                        f"before {start} that the checkpoint covers; they stay missing")
        self.tb = None
        # a resume rebuilds the events from the cut CSVs, each (tag, step) once; with
        # --no-tensorboard too, or tb/ would keep the iterations the CSVs dropped
        if tensorboard or (resume and (out / "tb").is_dir()):
            self.tb = TensorBoard(out, seeds)
            if resume:
                self.tb.rebuild(self.metrics.path, self.evals.path)
            if not tensorboard:
                self.tb.close()
                self.tb = None
                say(f"note: {out / 'tb'} is cut back to iteration {start}; --no-tensorboard "
                    "adds no events to it")

    def write(self, rows, evals) -> None:
        self.metrics.append(rows)
        self.evals.append(evals)
        if self.tb is not None:
            self.tb.write(rows, evals)

    def close(self) -> None:
        for log in (self.metrics, self.evals, self.tb):
            if log is not None:
                log.close()


class _Rate:
    """Env steps per second of training since the window opened, evaluation seconds left out:
    since the start, the seed phase (many times faster) would hold it up, and an evaluation
    costs several iterations at the paper's sizes."""

    def __init__(self, now: float):
        self.restart(now)

    def restart(self, now: float) -> None:
        self.t, self.steps, self.eval_s = now, 0, 0.0

    def add(self, steps: int, eval_s: float) -> None:
        self.steps += steps
        self.eval_s += eval_s

    def per_s(self, now: float) -> float:
        return self.steps / max(now - self.t - self.eval_s, 1e-9)


class _Progress:
    """A tqdm bar, or (for logs and detached runs) a plain line every 30 s and at evaluations.
    Evaluations are lines of their own in both: a bar's suffix is overwritten."""

    def __init__(self, schedule, start: int, bar: bool, say, success: bool):
        self.s, self._say, self.success = schedule, say, success  # success: MetaWorld's metric
        self.t0, self.last = time.perf_counter(), 0.0
        self._rate = _Rate(self.t0)  # since the last line (or update, under a bar)
        self.bar, self.final = None, ""
        if bar:
            from tqdm import tqdm

            # without tqdm's own rate: it counts the evaluations, the suffix's does not
            self.bar = tqdm(total=schedule.env_steps,
                            initial=start * schedule.env_steps_per_iteration, unit="step",
                            unit_scale=True, dynamic_ncols=True, file=sys.stderr,
                            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} "
                                       "[{elapsed}<{remaining}{postfix}]")

    def say(self, msg: str) -> None:
        """A line above the bar (the bar is redrawn under it), from any thread."""
        if self.bar is None:
            self._say(msg)
            return
        with self.bar.external_write_mode(file=sys.stderr):
            self._say(msg.lstrip("\n"))

    def update(self, it: int, n: int, metrics, evals, eval_s: float = 0.0) -> None:
        """After iterations it-n..it-1; `evals`, if any, took `eval_s` seconds (shown: at the
        paper's sizes an evaluation costs several training iterations)."""
        now = time.perf_counter()
        self._rate.add(n * self.s.env_steps_per_iteration, eval_s)
        rate = self._rate.per_s(now)
        ret = float(np.nanmean(metrics["episode_return"][:, -1]))
        ev = ""  # each seed's evaluation, in seed order
        if evals:
            ev = " ".join(f"{e['return_mean']:.1f}" for e in evals)
            if self.success:
                ev += ", success " + " ".join(f"{100 * e['success_rate']:.0f}%" for e in evals)
            ids = (f"seed {evals[0]['seed']}" if len(evals) == 1 else
                   f"seeds {evals[0]['seed']}..{evals[-1]['seed']}")
            self.final = f"; last evaluation ({ids}): return {ev}"
        if self.bar is not None:
            self._rate.restart(now)
            # one redraw, with the new count and suffix together
            self.bar.set_postfix_str(f"training return {ret:.1f}, {rate:.0f} steps/s",
                                     refresh=False)
            self.bar.update(n * self.s.env_steps_per_iteration)
        elif evals or now - self.last > 30 or it >= self.s.iterations:
            self.last = now
            self._rate.restart(now)
            self._say(f"iteration {it}/{self.s.iterations}: {it * self.s.env_steps_per_iteration} "
                      f"env steps, {rate:.0f} env steps/s (per seed, since the last line), "
                      f"training return {ret:.1f}")
        if evals:  # a line of its own in both modes, as grep finds it
            self.say(f"evaluation at {it * self.s.env_steps_per_iteration} env steps "
                     f"({ids}, {eval_s:.1f} s): return {ev}")

    def close(self) -> float:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        return time.perf_counter() - self.t0


def _check_skipped(metrics, seeds, it: int, limit: int, last_ckpt: int | None) -> None:
    bad = np.asarray(metrics["skipped_consecutive"])[:, -1]
    if np.any(bad >= limit):
        seed = seeds[int(np.argmax(bad))]
        raise FloatingPointError(
            f"stopped: seed {seed} had {int(bad.max())} consecutive non-finite updates at "
            f"iteration {it - 1} (train.max_skipped_updates={limit}); "
            + (f"the last checkpoint is iteration {last_ckpt}" if last_ckpt is not None else
               "no checkpoint was saved"))


def run_training(trainer, seeds, out: Path, states, start: int = 0, *, chunk: int = 1,
                 resume: bool = False, tensorboard: bool = True, progress: bool = True,
                 command: dict | None = None, say: Callable[[str], None] = inform) -> int:
    """Run iterations start .. end of `trainer`'s schedule from `states` ([S]-stacked), logging
    into `out` and checkpointing into `out/checkpoints`. Returns the process exit code (0, or
    128 + the signal that stopped it after its checkpoint; 0 where that signal came during the
    last chunk, since the run is then complete)."""
    cfg, s = trainer.config, trainer.schedule
    ckpt_dir = out / "checkpoints"
    shardable = trainer.env.unwrapped.shardable
    mesh = sharding.seed_mesh(len(seeds), shardable)
    used = list(mesh.devices.flat)
    if start >= s.iterations:
        write_config(out, trainer, seeds, command or {}, used)
        say(f"run already complete: {start} of {s.iterations} iterations done; give a larger "
            "--env-steps to continue it")
        return 0
    if len(used) > 1:  # one device: leave placement alone (same program as a test's)
        states = sharding.shard_seeds(states, mesh)
    run_fn = jax.jit(jax.vmap(trainer.run, in_axes=(0, None, None)), static_argnums=2)
    eval_fn = jax.jit(jax.vmap(trainer.evaluate, in_axes=(0, None)))
    evals_at = set(s.eval_iterations)

    def chunk_at(it: int) -> int:  # chunks end at evaluation points
        return min(chunk, min(e for e in s.eval_iterations if e >= it) - it + 1)

    present = len(jax.devices())
    if len(used) < present and not shardable:
        say(f"warning: 1 of {present} devices used: {cfg.task} steps its simulators through "
            "ordered host calls, which XLA cannot split over devices")
    elif len(used) < present:
        say(f"warning: {len(used)} of {present} devices used: the seeds are split evenly, and "
            f"{len(seeds)} seeds divide evenly over {len(used)}; a multiple of {present} uses "
            "them all")
    say(f"{cfg.task} / {cfg.agent.kind}: {len(seeds)} seed(s) on {len(used)} device(s) "
        f"[{jax.devices()[0].platform}], {s.iterations} iterations of "
        f"{s.env_steps_per_iteration} env steps, {s.updates_per_iteration} updates each; "
        f"starting at iteration {start}")
    if not resume:  # from here on the directory is a run (--force and --resume know it)
        write_config(out, trainer, seeds, command or {}, used)
    t0, bar, logs = time.perf_counter(), None, None
    with _Stop(say) as stop:  # from the compile on: a compiled chunk would hold a handler
        stop.saved = start if resume else None
        try:
            lowered = (run_fn.lower(states, jnp.int32(start), chunk_at(start)),
                       eval_fn.lower(states, jnp.int32(start)))
            t1 = time.perf_counter()
            compiled, eval_compiled = ({chunk_at(start): lowered[0].compile()},
                                       lowered[1].compile())
            stop.compiling = False
            now = time.perf_counter()
            # a resume's config (its budget, its devices) and its logs cut to the checkpoint
            # (an extension drops the old final evaluation) once compiled: a resume stopped
            # in its compile leaves the run as it was
            if resume:
                write_config(out, trainer, seeds, command or {}, used)
            logs = _Logs(out, seeds, start, resume, tensorboard, evals_at, s.envs, say)
            # tracing is Python's share, paid again at a start the compilation cache serves
            say(f"compiled in {now - t0:.1f} s ({t1 - t0:.1f} s tracing, {now - t1:.1f} s XLA)")
            bar = _Progress(s, start, progress, say, cfg.task in registry.names("metaworld"))
            stop.say = bar.say  # a signal's line above the bar, not glued to it
            it = start
            every = cfg.train.checkpoint_every
            while it < s.iterations:
                n = chunk_at(it)
                if n not in compiled:
                    compiled[n] = run_fn.lower(states, jnp.int32(it), n).compile()
                states, m = compiled[n](states, jnp.int32(it))
                m = jax.device_get(m)
                evals, eval_s = [], time.perf_counter()
                if it + n - 1 in evals_at:
                    ev = eval_compiled(states, jnp.int32(it + n - 1))
                    evals = rows_from_eval(jax.device_get(ev), seeds)
                eval_s = time.perf_counter() - eval_s
                logs.write(rows_from_metrics(m, seeds), evals)
                stop.logged = True
                it += n
                bar.update(it, n, m, evals, eval_s)
                _check_skipped(m, seeds, it, cfg.train.max_skipped_updates, stop.saved)
                stopping = stop.signal  # once: the listener may set it at any moment
                if it >= s.iterations or stopping is not None or (
                        every > 0 and it // every > (it - n) // every):
                    checkpoint.save(ckpt_dir, it, states, {
                        "format": FORMAT, "iteration": it, "seeds": list(seeds),
                        "env_steps": it * s.env_steps_per_iteration, "config": cfg.to_dict(),
                        "buffer_episodes": s.buffer_episodes})
                    stop.saved = it
                if stopping is not None and it >= s.iterations:  # nothing left to resume
                    bar.say(f"the run ended with iteration {it}, its last: finishing")
                elif stopping is not None:
                    bar.say(f"stopped at iteration {it}; checkpoint saved: continue with --resume")
                    return 128 + stopping
        finally:
            elapsed = bar.close() if bar is not None else 0.0
            if logs is not None:
                logs.close()
    done = (it - start) * s.env_steps_per_iteration
    rate = done / max(elapsed, 1e-9)
    say(f"done: {done} env steps per seed in {elapsed:.1f} s after the compile ({rate:.0f} env "
        f"steps/s per seed, {rate * len(seeds):.0f} over the {len(seeds)} seed(s)){bar.final}")
    return 0
