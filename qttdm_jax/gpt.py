"""A causal pre-LayerNorm GPT (minGPT's block, as in the paper's TDM and QT) with a chunked
key/value cache, as pure functions of token embeddings `[B, T, D]`. A chunk appended after the
cached prefix costs a rollout one call per imagined step instead of one per token; prefix and
chunk are scored apart and joined in one softmax, so each layer reads the cache once and writes
only the new slots. Layers are unrolled in Python (XLA fuses across their boundaries, and the many
small planning calls need no while-loop). Parameters stay float32 and are cast to the compute
dtype at each matmul; the residual stream, LayerNorm statistics and softmax are float32.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from qttdm_jax import checks

LN_EPS = 1e-5  # torch.nn.LayerNorm's default, as in the authors' model
INIT_STD = 0.02  # paper's code: Linear and Embedding weights N(0, 0.02)


@dataclass(frozen=True)
class GPTSpec:
    """Static shape and behaviour of a GPT (hashable: a static argument of `jax.jit`).

    `max_len` is the number of learned positions (and the longest sequence or cache).
    `input_ln` applies a LayerNorm to token + position embeddings before the blocks (the TDM does).
    `attention`: "einsum" (any backend, attention dropout) or `jax.nn.dot_product_attention`'s
    "xla" / "cudnn" (no dropout: training with `attn_pdrop > 0` takes the einsums; cuDNN needs a
    half-precision `dtype`).
    """

    n_layer: int
    n_head: int
    d_model: int
    max_len: int
    embd_pdrop: float = 0.0
    attn_pdrop: float = 0.0
    resid_pdrop: float = 0.0
    dtype: str = "float32"
    input_ln: bool = False
    attention: str = "einsum"

    @property
    def head_dim(self) -> int:
        return self.d_model // self.n_head

    @property
    def compute_dtype(self):
        return jnp.dtype(self.dtype)


class Cache(NamedTuple):
    """Keys and values of the tokens seen so far.

    `k`, `v`: `[n_layer, B, S, n_head, head_dim]` in the compute dtype (S slots);
    `length`: the number of filled slots (the next token's position): a Python int in a fresh
    cache and while it stays in one trace (static offsets), an `int32 []` array after crossing a
    jit/scan/vmap boundary.
    """

    k: jax.Array
    v: jax.Array
    length: "int | jax.Array"


# ----------------------------------------------------------------------------- parameters

class Normal:
    """Placeholder for an N(0, 0.02^2) float32 weight of `shape`, filled by `fill_normal`."""

    def __init__(self, *shape: int):
        self.shape = tuple(shape)


def fill_normal(template, key):
    """Replace every `Normal` leaf of `template` by N(0, INIT_STD^2) values.

    All of them come from ONE `jax.random.normal` draw, sliced: XLA compiles every random-number
    site on its own, so a draw per weight made `init` slow to compile.
    """
    is_normal = lambda x: isinstance(x, Normal)  # noqa: E731
    leaves, treedef = jax.tree.flatten(template, is_leaf=is_normal)
    shapes = [x.shape for x in leaves if is_normal(x)]
    flat = INIT_STD * jax.random.normal(key, (sum(map(math.prod, shapes)),), jnp.float32)
    parts = iter(_split(flat, shapes))
    return jax.tree.unflatten(treedef, [next(parts) if is_normal(x) else x for x in leaves])


def _split(flat, shapes) -> list:
    """Consecutive slices of the 1-D `flat`, reshaped to `shapes`."""
    ends = list(itertools.accumulate(math.prod(shape) for shape in shapes))
    return [x.reshape(shape) for x, shape in zip(jnp.split(flat, ends[:-1]), shapes)]


def linear(n_in: int, n_out: int, *lead: int, zero: bool = False) -> dict:
    """A Linear layer `{"w": [*lead, n_in, n_out], "b": [*lead, n_out]}`: weights N(0, 0.02) (a
    `Normal` placeholder) or with `zero` zeros, biases 0."""
    w = jnp.zeros((*lead, n_in, n_out), jnp.float32) if zero else Normal(*lead, n_in, n_out)
    return {"w": w, "b": jnp.zeros((*lead, n_out), jnp.float32)}


def _ln_params(*lead, d):
    return {"scale": jnp.ones((*lead, d), jnp.float32), "bias": jnp.zeros((*lead, d), jnp.float32)}


def template(spec: GPTSpec) -> dict:
    """The parameter tree with `Normal` placeholders for the random weights (see `init`)."""
    L, D = spec.n_layer, spec.d_model
    blocks = {
        "ln1": _ln_params(L, d=D),
        "qkv": linear(D, 3 * D, L),
        "proj": linear(D, D, L),
        "ln2": _ln_params(L, d=D),
        "fc": linear(D, 4 * D, L),
        "out": linear(4 * D, D, L),
    }
    params = {"pos": Normal(spec.max_len, D), "blocks": blocks, "ln_f": _ln_params(d=D)}
    if spec.input_ln:
        params["ln_in"] = _ln_params(d=D)
    return params


def init(spec: GPTSpec, key) -> dict:
    """The parameters of `template` (float32): weights and positions N(0, 0.02), biases 0,
    LayerNorms (1, 0). The QKV columns are [queries | keys | values], each split into heads of
    `head_dim` consecutive columns."""
    return fill_normal(template(spec), key)


def init_cache(spec: GPTSpec, batch: int, max_len: int | None = None) -> Cache:
    """An empty cache of `max_len` slots (default `spec.max_len`) for `batch` sequences."""
    max_len = spec.max_len if max_len is None else max_len
    checks.require(checks.is_int(max_len) and 0 < max_len <= spec.max_len, "max_len", max_len,
                   f"integers in [1, spec.max_len={spec.max_len}]")
    shape = (spec.n_layer, batch, max_len, spec.n_head, spec.head_dim)
    z = jnp.zeros(shape, spec.compute_dtype)
    return Cache(k=z, v=z, length=0)


# ----------------------------------------------------------------------------- layers

def check_last(name: str, arr, size: int, what: str) -> None:
    """ValueError unless `arr.shape[-1] == size`, naming the size `what`."""
    checks.require(arr.shape[-1] == size, f"{name}.shape[-1]", arr.shape[-1], f"{what}={size}")


def layer_norm(p, x):
    """LayerNorm over the last axis with float32 statistics; returns float32."""
    x = x.astype(jnp.float32)
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * lax.rsqrt(var + LN_EPS) * p["scale"] + p["bias"]


def state_token(params, obs, obs_size: int, dtype):
    """`obs [..., M]` -> `[..., D]` float32: the learned Linear `params["obs_emb"]` that makes a
    state one token (paper Sec. III-A, the TDM's and the QT's alike)."""
    check_last("obs", obs, obs_size, "obs_size")
    return dense(params["obs_emb"], obs, dtype, jnp.float32)


def dense(p, x, dtype, out_dtype=None):
    """`x @ w + b` with inputs cast to `dtype`; accumulates in and returns `out_dtype` (default
    `dtype`)."""
    out_dtype = dtype if out_dtype is None else out_dtype
    y = jnp.matmul(x.astype(dtype), p["w"].astype(dtype), preferred_element_type=out_dtype)
    return y + p["b"].astype(out_dtype)


def dropout_bits(x, rate: float, bits):
    """Inverted dropout from precomputed uint16 random bits of x's shape: an element is dropped
    when its bits fall below round(rate * 2^16) (drop rate within 1e-5 of `rate`)."""
    # 16 random bits per element rather than a float32 uniform: half the random numbers, which
    # is what dropout costs on a GPU (threefry is arithmetic-heavy).
    if rate == 0.0:
        return x
    keep = bits >= jnp.uint16(min(int(round(rate * 65536)), 65535))
    return jnp.where(keep, x / (1.0 - rate), jnp.zeros((), x.dtype)).astype(x.dtype)


def _causal(rows: slice, T: int):
    """[R, T] bool: query row i of the chunk (the rows `rows` of T) sees chunk tokens j <= i."""
    return jnp.arange(T)[rows][:, None] >= jnp.arange(T)[None, :]


def _attend_einsum(spec, q, k_new, v_new, k_old, v_old, old_valid, drop_bits, rows):
    """Softmax attention of the chunk's query rows `rows` over [cached prefix | chunk].

    q: [B, R, H, hd] (R rows of the chunk); k_new, v_new: [B, T, H, hd]; k_old, v_old:
    [B, S, H, hd] or None; old_valid: [S] bool, or None when every cached slot is filled.
    """
    T = k_new.shape[1]
    scale = 1.0 / math.sqrt(spec.head_dim)
    f32 = jnp.float32
    neg = jnp.finfo(f32).min
    causal = _causal(rows, T)
    logits = jnp.einsum("bthd,bshd->bhts", q, k_new, preferred_element_type=f32) * scale
    logits = jnp.where(causal, logits, neg)
    if k_old is not None:
        lo = jnp.einsum("bthd,bshd->bhts", q, k_old, preferred_element_type=f32) * scale
        if old_valid is not None:
            lo = jnp.where(old_valid[None, None, None, :], lo, neg)
        logits = jnp.concatenate([lo, logits], axis=-1)
    probs = jax.nn.softmax(logits, axis=-1)
    if drop_bits is not None:
        probs = dropout_bits(probs, spec.attn_pdrop, drop_bits.reshape(probs.shape))
    probs = probs.astype(q.dtype)
    if k_old is None:
        return jnp.einsum("bhts,bshd->bthd", probs, v_new)
    S = k_old.shape[1]
    return (jnp.einsum("bhts,bshd->bthd", probs[..., :S], v_old)
            + jnp.einsum("bhts,bshd->bthd", probs[..., S:], v_new))


def _attend_dpa(spec, q, k_new, v_new, k_old, v_old, old_valid, rows):
    """The same attention through `jax.nn.dot_product_attention` (no dropout)."""
    T, R = k_new.shape[1], q.shape[1]
    if k_old is None and range(T)[rows] == range(T):
        return jax.nn.dot_product_attention(q, k_new, v_new, is_causal=True,
                                            implementation=spec.attention)
    if k_old is None:
        return jax.nn.dot_product_attention(q, k_new, v_new, mask=_causal(rows, T)[None, None],
                                            implementation=spec.attention)
    k = jnp.concatenate([k_old, k_new], axis=1)
    v = jnp.concatenate([v_old, v_new], axis=1)
    S = k_old.shape[1]
    valid = jnp.ones((S,), bool) if old_valid is None else old_valid
    mask = jnp.concatenate([jnp.broadcast_to(valid[None, :], (R, S)), _causal(rows, T)], axis=1)
    return jax.nn.dot_product_attention(q, k, v, mask=mask[None, None],
                                        implementation=spec.attention)


def _site_shapes(spec: GPTSpec, B: int, T: int, S: int) -> list[tuple[int, ...]]:
    """Shapes of one layer's dropout sites: attention probabilities over S + T keys, and the two
    residual branches (all T rows; a layer computing fewer rows reads its rows of them)."""
    shapes = [(B, T, spec.d_model), (B, T, spec.d_model)]
    if spec.attn_pdrop > 0:
        shapes.insert(0, (B, spec.n_head, T, S + T))
    return shapes


def _block(spec, p, h, k_old, v_old, old_valid, bits, rows=slice(None)):
    """One pre-LN block. h: [B, T, D] float32 -> (h [B, R, D], k_new, v_new [B, T, H, hd]):
    keys and values of every token, the output of the chunk's rows `rows` (R of them) only.

    bits: None (no dropout) or this layer's flat uint16 random bits for its dropout sites.
    """
    B, T, D = h.shape
    dt = spec.compute_dtype
    S = 0 if k_old is None else k_old.shape[1]
    site = [] if bits is None else _split(bits, _site_shapes(spec, B, T, S))
    attn_bits = site.pop(0)[:, :, rows] if bits is not None and spec.attn_pdrop > 0 else None
    site = [b[:, rows] for b in site]
    # named scopes label the kernels of a device profile (experiments/gpuprofile.py)
    with jax.named_scope("qkv"):
        qkv = dense(p["qkv"], layer_norm(p["ln1"], h), dt)
        qkv = qkv.reshape(B, T, 3, spec.n_head, spec.head_dim)
    q, k_new, v_new = qkv[:, rows, 0], qkv[:, :, 1], qkv[:, :, 2]
    h = h[:, rows]
    with jax.named_scope("attention"):
        if spec.attention == "einsum" or attn_bits is not None:
            att = _attend_einsum(spec, q, k_new, v_new, k_old, v_old, old_valid, attn_bits, rows)
        else:
            att = _attend_dpa(spec, q, k_new, v_new, k_old, v_old, old_valid, rows)
    with jax.named_scope("proj"):
        a = dense(p["proj"], att.reshape(h.shape), dt, jnp.float32)
        if site:
            a = dropout_bits(a, spec.resid_pdrop, site[0])
        h = h + a
    with jax.named_scope("mlp"):
        m = jax.nn.gelu(dense(p["fc"], layer_norm(p["ln2"], h), dt), approximate=False)
        m = dense(p["out"], m, dt, jnp.float32)
        if site:
            m = dropout_bits(m, spec.resid_pdrop, site[1])
        h = h + m
    return h, k_new, v_new


# ----------------------------------------------------------------------------- forward

def apply(spec: GPTSpec, params: dict, x, *, cache: Cache | None = None, key=None,
          train: bool = False, rows: slice = slice(None)):
    """`(y [B, R, D] float32 after the final LayerNorm, cache or None)` of token embeddings
    `x [B, T, D]` (no positions), for the chunk's rows `rows` (a static slice, default all T):
    the last layer computes only those, since every other output is never read (keys and values
    are every token's). Token i gets position `offset + i`, offset the cache's filled
    length (0 without a cache, the chunk then a whole causal sequence, T <= max_len). With a cache
    the chunk is appended after the cached prefix and the returned cache holds it too; the caller
    keeps `length + T` within its slots (checked when the length is concrete; a traced overflow
    would clamp `dynamic_update_slice`'s write position: wrong results). `train=True` enables
    dropout and then needs `key` (when any dropout rate is > 0).
    """
    B, T, D = x.shape
    check_last("x", x, spec.d_model, "d_model")
    checks.require(isinstance(rows, slice) and len(range(T)[rows]) > 0, "rows", rows,
                   f"slices selecting at least one of the chunk's {T} tokens")
    checks.require(T <= spec.max_len, "x.shape[1]", T, f"lengths <= max_len={spec.max_len}")
    needs_key = train and max(spec.embd_pdrop, spec.attn_pdrop, spec.resid_pdrop) > 0
    if needs_key and key is None:
        raise ValueError("apply(train=True) with dropout needs a PRNG key: pass key=...")
    L = spec.n_layer

    offset = 0 if cache is None else cache.length
    if cache is not None:
        S = cache.k.shape[2]
        checks.require(cache.k.shape[1] == B, "cache batch", cache.k.shape[1],
                       f"the chunk's batch {B}")
        checks.require(T <= S, "x.shape[1]", T, f"lengths <= the cache's {S} slots")
        if not isinstance(cache.length, jax.core.Tracer) and int(cache.length) + T > S:
            raise ValueError(f"cache overflow: {int(cache.length)} cached + {T} new tokens > "
                             f"{S} slots")
    if isinstance(offset, int):  # static (always without a cache): the filled slots, no mask
        pos = params["pos"][offset:offset + T]
        k_old, v_old = (cache.k[:, :, :offset], cache.v[:, :, :offset]) if offset else (None, None)
        old_valid = None
    else:
        pos = lax.dynamic_slice_in_dim(params["pos"], offset, T, axis=0)
        k_old, v_old = cache.k, cache.v
        old_valid = jnp.arange(S) < offset

    h = x.astype(jnp.float32) + pos
    if spec.input_ln:
        h = layer_norm(params["ln_in"], h)
    layer_bits = None
    if needs_key:
        # ONE random draw for every dropout site (see `fill_normal`); it runs as fast as many.
        S = 0 if k_old is None else k_old.shape[2]
        per_layer = sum(math.prod(sh) for sh in _site_shapes(spec, B, T, S))
        n_emb = B * T * D
        with jax.named_scope("dropout_rng"):
            bits = jax.random.bits(key, (n_emb + L * per_layer,), jnp.uint16)
        h = dropout_bits(h, spec.embd_pdrop, bits[:n_emb].reshape(h.shape))
        layer_bits = bits[n_emb:].reshape(L, per_layer)

    ks, vs = [], []
    for l in range(L):
        p = jax.tree.map(lambda a: a[l], params["blocks"])
        ko, vo = (None, None) if k_old is None else (k_old[l], v_old[l])  # None together
        lb = None if layer_bits is None else layer_bits[l]
        h, kn, vn = _block(spec, p, h, ko, vo, old_valid, lb,
                           rows if l == L - 1 else slice(None))
        ks.append(kn)
        vs.append(vn)
    y = layer_norm(params["ln_f"], h)

    if cache is None:
        return y, None
    start = (0, 0, offset, 0, 0)
    k_new, v_new = jnp.stack(ks).astype(cache.k.dtype), jnp.stack(vs).astype(cache.v.dtype)
    new_cache = Cache(k=lax.dynamic_update_slice(cache.k, k_new, start),
                      v=lax.dynamic_update_slice(cache.v, v_new, start),
                      length=cache.length + T)
    return y, new_cache
