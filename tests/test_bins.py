"""bins: continuous [-1, 1] <-> K bins, against a numpy nearest-centre reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qttdm_jax.bins import from_bins, to_bins


@pytest.mark.parametrize("k", [2, 5, 256])
def test_round_trip_and_centres(k):
    b = np.arange(k)
    v = np.asarray(from_bins(b, k))
    np.testing.assert_allclose(v, -1 + 2 * b / (k - 1), atol=1e-7)
    assert v[0] == -1.0 and v[-1] == 1.0  # exact ends
    back = to_bins(v, k)
    assert back.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(back), b)


@pytest.mark.parametrize("k", [3, 8, 256])
def test_nearest_bin_matches_numpy_reference(k):
    x = np.random.default_rng(0).uniform(-1.3, 1.3, size=(50, 6)).astype(np.float32)
    centres = -1 + 2 * np.arange(k) / (k - 1)
    ref = np.abs(np.clip(x, -1, 1)[..., None] - centres).argmin(-1)
    np.testing.assert_array_equal(np.asarray(to_bins(x, k)), ref)
    # jit and vmap give the same
    np.testing.assert_array_equal(np.asarray(jax.jit(to_bins, static_argnums=1)(x, k)), ref)
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda r: to_bins(r, k))(x)), ref)


def test_jitted_mapping_and_clipping():
    for k in (2, 5, 256):
        f = jax.jit(lambda b, k=k: (from_bins(b, k), to_bins(from_bins(b, k), k)))
        x, back = f(jnp.arange(k))
        np.testing.assert_allclose(x, -1 + 2 * np.arange(k) / (k - 1), atol=1e-6)
        np.testing.assert_array_equal(back, np.arange(k))
    x = np.array([-3.0, -1.0, -0.01, 0.0, 0.49, 1.0, 7.0], np.float32)
    np.testing.assert_array_equal(jax.jit(to_bins, static_argnums=1)(x, 5), [0, 0, 2, 2, 3, 4, 4])


def test_edges_and_out_of_range():
    k = 11
    x = jnp.array([-1.0, 1.0, -1.0001, 1.0001, -7.0, 7.0, -jnp.inf, jnp.inf, 0.0, 0.1, 0.09])
    np.testing.assert_array_equal(np.asarray(to_bins(x, k)), [0, 10, 0, 10, 0, 10, 0, 10, 5, 6, 5])


def test_nan_eager_raises_and_traced_maps_to_middle():
    with pytest.raises(ValueError, match="x contains NaN"):
        to_bins(np.array([0.0, np.nan]), 256)
    with pytest.raises(ValueError, match="x contains NaN"):
        to_bins(jnp.array([[np.nan, 1.0]]), 9)
    traced = jax.jit(lambda x: to_bins(x, 256))(jnp.array([np.nan, -np.nan, 1.0]))
    np.testing.assert_array_equal(np.asarray(traced), [127, 127, 255])
    traced = jax.jit(lambda x: to_bins(x, 9))(jnp.array([np.nan]))
    np.testing.assert_array_equal(np.asarray(traced), [4])


def test_invalid_arguments():
    with pytest.raises(ValueError, match=r"\[0, 4\]"):
        from_bins(np.array([0, 5]), 5)
    with pytest.raises(ValueError, match=r"\[0, 4\]"):
        from_bins(np.array([-1]), 5)
    # traced out-of-range bins are clipped
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda b: from_bins(b, 5))(jnp.array([-3, 9]))),
                                  [-1.0, 1.0])


def test_halfway_values_round_to_the_even_bin():
    # K=5: bins at -1, -0.5, 0, 0.5, 1; these values lie exactly halfway (exact in float32),
    # and Python's round() (half to even) of (x + 1) * 2 gives the bins
    x = np.array([-0.75, -0.25, 0.25, 0.75], np.float32)
    assert [round((float(v) + 1) * 2) for v in x] == [0, 2, 2, 4]
    np.testing.assert_array_equal(np.asarray(to_bins(x, 5)), [0, 2, 2, 4])
