"""Running observation statistics against numpy over the concatenated data, and the
normalisation's hand-computed values, floor, clip and identity before any data."""

import jax
import jax.numpy as jnp
import numpy as np

from qttdm_jax import normalizer


def test_merged_batches_equal_numpy_over_all_data():
    rng = np.random.default_rng(0)
    # A large offset with small spread: sums of squares in float32 would lose the variance.
    batches = [1000.0 + rng.normal(0, 0.5, (n, 3)) * [1, 2, 3] for n in (1, 7, 200, 33)]
    stats = normalizer.init(3)
    update = jax.jit(normalizer.update)
    for b in batches:
        stats = update(stats, jnp.asarray(b, jnp.float32))
    ref = np.concatenate(batches)
    assert float(stats.count) == len(ref)
    np.testing.assert_allclose(stats.mean, ref.mean(0), rtol=1e-6)
    np.testing.assert_allclose(normalizer.std(stats), ref.std(0), rtol=2e-3)


def test_leading_axes_are_all_observations():
    x = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    stats = normalizer.update(normalizer.init(4), jnp.asarray(x))
    np.testing.assert_allclose(stats.mean, x.reshape(6, 4).mean(0))
    np.testing.assert_allclose(normalizer.std(stats), x.reshape(6, 4).std(0), rtol=1e-6)


def test_normalize_hand_computed_floor_and_clip():
    # dimension 0: values 1 and 3 (mean 2, std 1); dimension 1: constant 5 (std floored)
    stats = normalizer.update(normalizer.init(2), jnp.array([[1.0, 5.0], [3.0, 5.0]]))
    np.testing.assert_allclose(normalizer.std(stats), [1.0, normalizer.MIN_STD])
    z = normalizer.normalize(stats, jnp.array([[4.0, 5.0], [2.0, 5.05], [100.0, -5.0]]))
    np.testing.assert_allclose(z, [[2.0, 0.0], [0.0, 5.0], [normalizer.CLIP, -normalizer.CLIP]],
                               rtol=1e-5)


def test_identity_before_any_observation():
    x = jnp.array([[-30.0, 0.5, 12.0]])
    np.testing.assert_array_equal(normalizer.normalize(normalizer.init(3), x), x)
    np.testing.assert_array_equal(normalizer.std(normalizer.init(3)), 1.0)
