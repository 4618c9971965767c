"""envs/host_call.py on plain numpy callbacks (no simulator): calls, order, batching, skip.

Reference: the same stateful callback object driven by a plain Python loop over the steps, fed
the rows the batched program should send (lanes flattened in C order). The callback's result
depends on how many calls came before, so a dropped, duplicated or reordered call changes the
outputs, not only the call log.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import host_call

W_IN, W_OUT = 3, 2


class Recorder:
    """Stateful callback: out = [sum(row) + 100 * call index, row[0] * 2], float32."""

    def __init__(self):
        self.calls: list[np.ndarray] = []

    def __call__(self, flat):
        assert isinstance(flat, np.ndarray) and flat.dtype == np.int32
        self.calls.append(flat.copy())
        k = len(self.calls) - 1
        return np.stack([flat.sum(1) + 100.0 * k, flat[:, 0] * 2.0], axis=1).astype(np.float32)


def reference(rows_per_step, skip=None):
    """Plain loop: rows_per_step [T, B, W_IN] -> (outputs [T, B, W_OUT], the callback's calls)."""
    rec = Recorder()
    outs = []
    for rows in rows_per_step:
        rows = np.asarray(rows, np.int32)
        if skip is not None and skip(rows):
            outs.append(np.zeros((len(rows), W_OUT), np.float32))
        else:
            outs.append(rec(rows))
    return np.stack(outs), rec.calls


def scan_op(op):
    """xs [T, W_IN] (one lane) -> op(x) stacked over T, through lax.scan."""
    return lambda xs: jax.lax.scan(lambda c, x: (c, op(x)), 0, xs)[1]


def data(*shape, seed=0):
    return np.random.default_rng(seed).integers(-50, 50, shape + (W_IN,)).astype(np.int32)


def test_this_jax_uses_the_primitive():
    assert host_call.kind() == "primitive"


def test_vmapped_scan_is_one_call_per_step_in_order():
    rec = Recorder()
    op = host_call.host_op(rec, W_IN, W_OUT, jnp.float32)
    xs = data(3, 5)  # 3 lanes x 5 steps
    out = np.asarray(jax.jit(jax.vmap(scan_op(op)))(xs))
    ref_out, ref_calls = reference(xs.transpose(1, 0, 2))
    assert len(rec.calls) == 5 and all(c.shape == (3, W_IN) for c in rec.calls)
    for got, want in zip(rec.calls, ref_calls):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(out, ref_out.transpose(1, 0, 2))


def test_nested_vmap_flattens_to_one_call():
    rec = Recorder()
    op = host_call.host_op(rec, W_IN, W_OUT, np.float32)
    xs = data(2, 3, 4)  # 2 seeds x 3 envs x 4 steps
    out = np.asarray(jax.jit(jax.vmap(jax.vmap(scan_op(op))))(xs))
    rows = xs.transpose(2, 0, 1, 3).reshape(4, 6, W_IN)  # per step, lanes in C order
    ref_out, ref_calls = reference(rows)
    assert [c.shape for c in rec.calls] == [(6, W_IN)] * 4
    for got, want in zip(rec.calls, ref_calls):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(out, ref_out.reshape(4, 2, 3, W_OUT).transpose(1, 2, 0, 3))

    # An unbatched call is one row; leading axes of the input itself are flattened too.
    rec.calls.clear()
    one = np.asarray(jax.jit(op)(xs[0, 0, 0]))
    assert [c.shape for c in rec.calls] == [(1, W_IN)] and one.shape == (W_OUT,)
    block = np.asarray(jax.jit(op)(xs[:, :, 0]))
    assert rec.calls[-1].shape == (6, W_IN) and block.shape == (2, 3, W_OUT)
    np.testing.assert_array_equal(rec.calls[-1], xs[:, :, 0].reshape(6, W_IN))
    # Outside jit the callback runs at once.
    eager = np.asarray(op(jnp.asarray(xs[0, 0, 0])))
    assert len(rec.calls) == 3
    np.testing.assert_array_equal(eager, [xs[0, 0, 0].sum() + 200.0, xs[0, 0, 0, 0] * 2.0])


def test_skip_predicate_suppresses_the_call():
    rec = Recorder()
    xs = data(3, 6)
    xs[:, [1, 4], 0] = 0  # at steps 1 and 4 every lane's first column is 0: skipped
    xs[1, 2, 0] = 0  # one lane only: not skipped

    def skip(flat):
        return jnp.all(flat[:, 0] == 0), jnp.zeros((flat.shape[0], W_OUT), jnp.float32)

    op = host_call.host_op(rec, W_IN, W_OUT, jnp.float32, skip=skip)
    out = np.asarray(jax.jit(jax.vmap(scan_op(op)))(xs))
    ref_out, ref_calls = reference(xs.transpose(1, 0, 2), skip=lambda r: np.all(r[:, 0] == 0))
    assert len(rec.calls) == len(ref_calls) == 4
    for got, want in zip(rec.calls, ref_calls):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(out, ref_out.transpose(1, 0, 2))


def test_unused_results_are_not_dropped_and_ops_keep_program_order():
    log = []

    def tagged(tag):
        def cb(flat):
            log.append((tag, int(flat[0, 0])))
            return np.zeros((flat.shape[0], 1), np.int32)
        return cb

    a = host_call.host_op(tagged("a"), 1, 1, jnp.int32)
    b = host_call.host_op(tagged("b"), 1, 1, jnp.int32)

    def body(c, x):
        a(x)  # result unused
        b(x + 100)  # result unused
        return c + x[0], None

    xs = jnp.arange(5, dtype=jnp.int32).reshape(5, 1)
    total = jax.jit(jax.vmap(lambda xs: jax.lax.scan(body, 0, xs)[0]))(jnp.stack([xs, xs]))
    assert np.asarray(total).tolist() == [10, 10]
    want = [(tag, t + off) for t in range(5) for tag, off in (("a", 0), ("b", 100))]
    assert log == want

    log.clear()
    jax.block_until_ready(jax.jit(lambda x: (a(x), x)[1])(jnp.ones((1,), jnp.int32)))
    assert log == [("a", 1)]


def test_io_callback_fallback_gives_the_same_calls(monkeypatch):
    xs = data(3, 5, seed=1)
    runs = {}
    for kind in ("primitive", "io_callback"):
        if kind == "io_callback":
            monkeypatch.setattr(host_call, "_primitive_works", lambda: False)
        assert host_call.kind() == kind
        rec = Recorder()
        op = host_call.host_op(rec, W_IN, W_OUT, jnp.float32)
        runs[kind] = (np.asarray(jax.jit(jax.vmap(scan_op(op)))(xs)), rec.calls)
    assert len(runs["io_callback"][1]) == 5
    np.testing.assert_array_equal(runs["primitive"][0], runs["io_callback"][0])
    for got, want in zip(runs["io_callback"][1], runs["primitive"][1]):
        np.testing.assert_array_equal(got, want)


def test_bad_arguments_are_value_errors():
    rec = Recorder()
    for kwargs, field in ((dict(in_width=0), "in_width"), (dict(out_width="2"), "out_width"),
                          (dict(in_width=True), "in_width"), (dict(out_dtype="nope"), "out_dtype"),
                          (dict(out_dtype=np.float64), "out_dtype"), (dict(skip=3), "skip")):
        args = {**dict(in_width=W_IN, out_width=W_OUT, out_dtype=np.float32), **kwargs}
        with pytest.raises(ValueError, match=f"invalid {field}="):
            host_call.host_op(rec, args["in_width"], args["out_width"], args["out_dtype"],
                              skip=args.get("skip"))
    op = host_call.host_op(rec, W_IN, W_OUT, np.float32)
    with pytest.raises(ValueError, match=r"shape \(2, 4\).*in_width=3"):
        jax.jit(op)(jnp.zeros((2, 4), jnp.int32))
    wrong = host_call.host_op(lambda flat: np.zeros((flat.shape[0], 3), np.float32), W_IN, W_OUT,
                              np.float32)
    with pytest.raises(Exception, match=r"returned float32\[2, 3\].*float32\[2, 2\]"):
        jax.block_until_ready(jax.jit(wrong)(jnp.zeros((2, W_IN), jnp.int32)))
