"""An ordered, vmappable host call: Python code with side effects called from jitted programs.

`host_op` calls a stateful host function (a CPU simulator) exactly once per traced call, in
program order, even when its result is unused (`pure_callback` promises none of that) and under
vmap (`io_callback(ordered=True)` cannot be vmapped); the callback gets numpy arrays and any vmaps
fold into ONE call over all lanes. `kind()` says whether a self-test fell back to `io_callback`.
Never call JAX inside a callback: it deadlocks.
"""

from __future__ import annotations

import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap
from jax.extend.core import Primitive
from jax.interpreters import mlir

from envs.core import positive_int

try:  # the public path if a later JAX promotes it; jax 0.10 has it only here
    from jax import io_callback  # type: ignore[attr-defined]
except ImportError:
    from jax.experimental import io_callback

__all__ = ["host_op", "kind"]


def _ordered_io_effect():
    # Read off a traced io_callback, so that the primitive is ordered exactly as io_callback is.
    spec = jax.ShapeDtypeStruct((), jnp.int32)
    jaxpr = jax.make_jaxpr(lambda: io_callback(lambda: np.zeros((), np.int32), spec,
                                               ordered=True))()
    (effect,) = jaxpr.effects
    return effect


_EFFECT = _ordered_io_effect()
_host_p = Primitive("ordered_host_call")


def _abstract_eval(aval, *, fn, out_shape, out_dtype):
    del fn
    return aval.update(shape=out_shape, dtype=out_dtype, weak_type=False), {_EFFECT}


def _impl(arg, *, fn, out_shape, out_dtype):
    # Outside jit there is nothing to order against: call the host directly.
    del out_shape, out_dtype
    return jnp.asarray(fn(np.asarray(arg)))


def _lowering(ctx, arg, *, fn, out_shape, out_dtype):
    # The function io_callback itself lowers to, with the token of io_callback's effect.
    del out_shape, out_dtype
    token = ctx.tokens_in.get(_EFFECT)
    results, token, _ = mlir.emit_python_callback(
        ctx, lambda flat: (fn(flat),), token, [arg], ctx.avals_in, ctx.avals_out,
        has_side_effect=True, returns_token=True)
    ctx.set_tokens_out(ctx.tokens_in.update_tokens(mlir.TokenSet({_EFFECT: token})))
    return results


_host_p.def_impl(_impl)
_host_p.def_effectful_abstract_eval(_abstract_eval)
mlir.register_lowering(_host_p, _lowering)


@functools.cache  # the self-test runs once, at first use
def _primitive_works() -> bool:
    seen = []

    def echo(x):
        seen.append(int(x[0, 0]))
        return x + 1

    def body(c, x):
        return c, _host_p.bind(x, fn=echo, out_shape=(1, 1), out_dtype=np.dtype(np.int32))

    try:
        # Run now even if called while some function is being traced.
        with jax.ensure_compile_time_eval():
            out = jax.jit(lambda xs: jax.lax.scan(body, 0, xs)[1])(
                jnp.arange(3, dtype=jnp.int32).reshape(3, 1, 1))
            return seen == [0, 1, 2] and np.asarray(out).ravel().tolist() == [1, 2, 3]
    except Exception:  # an API this JAX version changed: io_callback still works
        return False


def kind() -> str:
    """"primitive" (the ordered primitive above) or "io_callback" (the fallback)."""
    return "primitive" if _primitive_works() else "io_callback"


def _call(callback: Callable, spec: jax.ShapeDtypeStruct, arg: jax.Array) -> jax.Array:
    if _primitive_works():
        return _host_p.bind(arg, fn=callback, out_shape=spec.shape, out_dtype=np.dtype(spec.dtype))
    # io_callback hands its callback jax.Arrays: give it the numpy arrays of the contract.
    return io_callback(lambda flat: callback(np.asarray(flat)), spec, arg, ordered=True)


def _checked(callback: Callable, out_width: int, out_dtype: np.dtype) -> Callable:
    def run(flat):
        out = np.asarray(callback(flat))
        if out.shape != (flat.shape[0], out_width) or out.dtype != out_dtype:
            raise ValueError(f"host callback {getattr(callback, '__name__', callback)!r} "
                             f"returned {out.dtype}{list(out.shape)}: accepted is "
                             f"{out_dtype}[{flat.shape[0]}, {out_width}] (out_dtype and "
                             "[rows, out_width])")
        return out
    return run


def host_op(callback: Callable, in_width: int, out_width: int, out_dtype,
            skip: Callable | None = None) -> Callable:
    """A jittable, vmappable, ordered host call: `op(x [..., in_width]) -> [..., out_width]`.

    `callback(flat)` gets the numpy array `flat [B, in_width]` (B = the product of all leading
    and vmapped axes, 1 for an unbatched call) and returns numpy `[B, out_width]` of `out_dtype`.
    Inside one traced program every `op` call is one callback, made in program order and never
    dropped or duplicated, whatever the vmaps around it (nested vmaps collapse into one). With
    `skip(flat) -> (pred, out)` (traced), the callback is not made when the scalar `pred` is true
    and `out [B, out_width]` is returned instead.
    """
    in_width = positive_int("in_width", in_width)
    out_width = positive_int("out_width", out_width)
    try:
        dtype = np.dtype(out_dtype)
    except TypeError:
        raise ValueError(f"invalid out_dtype={out_dtype!r}: accepted values are numpy dtypes "
                         "such as int32 or float32") from None
    if jax.dtypes.canonicalize_dtype(dtype) != dtype:
        raise ValueError(f"invalid out_dtype={dtype}: JAX would turn it into "
                         f"{jax.dtypes.canonicalize_dtype(dtype)} (jax_enable_x64 is off); "
                         "accepted values are dtypes JAX keeps, such as int32 or float32")
    if skip is not None and not callable(skip):
        raise ValueError(f"invalid skip={skip!r}: accepted values are None or a function "
                         "flat -> (pred, out)")
    checked = _checked(callback, out_width, dtype)

    @custom_vmap
    def op(x):
        if x.ndim < 1 or x.shape[-1] != in_width:
            raise ValueError(f"host op input has shape {x.shape}: accepted shapes are "
                             f"[..., in_width={in_width}]")
        lead = x.shape[:-1]
        flat = x.reshape(math.prod(lead), in_width)
        spec = jax.ShapeDtypeStruct((flat.shape[0], out_width), dtype)
        call = functools.partial(_call, checked, spec, flat)
        if skip is None:
            out = call()
        else:
            pred, fallback = skip(flat)
            out = jax.lax.cond(pred, lambda: jnp.asarray(fallback, dtype), call)
        return out.reshape(lead + (out_width,))

    @op.def_vmap
    def _rule(axis_size, in_batched, x):
        if not in_batched[0]:
            x = jnp.broadcast_to(x, (axis_size,) + x.shape)
        return op(x), True

    return op
