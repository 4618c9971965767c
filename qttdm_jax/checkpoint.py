"""Checkpoints of a run's state: orbax's `CheckpointManager`, plus the two things it lacks.

Steps `<directory>/<step>/` are saved synchronously (orbax renames a step into place only once it
is complete), and old ones are renamed out of the step names before they are deleted, so a crash
never leaves a half-written or half-deleted step listed. Each holds `state` and `meta` (the
caller's metadata, the format version, and every leaf's path, shape, dtype and CRC-32, which
`restore` checks: orbax misses flipped bytes). Local file systems, one writer, one process.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import json
import logging
import pathlib
import shutil
import sys
import traceback
import zlib
from typing import Any, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp

from qttdm_jax import checks

FORMAT_VERSION = 2


class CheckpointError(ValueError):
    """A checkpoint is missing, damaged, of another format version, or does not fit the
    template; the message names the path and what is wrong."""


class CheckpointRefused(CheckpointError):
    """The template function refused a checkpoint's metadata (a run format this code does not
    read): a property of the run, so `restore_newest` tries no older checkpoint."""


class Restored(NamedTuple):
    state: Any
    metadata: dict
    step: int
    skipped: list[tuple[int, str]]  # newer checkpoints that did not restore, and why


# Orbax removes a step by renaming it into this folder (not a step's name, so never listed);
# `save` empties it.
_TRASH = ".removing"


def _manager(directory, keep: int | None = None) -> ocp.CheckpointManager:
    # a save (keep given) also deletes the temporary folder of a save that a kill interrupted:
    # a resume from an older checkpoint would not write that step again
    options = ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False,
                                           max_to_keep=keep, todelete_subdir=_TRASH,
                                           cleanup_tmp_directories=keep is not None)
    return ocp.CheckpointManager(pathlib.Path(directory).absolute(), options=options)


def _orbax_leftover(unraisable) -> bool:
    """Whether an unraisable exception is debris of a failed orbax read: one of the read
    coroutines it abandons, or a tensorstore read finishing after orbax closed its event loop."""
    code = getattr(unraisable.object, "cr_code", None)
    if code is not None:
        return "orbax" in code.co_filename
    frames = [f.f_code.co_name for f, _ in traceback.walk_tb(unraisable.exc_traceback)]
    return (isinstance(unraisable.exc_value, RuntimeError)
            and "Event loop is closed" in str(unraisable.exc_value)
            and "call_soon_threadsafe" in frames)


@functools.cache
def _drop_orbax_leftovers() -> None:
    """Route unraisable exceptions past `_orbax_leftover` from now on (once), for the whole
    process: tensorstore's late callbacks can fire after the restore returned."""
    previous = sys.unraisablehook

    def hook(unraisable):
        if not _orbax_leftover(unraisable):
            previous(unraisable)

    sys.unraisablehook = hook


@contextlib.contextmanager
def _quiet():
    """Orbax reports a damaged file through asyncio's and absl's loggers, once per task, and
    through unraisable exceptions of the reads it abandons, each printed with a traceback; the
    caller gets one CheckpointError instead."""
    loggers = [logging.getLogger(n) for n in ("asyncio", "absl")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    _drop_orbax_leftovers()
    try:
        yield
    finally:
        gc.collect()  # the abandoned coroutines are collected while absl is still quiet
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def _leaves(state) -> tuple[list, list[str]]:
    with_paths = jax.tree_util.tree_leaves_with_path(state)
    return [x for _, x in with_paths], [jax.tree_util.keystr(p) for p, _ in with_paths]


def _crc32(leaf) -> int:
    host = np.ascontiguousarray(jax.device_get(leaf))
    return zlib.crc32(host.reshape(-1).view(np.uint8).data)


def all_steps(directory) -> list[int]:
    """Steps of the complete checkpoints in `directory`, ascending ([] if none)."""
    if not pathlib.Path(directory).is_dir():
        return []
    with _manager(directory) as m:
        return sorted(m.all_steps())


def latest_step(directory) -> int | None:
    return max(all_steps(directory), default=None)


def save(directory, step: int, state, metadata: dict, keep: int = 2) -> pathlib.Path:
    """Write `state` (a pytree of jax/numpy arrays) and `metadata` (JSON) as `<directory>/<step>`.

    Checkpoints of this step or later ones are replaced (a resumed run overwrites the future it
    abandoned); afterwards the newest `keep` remain. Returns the checkpoint's path.
    """
    checks.require(checks.is_int(keep) and keep >= 1, "keep", keep, "integers >= 1")
    leaves, paths = _leaves(state)
    manifest = []
    for leaf, where in zip(leaves, paths):
        if not isinstance(leaf, (jax.Array, np.ndarray)) or leaf.size == 0 or (
                jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)):
            raise ValueError(f"invalid state leaf at {where}: {type(leaf).__name__} of size "
                             f"{getattr(leaf, 'size', '?')} and dtype {getattr(leaf, 'dtype', '?')}; "
                             "accepted values are non-empty jax or numpy arrays (a typed PRNG key "
                             "is stored as jax.random.key_data(key))")
        manifest.append([where, list(leaf.shape), str(leaf.dtype), _crc32(leaf)])
    meta = {"format_version": FORMAT_VERSION, "leaves": manifest, "metadata": metadata}
    try:  # before any older checkpoint is touched: orbax would fail in its writer thread
        json.dumps(meta)
    except (TypeError, ValueError) as e:
        raise ValueError(f"invalid checkpoint metadata: accepted values are JSON-serialisable "
                         f"dicts ({type(e).__name__}: {e})") from None
    directory = pathlib.Path(directory).absolute()
    shutil.rmtree(directory / _TRASH, ignore_errors=True)  # a removal that a kill interrupted
    with _manager(directory, keep) as m:
        for s in m.all_steps():
            if s >= step:
                m.delete(s)
        m.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                             meta=ocp.args.JsonSave(meta)), force=True)
        m.wait_until_finished()
    shutil.rmtree(directory / _TRASH, ignore_errors=True)
    return directory / str(step)


