"""gpt: causal pre-LN transformer with a chunked KV cache.

References: a plain numpy minGPT forward (`helpers.numpy_gpt`, from the block's definition),
the uncached forward for the cache (which the numpy reference checks first), and exact
causality.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qttdm_jax import gpt
from helpers import numpy_gpt, random_params


def make(spec, seed=0):
    return random_params(gpt.init, spec, seed, scale=0.3)


# Tests call the jitted functions: one compilation instead of many eager op dispatches.
apply = jax.jit(gpt.apply, static_argnums=0, static_argnames="train")


SPEC = gpt.GPTSpec(n_layer=2, n_head=2, d_model=16, max_len=12)
RNG = np.random.default_rng(0)


def randn(*shape):
    # numpy inputs: no eager JAX op (each would be compiled separately) in these tests
    return RNG.standard_normal(shape).astype(np.float32)


@pytest.mark.parametrize("input_ln", [False, True])
def test_forward_matches_numpy_reference(input_ln):
    spec = gpt.GPTSpec(2, 2, 16, 12, input_ln=input_ln)
    params = make(spec)
    x = randn(2, 9, 16)
    y, cache = apply(spec, params, x)
    assert cache is None and y.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(y), numpy_gpt(spec, params, x), atol=2e-5)


@pytest.mark.parametrize("variant", [{}, {"attention": "xla"}])
def test_causality(variant):
    spec = gpt.GPTSpec(2, 2, 16, 12, **variant)
    params = make(spec)
    x = randn(3, 10, 16)
    x2 = x.copy()
    for b, j in enumerate((1, 4, 9)):  # sequence b changes from token j on
        x2[b, j:] += randn(10 - j, 16)
    y, y2 = (np.asarray(apply(spec, params, v)[0]) for v in (x, x2))
    for b, j in enumerate((1, 4, 9)):
        np.testing.assert_allclose(y2[b, :j], y[b, :j], atol=1e-6)
        assert np.abs(y2[b, j:] - y[b, j:]).min() > 0  # later tokens do change


@pytest.mark.parametrize("variant", [{}, {"attention": "xla"}])
@pytest.mark.parametrize("rows", [slice(2, None, 3), slice(-1, None), slice(0, 1),
                                  slice(None, None, -1)])
def test_rows_are_the_full_outputs_at_those_rows(variant, rows):
    """`rows` (the last layer computing only the outputs read) gives the full forward's outputs
    at those rows: without a cache, after a cached prefix, and in training with dropout (the
    same random bits at each kept element)."""
    spec = gpt.GPTSpec(2, 2, 16, 12, **variant)
    params = make(spec)
    x = randn(2, 9, 16)
    full = np.asarray(apply(spec, params, x)[0])
    # a slice is no static argument (unhashable before Python 3.12): closed over
    at_rows = jax.jit(lambda p, x: gpt.apply(spec, p, x, rows=rows)[0])
    np.testing.assert_allclose(np.asarray(at_rows(params, x)), full[:, rows], atol=1e-5)
    cache = gpt.apply(spec, params, x[:, :3], cache=gpt.init_cache(spec, 2))[1]
    y_full, c_full = gpt.apply(spec, params, x[:, 3:], cache=cache)
    # the filled length static (a Python int) and traced (after a jit boundary: masked slots)
    for length in (cache.length, jnp.asarray(cache.length)):
        y_rows, c_rows = jax.jit(lambda p, x, c: gpt.apply(spec, p, x, cache=c, rows=rows))(
            params, x[:, 3:], cache._replace(length=length))
        np.testing.assert_allclose(np.asarray(y_rows), np.asarray(y_full)[:, rows], atol=1e-5)
        for got, want in ((c_rows.k, c_full.k), (c_rows.v, c_full.v)):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)
    if variant:
        return
    drop = gpt.GPTSpec(2, 2, 16, 12, embd_pdrop=0.2, attn_pdrop=0.3, resid_pdrop=0.2)
    key = jax.random.key(3)
    full = np.asarray(apply(drop, params, x, key=key, train=True)[0])
    assert np.abs(full - np.asarray(apply(drop, params, x)[0])).max() > 1e-3  # dropout acts
    got = jax.jit(lambda p, x, k: gpt.apply(drop, p, x, key=k, train=True, rows=rows)[0])(
        params, x, key)
    np.testing.assert_allclose(np.asarray(got), full[:, rows], atol=1e-5)


def test_rows_that_are_no_slice_or_select_nothing_are_refused():
    params = make(SPEC)
    for bad in (-1, [0, 2], slice(5, 2)):
        with pytest.raises(ValueError, match="invalid rows=.*slices selecting at least one"):
            gpt.apply(SPEC, params, np.zeros((1, 4, 16), np.float32), rows=bad)


@pytest.mark.parametrize("variant", [{}, {"attention": "xla", "input_ln": True}])
def test_chunked_cache_equals_full_recompute(variant):
    spec = gpt.GPTSpec(2, 4, 32, 16, **variant)
    params = make(spec, 3)
    x = randn(3, 12, 32)
    full = np.asarray(apply(spec, params, x)[0])
    # chunks across jit calls: the length is an array (dynamic offsets, masked prefix)
    step = jax.jit(lambda p, x, c: gpt.apply(spec, p, x, cache=c))
    cache = gpt.init_cache(spec, 3, 14)  # more slots than tokens: unfilled slots are masked
    outs, t = [], 0
    for n in (1, 5, 1, 5):  # two chunk shapes: two compilations
        y, cache = step(params, x[:, t:t + n], cache)
        outs.append(y)
        t += n
    assert int(cache.length) == 12
    np.testing.assert_allclose(np.concatenate(outs, 1), full, atol=1e-5)
    dynamic_cache = cache

    # the same chunks inside ONE trace: the length stays a Python int (static offsets)
    @jax.jit
    def chunked(p, x):
        cache, outs, t = gpt.init_cache(spec, 3, 14), [], 0
        for n in (5, 3, 1, 3):
            y, cache = gpt.apply(spec, p, x[:, t:t + n], cache=cache)
            assert isinstance(cache.length, int)
            outs.append(y)
            t += n
        return jnp.concatenate(outs, 1), cache

    y, cache = chunked(params, x)
    np.testing.assert_allclose(np.asarray(y), full, atol=1e-5)
    # both paths leave the same keys/values in the cache (slots 12, 13 still empty)
    for a, b in ((cache.k, dynamic_cache.k), (cache.v, dynamic_cache.v)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
        assert not np.any(np.asarray(a)[:, :, 12:])


def test_cache_validation():
    params = make(SPEC)
    cache = gpt.init_cache(SPEC, 2, 6)
    assert cache.k.shape == (2, 2, 6, 2, 8) and cache.length == 0
    with pytest.raises(ValueError, match="cache overflow"):
        gpt.apply(SPEC, params, np.zeros((2, 4, 16)), cache=cache._replace(length=3))
    _, cache = apply(SPEC, params, np.zeros((2, 4, 16)), cache=cache)
    with pytest.raises(ValueError, match="cache overflow"):
        gpt.apply(SPEC, params, np.zeros((2, 3, 16)), cache=cache)
    with pytest.raises(ValueError, match="max_len"):
        gpt.init_cache(SPEC, 2, 13)
    with pytest.raises(ValueError, match="cache batch"):
        gpt.apply(SPEC, params, np.zeros((3, 1, 16)), cache=cache)
    with pytest.raises(ValueError, match="d_model"):
        gpt.apply(SPEC, params, np.zeros((2, 3, 8)))


def test_dropout_needs_key_and_is_random_only_in_training():
    spec = gpt.GPTSpec(1, 2, 16, 12, 0.1, 0.1, 0.1)
    params = make(spec)
    x = randn(2, 7, 16)
    with pytest.raises(ValueError, match="key"):
        apply(spec, params, x, train=True)
    det = apply(spec, params, x)[0]
    a = apply(spec, params, x, key=jax.random.key(0), train=True)[0]
    b = apply(spec, params, x, key=jax.random.key(1), train=True)[0]
    a2 = apply(spec, params, x, key=jax.random.key(0), train=True)[0]
    assert not np.allclose(a, det) and not np.allclose(a, b)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(a2))


def test_dropout_drops_at_its_rate_and_rescales_the_rest():
    rate = 0.1
    cut = round(rate * 65536)  # 6554: bits below it drop their element
    x = jnp.full((6,), 3.0, jnp.float32)
    bits = jnp.array([0, cut - 1, cut, cut + 1, 40000, 65535], jnp.uint16)
    np.testing.assert_allclose(np.asarray(gpt.dropout_bits(x, rate, bits)),
                               [0.0, 0.0] + [3.0 / 0.9] * 4, rtol=1e-7)
    n = 200_000
    bits = jax.random.bits(jax.random.key(3), (n,), jnp.uint16)
    y = np.asarray(gpt.dropout_bits(jnp.ones((n,)), rate, bits))
    dropped = np.mean(y == 0.0)
    assert abs(dropped - rate) < 4 * np.sqrt(rate * (1 - rate) / n)  # binomial, 4 std
    np.testing.assert_allclose(y[y != 0.0], 1.0 / (1.0 - rate), rtol=1e-7)
    assert abs(y.mean() - 1.0) < 0.01  # inverted dropout keeps the expectation
    np.testing.assert_array_equal(np.asarray(gpt.dropout_bits(x, 0.0, bits[:6])), np.asarray(x))


def test_bfloat16_compute_is_close_to_float32():
    spec32 = gpt.GPTSpec(2, 2, 32, 12)
    spec16 = gpt.GPTSpec(2, 2, 32, 12, dtype="bfloat16")
    params = random_params(gpt.init, spec32, 1, 0.05)
    x = randn(2, 8, 32)
    y32 = apply(spec32, params, x)[0]
    y16, _ = apply(spec16, params, x)
    assert y16.dtype == jnp.float32 and jax.tree.leaves(params)[0].dtype == jnp.float32
    err = np.abs(np.asarray(y16 - y32)).max()
    assert 0 < err < 0.1
    assert gpt.init_cache(spec16, 2).k.dtype == jnp.bfloat16  # the cache stores compute dtype


def test_init_values():
    spec = gpt.GPTSpec(3, 2, 64, 20, input_ln=True)
    p = jax.jit(gpt.init, static_argnums=0)(spec, jax.random.key(0))
    b = p["blocks"]
    assert b["qkv"]["w"].shape == (3, 64, 192) and b["fc"]["w"].shape == (3, 64, 256)
    for w in (p["pos"], b["qkv"]["w"], b["proj"]["w"], b["fc"]["w"], b["out"]["w"]):
        assert abs(float(np.std(np.asarray(w))) - 0.02) < 0.002
    for bias in (b["qkv"]["b"], b["proj"]["b"], b["fc"]["b"], b["out"]["b"]):
        assert not np.any(np.asarray(bias))
    for ln in (b["ln1"], b["ln2"], p["ln_f"], p["ln_in"]):
        assert np.all(np.asarray(ln["scale"]) == 1) and not np.any(np.asarray(ln["bias"]))
    # hand count: pos 20*64, per layer 2 LN (2*2*64) + qkv 64*192+192 + proj 64*64+64
    # + fc 64*256+256 + out 256*64+64, final LN and input LN 2*64 each
    per_layer = 4 * 64 + (64 * 192 + 192) + (64 * 64 + 64) + (64 * 256 + 256) + (256 * 64 + 64)
    expected = 20 * 64 + 3 * per_layer + 2 * 128
    assert sum(x.size for x in jax.tree.leaves(p)) == expected
