"""envs/dmc/rewards.py against dm_control.utils.rewards itself (float64 numpy reference)."""

import numpy as np
import pytest
from dm_control.utils import rewards as dm_rewards

from envs.dmc import rewards

# float32 against float64: the sigmoids are smooth, so a few float32 ulps of [0, 1] values.
ATOL = 2e-6


def _xs(seed: int) -> np.ndarray:
    """Values inside, at and beyond the bounds/margins used below, plus exact bound values."""
    rng = np.random.RandomState(seed)
    x = np.concatenate([rng.uniform(-6, 6, 400), rng.normal(0, 1, 200),
                        [-2.0, -1.0, 0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 1e6, -1e6]])
    return x.astype(np.float32)  # the reference sees the very same float32 inputs


CASES = [  # (bounds, margin, value_at_margin)
    ((0.0, 0.0), 1.0, 0.1),
    ((-1.0, 1.0), 0.5, 0.3),
    ((1.2, float("inf")), 0.6, 0.1),  # walker standing
    ((1.0, float("inf")), 0.5, 0.5),  # walker move
    ((float("-inf"), 0.5), 2.0, 0.8),
    ((10.0, float("inf")), 10.0, 0.0),  # cheetah (value 0: linear only)
    ((0.0, 0.06), 0.0, 0.1),  # reacher: margin 0, indicator
]


# value_at_margin 0 is valid only for the sigmoids that reach 0 (dm_control's rule).
PAIRS = [(s, c) for s in rewards.SIGMOIDS for c in range(len(CASES))
         if CASES[c][2] > 0 or s == "linear"]


@pytest.mark.parametrize("sigmoid, case", PAIRS)
def test_tolerance_matches_dm_control(sigmoid, case):
    bounds, margin, vam = CASES[case]
    x = _xs(case)
    ours = np.asarray(rewards.tolerance(x, bounds=bounds, margin=margin, sigmoid=sigmoid,
                                        value_at_margin=vam))
    ref = dm_rewards.tolerance(x.astype(np.float64), bounds=bounds, margin=margin,
                               sigmoid=sigmoid, value_at_margin=vam)
    assert ours.dtype == np.float32 and ours.shape == x.shape
    np.testing.assert_allclose(ours, ref, rtol=0, atol=ATOL)


@pytest.mark.parametrize("sigmoid", rewards.SIGMOIDS)
def test_value_at_margin_and_inside_bounds(sigmoid):
    vam = 0.25
    bounds, margin = (-0.5, 2.0), 0.7
    x = np.array([-0.5, 0.0, 2.0, 2.0 + margin, -0.5 - margin], np.float32)
    out = np.asarray(rewards.tolerance(x, bounds, margin, sigmoid, vam))
    np.testing.assert_allclose(out[:3], 1.0)  # inclusive bounds
    np.testing.assert_allclose(out[3:], vam, atol=1e-6)  # exactly one margin away


def test_margin_zero_is_an_indicator_and_ignores_value_at_margin():
    x = np.array([-0.1, 0.0, 0.03, 0.06, 0.0600001, 1.0], np.float32)
    out = np.asarray(rewards.tolerance(x, (0.0, 0.06), margin=0.0, value_at_margin=5.0))
    ref = dm_rewards.tolerance(x.astype(np.float64), (0.0, 0.06), margin=0.0, value_at_margin=5.0)
    np.testing.assert_array_equal(out, ref)
    np.testing.assert_array_equal(out, [0, 1, 1, 1, 0, 0])


def test_scalar_input_and_jit():
    import jax

    f = jax.jit(lambda v: rewards.tolerance(v, (1.0, float("inf")), 0.5, "linear", 0.5))
    for v in (0.2, 0.75, 1.0, 3.0):
        assert float(f(np.float32(v))) == pytest.approx(
            dm_rewards.tolerance(v, (1.0, float("inf")), 0.5, "linear", 0.5), abs=1e-6)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(bounds=(1.0, 0.0)), ["bounds", "lower <= upper"]),
        (dict(margin=-1.0), ["margin", ">= 0"]),
        (dict(margin=1.0, sigmoid="nope"), ["sigmoid", "gaussian", "linear"]),
        (dict(margin=1.0, sigmoid="gaussian", value_at_margin=0.0), ["value_at_margin", "0 <"]),
        (dict(margin=1.0, sigmoid="linear", value_at_margin=1.0), ["value_at_margin", "< 1"]),
    ],
)
def test_invalid_parameters_raise(kwargs, words):
    with pytest.raises(ValueError) as err:
        rewards.tolerance(np.zeros(3, np.float32), **kwargs)
    for w in words:
        assert w in str(err.value)
    # dm_control rejects the same parameters.
    with pytest.raises(ValueError):
        dm_rewards.tolerance(np.zeros(3), **kwargs)
