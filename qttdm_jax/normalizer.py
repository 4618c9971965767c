"""Running per-dimension observation statistics, and the normalisation the models see.

Not in the paper (the authors feed raw observations): a small TDM fed raw DMC observations, whose
velocities span two orders of magnitude more than the joint angles, learns a next-state head that
dominates its trunk and a reward head stuck at the mean. The statistics cover every observation
collected, merged per batch with the parallel form of Welford's update (Chan, Golub and LeVeque
1979), which stays accurate in float32 where sums of squares would not.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

# A dimension that barely moved so far (a MetaWorld object not yet touched) would otherwise be
# blown up by a tiny std the first time it moves; the clip bounds what the models can be shown.
MIN_STD = 1e-2
CLIP = 10.0


@struct.dataclass
class ObsStats:
    """count [] float32; mean, m2 [M] float32 (m2: sum of squared deviations from the mean)."""

    count: jax.Array
    mean: jax.Array
    m2: jax.Array


def init(obs_size: int) -> ObsStats:
    """No observations yet: `normalize` is then the identity."""
    return ObsStats(count=jnp.zeros((), jnp.float32), mean=jnp.zeros((obs_size,), jnp.float32),
                    m2=jnp.zeros((obs_size,), jnp.float32))


def update(stats: ObsStats, obs: jax.Array) -> ObsStats:
    """Merge the observations `obs [..., M]` (every leading index one observation) into `stats`."""
    x = jnp.asarray(obs, jnp.float32).reshape(-1, stats.mean.shape[-1])
    n_b = jnp.asarray(x.shape[0], jnp.float32)
    mean_b = jnp.mean(x, axis=0)
    m2_b = jnp.sum(jnp.square(x - mean_b), axis=0)
    n = stats.count + n_b
    delta = mean_b - stats.mean
    mean = stats.mean + delta * (n_b / n)
    m2 = stats.m2 + m2_b + jnp.square(delta) * (stats.count * n_b / n)
    return ObsStats(count=n, mean=mean, m2=m2)


def std(stats: ObsStats) -> jax.Array:
    """Population std per dimension, at least MIN_STD; 1 before any observation."""
    var = stats.m2 / jnp.maximum(stats.count, 1.0)
    return jnp.where(stats.count > 0, jnp.maximum(jnp.sqrt(var), MIN_STD), 1.0)


def normalize(stats: ObsStats, obs: jax.Array) -> jax.Array:
    """`(obs - mean) / std`, clipped to [-CLIP, CLIP]; the identity before any observation."""
    z = (obs - stats.mean) / std(stats)
    return jnp.where(stats.count > 0, jnp.clip(z, -CLIP, CLIP), obs)
