"""Q-Transformer (paper Sec. II-C and III-A, eq. 1, 2, 4, 9), as pure functions.

Tokens `[s, a^1 .. a^{N-1}]` (the last action dimension is never an input) with learned
positions (no input LayerNorm, as the authors' QT), a small GPT, and two Q heads
`Linear(D, D) - ReLU - Linear(D, K)`: token i (0-based) sees `s, a^{1:i}` and gives both heads'
Q over the K bins of dimension i+1 (eq. 1, 4). The authors' never-read embedding table of
dimension N is left out (K*D parameters fewer).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from qttdm_jax import checks, gpt
from qttdm_jax.config import QTConfig


@dataclass(frozen=True)
class QTSpec:
    """Static description of a QT (hashable). `discount`: gamma of eq. 2; `dtype`: compute dtype."""

    cfg: QTConfig
    obs_size: int
    action_size: int
    num_bins: int
    discount: float
    dtype: str = "float32"
    attention: str = "einsum"

    @classmethod
    def from_config(cls, cfg, obs_size: int, action_size: int):
        """From an `ExperimentConfig` (its `qt` section and `agent` fields)."""
        a = cfg.agent
        return cls(cfg.qt, obs_size, action_size, a.num_bins, a.discount, a.compute_dtype,
                   a.attention)

    @property
    def gpt_spec(self) -> gpt.GPTSpec:
        c = self.cfg
        return gpt.GPTSpec(c.n_layer, c.n_head, c.d_model, self.action_size, c.embd_pdrop,
                           c.attn_pdrop, c.resid_pdrop, self.dtype, input_ln=False,
                           attention=self.attention)


# ----------------------------------------------------------------------------- parameters

def init(spec: QTSpec, key) -> dict:
    """Parameters: `{"obs_emb": {"w": [M, D], "b"}, "action_emb": [N-1, K, D] (zeros), "gpt",
    "heads": {"w1": [2, D, D], "b1": [2, D], "w2": [2, D, K] (zeros), "b2": [2, K] (zeros)}}`."""
    D, K, N = spec.cfg.d_model, spec.num_bins, spec.action_size
    z = lambda *shape: jnp.zeros(shape, jnp.float32)  # noqa: E731
    return gpt.fill_normal({
        "obs_emb": gpt.linear(spec.obs_size, D),
        "action_emb": z(N - 1, K, D),
        "gpt": gpt.template(spec.gpt_spec),
        "heads": {"w1": gpt.Normal(2, D, D), "b1": z(2, D), "w2": z(2, D, K), "b2": z(2, K)},
    }, key)


# ----------------------------------------------------------------------------- forward

def _heads(spec: QTSpec, p, h):
    """Both Q heads on hidden states `h [B, T, D]` -> `[2, B, T, K]` float32 (eq. 4b)."""
    dt = spec.gpt_spec.compute_dtype
    z = jnp.einsum("btd,hde->hbte", h.astype(dt), p["w1"].astype(dt))
    z = jax.nn.relu(z + p["b1"][:, None, None, :].astype(dt))
    q = jnp.einsum("hbte,hek->hbtk", z, p["w2"].astype(dt), preferred_element_type=jnp.float32)
    return q + p["b2"][:, None, None, :]


def _prefix_q(spec: QTSpec, params, obs, prefix_bins, *, key=None, train=False):
    """Q of dimensions 1..j+1 given `obs [B, M]` and `prefix_bins [B, j]` (j <= N-1):
    tokens `[s, a^1..a^j]` -> `[2, B, j+1, K]`."""
    j = prefix_bins.shape[1]
    s = gpt.state_token(params, obs, spec.obs_size, spec.gpt_spec.compute_dtype)[:, None]
    if j:
        a = jnp.asarray(params["action_emb"])[jnp.arange(j), jnp.asarray(prefix_bins, jnp.int32)]
        s = jnp.concatenate([s, a], axis=1)
    y, _ = gpt.apply(spec.gpt_spec, params["gpt"], s, key=key, train=train)
    return _heads(spec, params["heads"], y)


def q_values(spec: QTSpec, params, obs, action_bins, *, key=None, train=False):
    """Both heads' Q of every dimension (eq. 1, 4): `obs [B, M]`, `action_bins [B, N]` ->
    `[2, B, N, K]`, where `[:, :, i]` is Q(s, a^{1:i}, .) over the bins of dimension i+1 (only
    `a^{1:N-1}` are read)."""
    gpt.check_last("action_bins", action_bins, spec.action_size, "action_size")
    return _prefix_q(spec, params, obs, action_bins[:, :-1], key=key, train=train)


def _random_prob(random_prob, key):
    """None when no random bins are possible (a concrete 0), else the probability."""
    traced = isinstance(random_prob, jax.core.Tracer)
    p = random_prob if traced else float(random_prob)
    checks.require(traced or 0.0 <= p <= 1.0, "random_prob", random_prob, "numbers in [0, 1]")
    if not traced and p == 0.0:
        return None
    if key is None:
        shown = "a traced random_prob" if traced else f"random_prob={p}"
        raise ValueError(f"greedy with {shown} needs a PRNG key: pass key=...")
    return p


def greedy(spec: QTSpec, params, obs, *, key=None, random_prob=0.0):
    """Autoregressive argmax over the mean of the two heads (how the authors act).

    N sequential KV-cached GPT calls of one token each (the QT is tiny). Each dimension is a
    uniform random bin with probability `random_prob` (in [0, 1], may be traced; needs `key`
    unless a concrete 0); later dimensions condition on the bins actually chosen.

    `obs [B, M]` -> `(bins [B, N] int32, value [B])`, `value = max_b mean-head Q_N(s, a^{1:N-1}, b)`
    given the chosen prefix (the planner's terminal value, eq. 10).
    """
    p = _random_prob(random_prob, key)
    N, K = spec.action_size, spec.num_bins
    B = obs.shape[0]
    if p is not None:  # all random draws up front: two RNG sites, not two per dimension
        k_u, k_b = jax.random.split(key)
        use_random = jax.random.uniform(k_u, (N, B)) < p
        random_bins = jax.random.randint(k_b, (N, B), 0, K, jnp.int32)
    gspec = spec.gpt_spec
    chosen = []
    cache = gpt.init_cache(gspec, B, N)
    tok = gpt.state_token(params, obs, spec.obs_size, spec.gpt_spec.compute_dtype)[:, None]
    for i in range(N):
        y, cache = gpt.apply(gspec, params["gpt"], tok, cache=cache)
        q = jnp.mean(_heads(spec, params["heads"], y)[:, :, -1], axis=0)  # [B, K]
        a = jnp.argmax(q, axis=-1).astype(jnp.int32)
        if p is not None:
            a = jnp.where(use_random[i], random_bins[i], a)
        chosen.append(a)
        if i < N - 1:
            tok = jnp.asarray(params["action_emb"])[i, a][:, None]
    return jnp.stack(chosen, axis=1), jnp.max(q, axis=-1)


# ----------------------------------------------------------------------------- learning

def _check_batch(spec: QTSpec, batch):
    B = batch["obs"].shape[0]
    want = {"obs": (B, spec.obs_size), "action_bins": (B, spec.action_size),
            "next_obs": (B, spec.obs_size), "discount": (B,), "mc_return": (B,),
            "rewards": (B, batch["rewards"].shape[-1])}
    for k, shape in want.items():
        checks.shape(f"batch[{k!r}]", batch[k], shape)


def td_targets(spec: QTSpec, target_params, batch):
    """Per-dimension Bellman targets (eq. 2, n-step), from the minimum of the two EMA heads.

    `batch`: `obs [B, M]`, `action_bins [B, N]`, `rewards [B, n]` (zeros past an episode end),
    `discount [B]` (gamma^n of the bootstrap, 0 where none), `next_obs [B, M]` (s_{t+n}),
    `mc_return [B]` (`replay.gather_nstep` builds it). Returns `[B, N]` (no gradient):
    - i < N: `max_b Qbar_{i+1}(s_t, a_t^{1:i}, b)`  (same step, no reward, no discount),
    - i = N: `sum_k gamma^k r_{t+k} + discount * max_b Qbar_1(s_{t+n}, b)`,
    with `Qbar = min(head 1, head 2)` of `target_params`; with `qt.mc_lower_bound`, every target is
    `max(target, mc_return)`.
    """
    _check_batch(spec, batch)
    qbar = jnp.min(q_values(spec, target_params, batch["obs"], batch["action_bins"]), axis=0)
    same_step = jnp.max(qbar, axis=-1)[:, 1:]  # [B, N-1]
    B = batch["obs"].shape[0]
    q_next = jnp.min(_prefix_q(spec, target_params, batch["next_obs"],
                               jnp.zeros((B, 0), jnp.int32)), axis=0)[:, 0]  # [B, K]
    n = batch["rewards"].shape[1]
    gammas = spec.discount ** jnp.arange(n, dtype=jnp.float32)
    last = batch["rewards"] @ gammas + batch["discount"] * jnp.max(q_next, axis=-1)
    targets = jnp.concatenate([same_step, last[:, None]], axis=1)
    if spec.cfg.mc_lower_bound:
        targets = jnp.maximum(targets, batch["mc_return"][:, None])
    return jax.lax.stop_gradient(targets)


def _smooth_l1(x):
    """Huber loss with delta 1 (torch's smooth_l1_loss, beta 1)."""
    ax = jnp.abs(x)
    return jnp.where(ax < 1.0, 0.5 * x * x, ax - 0.5)


def loss(spec: QTSpec, params, target_params, batch, key=None):
    """Eq. 9 with smooth L1: both online heads' Q at the taken bins against `td_targets`.

    Averaged over dimensions, batch and the two heads. With `qt.conservative_weight > 0`, adds that
    weight times the Q-Transformer regulariser: the mean over heads, batch and dimensions of
    `sum_{b != taken} Q(b)^2 / (K-1)` (non-taken bins pushed to 0). `key` enables dropout.
    Returns `(scalar, metrics)`.
    """
    with jax.named_scope("qt_targets"):
        targets = td_targets(spec, target_params, batch)
    bins = batch["action_bins"].astype(jnp.int32)
    q = q_values(spec, params, batch["obs"], bins, key=key, train=key is not None)  # [2, B, N, K]
    q_taken = jnp.take_along_axis(q, bins[None, :, :, None], axis=-1)[..., 0]  # [2, B, N]
    td = jnp.mean(_smooth_l1(q_taken - targets[None]))
    total = td
    metrics = {"td_loss": td}
    w = spec.cfg.conservative_weight
    if w > 0:
        taken = jax.nn.one_hot(bins, spec.num_bins, dtype=q.dtype)[None]
        cons = jnp.mean(jnp.sum(jnp.square(q) * (1.0 - taken), axis=-1) / (spec.num_bins - 1))
        total = total + w * cons
        metrics["conservative"] = cons
    return total, metrics


def ema(target, online, tau):
    """`(1 - tau) * target + tau * online`, leaf by leaf (Algorithm 1's target update)."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)
