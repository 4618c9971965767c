"""dm_control's soft indicator `tolerance` (dm_control/utils/rewards.py) for jnp arrays.

The shape parameters (`bounds`, `margin`, `sigmoid`, `value_at_margin`) are Python numbers fixed
when the task is built, so they are checked eagerly with dm_control's rules and never traced;
only `x` is an array. Results are float32 under JAX's default precision.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

# The shapes the three tasks use (dm_control has six more).
SIGMOIDS = ("gaussian", "linear")
# dm_control's default output at `margin` distance from the bounds.
DEFAULT_VALUE_AT_MARGIN = 0.1


def sigmoids(x: jax.Array, value_at_1: float, sigmoid: str) -> jax.Array:
    """1 at `x == 0`, `value_at_1` at `|x| == 1`, decreasing in `|x|` (float32 `x`, shape kept)."""
    if sigmoid not in SIGMOIDS:
        raise ValueError(f"invalid sigmoid={sigmoid!r}: accepted values are {', '.join(SIGMOIDS)}")
    # linear reaches exactly 0 at a finite distance, so 0 is a meaningful value there
    zero_ok = sigmoid == "linear"
    if not (0 <= value_at_1 < 1 and (zero_ok or value_at_1 > 0)):
        raise ValueError(f"invalid value_at_margin={value_at_1!r} for sigmoid {sigmoid!r}: "
                         f"accepted values are {'0 <=' if zero_ok else '0 <'} value_at_margin < 1")
    if sigmoid == "gaussian":
        scale = math.sqrt(-2.0 * math.log(value_at_1))
        return jnp.exp(-0.5 * (x * scale) ** 2)
    scaled = x * (1.0 - value_at_1)
    # Like dm_control, the value is 1 - scaled (not 1 - |scaled|): x is a distance >= 0.
    return jnp.where(jnp.abs(scaled) < 1, 1.0 - scaled, 0.0)


def tolerance(x: jax.Array, bounds: tuple[float, float] = (0.0, 0.0), margin: float = 0.0,
              sigmoid: str = "gaussian",
              value_at_margin: float = DEFAULT_VALUE_AT_MARGIN) -> jax.Array:
    """1 where `lower <= x <= upper`; outside, `sigmoid` of the distance to the nearest bound.

    x: any shape. The distance is measured in units of `margin`, so the value is
    `value_at_margin` at `margin` away from the interval; with `margin == 0` it is 0 outside
    (and `value_at_margin` is ignored, as in dm_control). Bounds may be infinite.
    """
    lower, upper = bounds
    if lower > upper:
        raise ValueError(f"invalid bounds={bounds!r}: accepted values have lower <= upper")
    if margin < 0:
        raise ValueError(f"invalid margin={margin!r}: accepted values are margin >= 0")
    x = jnp.asarray(x, jnp.float32)
    in_bounds = (lower <= x) & (x <= upper)
    if margin == 0:
        return jnp.where(in_bounds, 1.0, 0.0).astype(jnp.float32)
    d = jnp.where(x < lower, lower - x, x - upper) / margin
    return jnp.where(in_bounds, 1.0, sigmoids(d, value_at_margin, sigmoid)).astype(jnp.float32)
