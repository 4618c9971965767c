"""Seeds spread over devices: a one-axis mesh over the leading seed axis of the run state.

Seeds are independent, so sharding the seed axis needs no communication: each device runs its
own seeds' whole program. One process: several hosts run one command each, on their own seeds.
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
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec(SEED_AXIS)))
