"""Atomic, versioned save/restore of the whole run state (the only module that writes files).

A checkpoint of step `s` is the directory `<directory>/<s>` holding
  state/                 the array leaves, written by orbax (`StandardCheckpointHandler`)
  qttdm_checkpoint.json  the manifest: format name and version, step, every leaf's path, kind,
                         shape, dtype and CRC-32, and the caller's JSON metadata
The state is any pytree of jax/numpy arrays and Python scalars (parameters, optax states, EMA
target, replay buffer, env states such as mjx.Data, raw uint32 PRNG keys and typed keys from
`jax.random.key`), with or without a leading seed axis.

Atomicity: everything is written into a hidden temporary directory `.tmp-<s>-<id>` beside the
checkpoints, every file is fsync'ed, and only then is the directory renamed to `<s>` (one
`rename`, atomic on a local POSIX file system); old checkpoints are renamed to `.trash-...` before
being deleted. So a crash or SIGKILL at any moment leaves either a complete `<s>` or a hidden
directory that `latest_step`/`restore` never look at (the next `save` deletes it). Orbax's own
atomic finalisation (its `*.orbax-checkpoint-tmp` rename) happens inside the temporary directory
and is not relied on. One writer per directory; local file systems only (no GCS/S3, whose
"rename" is not atomic).

Integrity: orbax does not notice flipped bytes in its data files (checked with orbax 0.12.13: a
byte flipped in an OCDBT data file restored silently as wrong numbers), so every leaf's bytes
carry a CRC-32 that `restore` verifies; `restore` therefore returns the saved values bit for bit
or raises `CheckpointError`.

Arrays go through host memory on both sides (one device-to-host copy on save; on restore the
host array is put back with the template leaf's sharding, so GPU and sharded single-process states
restore where their template lives). Multi-process (multi-host) arrays are not supported.
Weak types are not stored: a weakly typed template leaf comes back strongly typed (same dtype
and bits).
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import uuid
import zlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

__all__ = ["CheckpointError", "FORMAT_VERSION", "save", "restore", "latest_step", "all_steps"]

FORMAT_NAME = "qttdm-jax checkpoint"
FORMAT_VERSION = 1
MANIFEST = "qttdm_checkpoint.json"
STATE_DIR = "state"
_TMP_PREFIX = ".tmp-"
_TRASH_PREFIX = ".trash-"


class CheckpointError(ValueError):
    """A checkpoint is missing, incomplete, corrupt, of another format version, or does not fit
    the template; the message names the path and what is wrong."""


# ----------------------------------------------------------------------------- leaves

def _is_typed_key(x) -> bool:
    dtype = getattr(x, "dtype", None)
    return dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def _kind(leaf, where: str) -> str:
    if isinstance(leaf, jax.ShapeDtypeStruct):
        return "key" if _is_typed_key(leaf) else "jax"
    if isinstance(leaf, jax.Array):
        return "key" if _is_typed_key(leaf) else "jax"
    if isinstance(leaf, (np.ndarray, np.generic)):
        return "numpy"
    if isinstance(leaf, (bool, int, float)):
        return "python"
    raise ValueError(f"invalid state leaf at {where}: {type(leaf).__name__}; accepted values "
                     "are jax arrays (typed PRNG keys included), numpy arrays and Python "
                     "bool/int/float")


def _leaf_spec(leaf, kind: str) -> dict:
    """Logical shape/dtype of a leaf (a typed key is described by its key array, not its data)."""
    if kind == "python":
        arr = np.asarray(leaf)
        return {"shape": list(arr.shape), "dtype": str(arr.dtype)}
    return {"shape": list(leaf.shape), "dtype": str(leaf.dtype)}


def _to_host(leaf, kind: str) -> np.ndarray:
    if kind == "key":
        leaf = jax.random.key_data(leaf)
    host = np.asarray(leaf)
    # not np.ascontiguousarray: it turns 0-d arrays into shape (1,)
    return host if host.flags.c_contiguous else host.copy(order="C")


def _crc32(arr: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(arr).reshape(-1).view(np.uint8).data)


def _flatten(state) -> tuple[list, list[str], Any]:
    paths_leaves, treedef = jax.tree_util.tree_flatten_with_path(state)
    paths = [jax.tree_util.keystr(p) for p, _ in paths_leaves]
    return [leaf for _, leaf in paths_leaves], paths, treedef


# ----------------------------------------------------------------------------- file system

def _fsync_tree(root: pathlib.Path) -> None:
    """fsync every file and directory below root, so the rename publishes durable data."""
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        _fsync_dir(pathlib.Path(dirpath))


def _fsync_dir(path: pathlib.Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove(path: pathlib.Path, directory: pathlib.Path) -> None:
    """Delete a checkpoint so that no crash leaves a half-deleted one that looks valid."""
    trash = directory / f"{_TRASH_PREFIX}{path.name}-{uuid.uuid4().hex}"
    os.rename(path, trash)
    shutil.rmtree(trash, ignore_errors=True)


def _is_step_name(name: str) -> bool:
    return name.isdigit() and str(int(name)) == name


def all_steps(directory) -> list[int]:
    """Steps of the complete checkpoints in `directory`, ascending ([] if none or no directory).

    Complete means `<directory>/<step>/qttdm_checkpoint.json` exists; hidden temporary and trash
    directories and anything else are ignored.
    """
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        return []
    steps = [int(p.name) for p in directory.iterdir()
             if _is_step_name(p.name) and (p / MANIFEST).is_file()]
    return sorted(steps)


def latest_step(directory) -> int | None:
    """The highest step with a complete checkpoint in `directory`, or None."""
    steps = all_steps(directory)
    return steps[-1] if steps else None


# ----------------------------------------------------------------------------- save

def save(directory, step: int, state, metadata: dict, keep: int = 2) -> pathlib.Path:
    """Write `state` (a pytree) and `metadata` (a JSON-able dict) as `<directory>/<step>`.

    Atomic (see the module docstring); an existing checkpoint of the same step is replaced.
    Afterwards only `keep` checkpoints remain: the one just written and the highest other steps.
    Returns the checkpoint's path.
    """
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise ValueError(f"invalid step={step!r}: accepted values are integers >= 0")
    step = int(step)
    if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
        raise ValueError(f"invalid keep={keep!r}: accepted values are integers >= 1")
    if not isinstance(metadata, dict):
        raise ValueError(f"invalid metadata of type {type(metadata).__name__}: accepted values "
                         "are JSON-serialisable dicts")
    try:
        json.dumps(metadata)
    except (TypeError, ValueError) as e:
        raise ValueError(f"invalid metadata: not JSON-serialisable ({e})") from e

    leaves, paths, treedef = _flatten(state)
    specs, arrays = [], {}
    for i, (leaf, where) in enumerate(zip(leaves, paths)):
        kind = _kind(leaf, where)
        if isinstance(leaf, jax.ShapeDtypeStruct):
            raise ValueError(f"invalid state leaf at {where}: an abstract ShapeDtypeStruct has "
                             "no values to save")
        host = _to_host(leaf, kind)
        spec = {"path": where, "kind": kind, **_leaf_spec(leaf, kind),
                "data_shape": list(host.shape), "data_dtype": str(host.dtype),
                "crc32": _crc32(host)}
        if kind == "key":
            spec["key_impl"] = str(jax.random.key_impl(leaf))
        if host.size:  # orbax refuses zero-size arrays; their shape alone restores them
            spec["name"] = f"leaf_{i:05d}"
            arrays[spec["name"]] = host
        specs.append(spec)
    manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "step": step,
                "treedef": str(treedef), "leaves": specs, "metadata": metadata}

    directory = pathlib.Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / f"{_TMP_PREFIX}{step}-{uuid.uuid4().hex}"
    tmp.mkdir()
    try:
        if arrays:
            with ocp.Checkpointer(ocp.StandardCheckpointHandler()) as ckptr:
                ckptr.save(tmp / STATE_DIR, args=ocp.args.StandardSave(arrays))
        with open(tmp / MANIFEST, "w") as f:
            json.dump(manifest, f)
        _fsync_tree(tmp)
        final = directory / str(step)
        if final.exists():
            _remove(final, directory)
        os.rename(tmp, final)
        _fsync_dir(directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise

    others = [s for s in all_steps(directory) if s != step]
    kept = set(others[max(0, len(others) - (keep - 1)):]) if keep > 1 else set()
    for s in others:
        if s not in kept:
            _remove(directory / str(s), directory)
    for p in directory.iterdir():  # leftovers of crashed saves/deletions (single writer)
        if p.name.startswith((_TMP_PREFIX, _TRASH_PREFIX)):
            shutil.rmtree(p, ignore_errors=True)
    return final


# ----------------------------------------------------------------------------- restore

def _read_manifest(path: pathlib.Path) -> dict:
    mpath = path / MANIFEST
    if not mpath.is_file():
        raise CheckpointError(f"{path} is not a complete checkpoint: {MANIFEST} is missing")
    try:
        manifest = json.loads(mpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{mpath} is corrupt: cannot parse it as JSON ({e})") from e
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        raise CheckpointError(f"{mpath} is not a {FORMAT_NAME} manifest")
    if manifest.get("version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format version {manifest.get('version')!r}; this code "
            f"reads version {FORMAT_VERSION}")
    if not isinstance(manifest.get("leaves"), list) or not isinstance(manifest.get("metadata"),
                                                                      dict):
        raise CheckpointError(f"{mpath} is corrupt: missing 'leaves' or 'metadata'")
    for spec in manifest["leaves"]:
        ok = isinstance(spec, dict) and all(
            isinstance(spec.get(k), t) for k, t in (
                ("path", str), ("kind", str), ("shape", list), ("dtype", str),
                ("data_shape", list), ("data_dtype", str), ("crc32", int)))
        if not ok:
            raise CheckpointError(f"{mpath} is corrupt: malformed leaf entry {spec!r:.200}")
    return manifest


def _check_template(path: pathlib.Path, manifest: dict, leaves: list, paths: list[str]) -> list:
    saved = manifest["leaves"]
    saved_paths = [s.get("path") for s in saved]
    if saved_paths != paths:
        missing = [p for p in saved_paths if p not in paths]
        extra = [p for p in paths if p not in saved_paths]
        detail = (f"leaves in the checkpoint but not the template: {missing[:5]}; in the template "
                  f"but not the checkpoint: {extra[:5]}") if missing or extra else \
            "same leaves in a different order"
        raise CheckpointError(f"{path} does not match the template's structure "
                              f"({len(saved)} saved leaves, {len(paths)} in the template; "
                              f"{detail})")
    kinds = []
    for spec, leaf, where in zip(saved, leaves, paths):
        kind = _kind(leaf, where)
        want = _leaf_spec(leaf, kind)
        is_key, was_key = kind == "key", spec.get("kind") == "key"
        if is_key != was_key:
            raise CheckpointError(f"{path}: leaf {where} was saved as "
                                  f"{'a typed PRNG key' if was_key else 'an array'} but the "
                                  f"template has {'a typed PRNG key' if is_key else 'an array'}")
        if spec.get("shape") != want["shape"] or spec.get("dtype") != want["dtype"]:
            raise CheckpointError(
                f"{path}: leaf {where} was saved with shape {tuple(spec.get('shape') or ())} "
                f"dtype {spec.get('dtype')} but the template has shape {tuple(want['shape'])} "
                f"dtype {want['dtype']}")
        if is_key and not isinstance(leaf, jax.ShapeDtypeStruct) and \
                str(jax.random.key_impl(leaf)) != spec.get("key_impl"):
            raise CheckpointError(f"{path}: leaf {where} is a {spec.get('key_impl')} key but the "
                                  f"template's is {jax.random.key_impl(leaf)}")
        kinds.append(kind)
    return kinds


def _rebuild(host: np.ndarray, template, kind: str, spec: dict):
    if kind == "python":
        return type(template)(host.item())
    if kind == "numpy":
        return host[()] if isinstance(template, np.generic) else host
    sharding = getattr(template, "sharding", None)
    data = jax.device_put(host, sharding) if sharding is not None else jax.device_put(host)
    if kind == "key":
        return jax.random.wrap_key_data(data, impl=spec["key_impl"])
    return data


def restore(directory, target_state, step: int | None = None) -> tuple[Any, dict]:
    """Load `<directory>/<step>` (the latest complete one if `step` is None) into the structure
    of `target_state`: a template pytree (e.g. a fresh init, or `jax.eval_shape` of it) whose
    leaves fix the expected shapes and dtypes and where jax leaves are placed (their sharding).

    Returns (state, metadata). The state is bitwise equal to what `save` wrote. Raises
    `CheckpointError` for a missing directory or checkpoint, an incomplete, corrupt or
    truncated checkpoint, another format version, or a template that does not fit.
    """
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"no checkpoint directory {directory}")
    available = all_steps(directory)
    if step is None:
        if not available:
            raise CheckpointError(f"no complete checkpoint in {directory}")
        step = available[-1]
    path = directory / str(step)
    if not path.is_dir():
        raise CheckpointError(f"no checkpoint {path}; complete checkpoints in {directory}: "
                              f"{available or 'none'}")
    manifest = _read_manifest(path)
    if manifest.get("step") != step:
        raise CheckpointError(f"{path} holds step {manifest.get('step')!r}, not {step} "
                              "(renamed or copied by hand?)")
    leaves, paths, treedef = _flatten(target_state)
    kinds = _check_template(path, manifest, leaves, paths)
    specs = manifest["leaves"]

    stored = {}
    try:
        for spec in specs:
            if "name" in spec:
                stored[spec["name"]] = np.empty(spec["data_shape"], np.dtype(spec["data_dtype"]))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path / MANIFEST} is corrupt: bad leaf shape/dtype ({e})") from e
    restored = {}
    if stored:
        try:
            with ocp.Checkpointer(ocp.StandardCheckpointHandler()) as ckptr:
                restored = ckptr.restore(path / STATE_DIR, args=ocp.args.StandardRestore(stored))
        except Exception as e:  # orbax/tensorstore raise many types for damaged files
            raise CheckpointError(f"{path} is corrupt or truncated: orbax could not read "
                                  f"{path / STATE_DIR} ({type(e).__name__}: {e})") from e

    out = []
    for spec, leaf, kind in zip(specs, leaves, kinds):
        if "name" in spec:
            host = np.asarray(restored.get(spec["name"]))
        else:
            host = np.zeros(spec["data_shape"], np.dtype(spec["data_dtype"]))
        if list(host.shape) != spec["data_shape"] or str(host.dtype) != spec["data_dtype"] \
                or _crc32(host) != spec["crc32"]:
            raise CheckpointError(f"{path} is corrupt: leaf {spec['path']} does not match its "
                                  "saved checksum/shape (damaged data file)")
        out.append(_rebuild(host, leaf, kind, spec))
    return jax.tree_util.tree_unflatten(treedef, out), manifest["metadata"]
