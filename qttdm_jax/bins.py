"""Continuous actions in [-1, 1] <-> K uniformly spaced bins per dimension (paper Sec. III-A).

Bin `b` stands for `-1 + 2 b / (K - 1)` (both ends included). `to_bins` clips values outside
[-1, 1] to the edge bins (the planner's Gaussian samples leave the box, and the environment clips
the same way); a NaN raises ValueError on an eager input and maps to the middle bin `(K - 1) // 2`
when traced, so a broken sample yields a harmless action. `from_bins` raises on bins outside
[0, K-1] when eager and clips them when traced.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _concrete(x) -> np.ndarray | None:
    """`x` as a numpy array when it is a concrete value, None when it is a tracer."""
    if isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x)


def to_bins(x, num_bins: int) -> jax.Array:
    """Nearest bin of each value. `x: [..., N]` float -> `int32 [..., N]` in [0, K-1].

    Halfway values round to the even bin (`jnp.round`). See the module docstring for values
    outside [-1, 1] and NaN.
    """
    k, xc = num_bins, _concrete(x)
    if xc is not None and np.issubdtype(xc.dtype, np.floating) and np.isnan(xc).any():
        raise ValueError(f"to_bins: x contains NaN at {int(np.isnan(xc).sum())} of {xc.size} "
                         "entries: accepted values are finite or +-inf numbers (clipped to [-1, 1])")
    x = jnp.asarray(x, jnp.float32)
    b = jnp.round((jnp.clip(x, -1.0, 1.0) + 1.0) * (0.5 * (k - 1)))
    b = jnp.where(jnp.isnan(x), (k - 1) // 2, b)
    return jnp.clip(b, 0, k - 1).astype(jnp.int32)


def from_bins(b, num_bins: int) -> jax.Array:
    """Value of each bin. `b: [..., N]` int -> `float32 [..., N]`, `-1 + 2 b / (K - 1)`."""
    k, bc = num_bins, _concrete(b)
    if bc is not None and bc.size and (bc.min() < 0 or bc.max() > k - 1):
        raise ValueError(f"from_bins: b has values in [{bc.min()}, {bc.max()}]: accepted values "
                         f"are integers in [0, {k - 1}]")
    b = jnp.clip(jnp.asarray(b), 0, k - 1).astype(jnp.float32)
    # (2b - (K-1)) / (K-1) is exact at both ends, unlike b * (2 / (K-1)) - 1.
    return (2.0 * b - (k - 1)) / (k - 1)