def _abstract(template):
    def one(x):
        sharding = getattr(x, "sharding", None) or jax.sharding.SingleDeviceSharding(
            jax.devices()[0])
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
    return jax.tree.map(one, template)


def _why(e: Exception) -> str:
    """An orbax failure in a few words: its type, and its message's first line when it has one
    (orbax raises bare `Exception`s, whose type alone says nothing)."""
    line = next((ln.strip() for ln in str(e).splitlines() if ln.strip()), "")
    line = line.split(" See full TensorStore details")[0]  # a bound method's repr follows
    if len(line) > 200:
        line = line[:200] + " ..."
    return f"{type(e).__name__}: {line}" if line else type(e).__name__


def _restore_step(m: ocp.CheckpointManager, path: pathlib.Path, step: int, template):
    # Each failure is raised outside its `except` so that orbax's exception, and through its
    # traceback the coroutines it left behind, are freed here, inside `_quiet`.
    failure = None
    try:
        meta = m.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
    except Exception as e:  # orbax raises many types for damaged files
        failure = f"{path} is damaged: its metadata does not read ({_why(e)})"
    if failure:
        raise CheckpointError(failure)
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format "
                              f"{meta.get('format_version') if isinstance(meta, dict) else '?'}; "
                              f"this code reads format {FORMAT_VERSION}")
    saved = meta["leaves"]
    if callable(template):  # it may refuse the metadata: a CheckpointRefused naming no path
        try:
            template = template(meta["metadata"])
        except CheckpointRefused as e:
            failure = f"{path}: {e}"
        if failure:
            raise CheckpointRefused(failure)
    leaves, paths = _leaves(template)
    if [s[0] for s in saved] != paths:
        missing = [s[0] for s in saved if s[0] not in paths][:5]
        extra = [p for p in paths if p not in {s[0] for s in saved}][:5]
        raise CheckpointError(f"{path} does not match the template's structure ({len(saved)} "
                              f"saved leaves, {len(paths)} in the template; only saved: "
                              f"{missing}; only in the template: {extra})")
    for (where, shape, dtype, _), leaf in zip(saved, leaves):
        if tuple(shape) != tuple(leaf.shape) or dtype != str(leaf.dtype):
            raise CheckpointError(f"{path}: leaf {where} was saved with shape {tuple(shape)} "
                                  f"dtype {dtype} but the template has shape {tuple(leaf.shape)} "
                                  f"dtype {leaf.dtype}")
    try:
        state = m.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(_abstract(template)))).state
    except Exception as e:
        failure = (f"{path} is damaged or truncated: orbax could not read its state "
                   f"({_why(e)})")
    if failure:
        raise CheckpointError(failure)
    for (where, _, _, crc), leaf in zip(saved, _leaves(state)[0]):
        if _crc32(leaf) != crc:
            raise CheckpointError(f"{path} is damaged: leaf {where} does not match its checksum")
    return state, meta["metadata"]


def restore(directory, template, step: int | None = None) -> tuple[Any, dict]:
    """Load `<directory>/<step>` (the newest if None) into the structure of `template`, a pytree
    whose leaves (arrays or `jax.ShapeDtypeStruct`s) fix shapes, dtypes and placement, or a
    function of the checkpoint's metadata returning one (for shapes that vary between a run's
    checkpoints). Returns (state, metadata), bitwise what `save` wrote, or raises
    `CheckpointError`."""
    directory = pathlib.Path(directory).absolute()
    steps = all_steps(directory)
    if not steps:
        raise CheckpointError(f"no checkpoint in {directory}")
    step = steps[-1] if step is None else step
    if step not in steps:
        raise CheckpointError(f"no checkpoint {directory / str(step)}; checkpoints in "
                              f"{directory}: {steps}")
    with _quiet(), _manager(directory) as m:
        return _restore_step(m, directory / str(step), step, template)


def restore_newest(directory, template) -> Restored:
    """The newest checkpoint in `directory` that restores and verifies, newer damaged ones
    skipped (each with the reason). Raises `CheckpointError` when none does, and at once a
    `CheckpointRefused`."""
    skipped: list[tuple[int, str]] = []
    for step in reversed(all_steps(directory)):
        try:
            return Restored(*restore(directory, template, step), step, skipped)
        except CheckpointRefused:
            raise
        except CheckpointError as e:
            skipped.append((step, str(e)))
    why = " restores: " + "; ".join(reason for _, reason in skipped) if skipped else ""
    raise CheckpointError(f"no checkpoint in {pathlib.Path(directory).absolute()}{why}")
