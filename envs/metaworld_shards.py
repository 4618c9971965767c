"""Parallel shards for the MetaWorld lane pool: the same object, run in several processes.

`Shards(factory, workers, name)` holds `workers` objects built by `factory()`; `run(op, jobs)`
calls `getattr(obj, op)(*args)` on every listed shard at once and returns their results. Shard 0
runs in the caller's thread, the others in spawned processes (`factory` must be picklable; not
threads: MetaWorld's Python reward code holds the GIL). A dead or failing worker raises
`ShardError` once every shard has answered; `replace_dead()` starts fresh ones. No JAX here.
"""

from __future__ import annotations

import atexit
import multiprocessing
import signal
import traceback
import weakref
from typing import Any, Callable


class ShardError(RuntimeError):
    """A worker process died or its shard failed outside the shard object's own error handling."""


def describe(exc: BaseException) -> str:
    """An exception with its traceback, as text (exceptions cross process boundaries as text)."""
    return f"{type(exc).__name__}: {exc}\n{''.join(traceback.format_exception(exc)).rstrip()}"


def _worker_main(conn, factory: Callable[[], Any]) -> None:
    # A terminal's Ctrl-C (and a batch system's SIGTERM) reaches the whole process group; the
    # main process then checkpoints after its chunk, which needs the workers until the chunk
    # ends. They stop when the parent closes them (`close`, also at its exit) or dies (EOF).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    obj = factory()
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        op, args = msg
        try:
            conn.send(("ok", getattr(obj, op)(*args)))
        except Exception as exc:  # a bug outside the object's own guards; keep serving
            conn.send(("fatal", describe(exc)))


class _ProcessShard:
    """An object in a spawned worker process, started when it is first used."""

    def __init__(self, factory: Callable[[], Any], index: int, name: str):
        self.factory = factory
        self.index = index
        self.name = name
        self.proc = None
        self._sent = False
        self._start_failure: ShardError | None = None

    def _ensure_started(self) -> None:
        if self.proc is None:
            ctx = multiprocessing.get_context("spawn")  # fork after JAX started threads can hang
            conn, child = ctx.Pipe()
            proc = ctx.Process(target=_worker_main, args=(child, self.factory),
                               name=f"{self.name}-worker{self.index}", daemon=True)
            try:
                proc.start()
            except Exception as exc:  # e.g. spawn needs a working directory that still exists
                conn.close()
                raise ShardError(f"worker process {self.index} could not start: "
                                 f"{type(exc).__name__}: {exc}") from exc
            finally:
                child.close()
            self.conn, self.proc = conn, proc
            # before multiprocessing's own exit hook (registered earlier, so run later), whose
            # SIGTERM the worker ignores and whose join would then wait forever
            atexit.register(self.close)

    def _died(self) -> ShardError:
        self.proc.join(timeout=1)
        return ShardError(f"worker process {self.index} died (exit code {self.proc.exitcode}); "
                          "its lanes are lost and must be reset")

    def submit(self, op: str, args: tuple) -> None:
        try:
            self._ensure_started()
        except ShardError as exc:  # reported by `result`, after the other shards' results
            self._start_failure, self._sent = exc, False
            return
        try:
            self.conn.send((op, args))
            self._sent = True
        except (BrokenPipeError, EOFError, OSError):
            self._sent = False

    def result(self):
        if self._start_failure is not None:
            failure, self._start_failure = self._start_failure, None
            raise failure
        if not self._sent:
            raise self._died()
        self._sent = False
        try:
            while not self.conn.poll(1.0):
                if not self.proc.is_alive():
                    raise self._died()
            status, payload = self.conn.recv()
        except (BrokenPipeError, EOFError, OSError):
            raise self._died() from None
        if status != "ok":
            raise ShardError(f"worker process {self.index} failed: {payload}")
        return payload

    @property
    def alive(self) -> bool:
        return self.proc is None or self.proc.is_alive()

    def close(self) -> None:
        if self.proc is None:
            return
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout=5)
        if self.proc.is_alive():
            self.proc.kill()
        self.conn.close()


class _LocalShard:
    """An object in this process, run in the caller's thread when its result is asked for."""

    def __init__(self, obj: Any):
        self.obj = obj
        self._pending = None

    def submit(self, op: str, args: tuple) -> None:
        self._pending = (op, args)

    def result(self):
        (op, args), self._pending = self._pending, None
        return getattr(self.obj, op)(*args)

    alive = True

    def close(self) -> None:
        close = getattr(self.obj, "close", None)
        if close is not None:
            close()


def _close_all(shards: list) -> None:
    for s in shards:
        s.close()


class Shards:
    """`workers` objects from `factory`, shard 0 in this thread (see the module docstring)."""

    def __init__(self, factory: Callable[[], Any], workers: int, name: str):
        self.factory = factory
        self.name = name
        shards: list[Any] = [_LocalShard(factory())]
        shards += [_ProcessShard(factory, k, name) for k in range(1, workers)]
        self._shards = shards
        self._finalizer = weakref.finalize(self, _close_all, shards)

    def __len__(self) -> int:
        return len(self._shards)

    def __getitem__(self, k: int):
        return self._shards[k]

    @property
    def local(self) -> Any:
        """Shard 0's object (it lives in this process)."""
        return self._shards[0].obj

    def run(self, op: str, jobs: list[tuple[int, tuple]]) -> list:
        """jobs [(shard, args)], each shard at most once -> [result] in the order of `jobs`.

        Every shard's part runs at the same time; shard 0 runs in this thread, overlapping with
        the others. Raises the first `ShardError` once all results are collected.
        """
        for k, args in jobs:
            self._shards[k].submit(op, args)
        results: dict[int, Any] = {}
        failure = None
        for k, _ in sorted(jobs, key=lambda job: job[0] != 0):  # shard 0 first: it runs now
            try:
                results[k] = self._shards[k].result()
            except ShardError as exc:
                failure = failure or exc
        if failure is not None:
            raise failure
        return [results[k] for k, _ in jobs]

    def replace_dead(self) -> list[int]:
        """Replaces the worker processes that died by new ones -> the indices replaced."""
        dead = [k for k, s in enumerate(self._shards) if not s.alive]
        for k in dead:
            self._shards[k].close()
            self._shards[k] = _ProcessShard(self.factory, k, self.name)
        return dead

    def close(self) -> None:
        """Stops the worker processes and closes every object."""
        self._finalizer()
