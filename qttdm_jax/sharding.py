"""Seeds spread over devices: a one-axis mesh over the leading seed axis of the run state.

Seeds are independent, so sharding the seed axis needs no communication: each device runs its
own seeds' whole program. On several hosts, `jax.distributed.initialize()` (called by the
command line with --distributed) makes `jax.devices()` global and the same mesh spans them.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

SEED_AXIS = "seed"


def seed_mesh(num_seeds: int, shardable: bool = True) -> Mesh:
    """A mesh over as many devices as evenly divide `num_seeds` (all of them when they do), or
    over one device when the program must not be split (`envs.core.BaseEnv.shardable`)."""
    devices = jax.devices()
    used = math.gcd(num_seeds, len(devices)) if shardable else 1
    return Mesh(np.asarray(devices[:used]), (SEED_AXIS,))


def shard_seeds(tree: Any, mesh: Mesh) -> Any:
    """Place every leaf's leading (seed) axis across the mesh; other axes stay whole."""
    sharding = NamedSharding(mesh, PartitionSpec(SEED_AXIS))
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    # Several hosts: every process holds the same full host value; each device takes its slice.
    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree.map(put, tree)
