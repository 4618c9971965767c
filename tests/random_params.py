"""Random parameter trees for the model tests (numpy draws, nothing compiled)."""

import jax
import numpy as np


def random_params(init, spec, seed=0, scale=0.5):
    """Every leaf of `init(spec, key)` drawn N(0, scale^2): zero init would hide wiring."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda k: init(spec, k), jax.random.key(0))
    return jax.tree.map(lambda s: (scale * rng.standard_normal(s.shape)).astype(np.float32),
                        shapes)
