"""Transformer Dynamics Model (paper Sec. III-A, eq. 3 and eq. 8), as pure functions.

Each step t contributes N+1 tokens `[s_t, a_t^1 .. a_t^N]` (action dimension n has its own
embedding table, zero at init as in the authors' code); the sequence gets learned positions and a
LayerNorm before the GPT (as the authors' TDM). The next-state and reward heads (LeakyReLU MLPs)
read the hidden state of each step's LAST action token, which has seen `s_<=t, a_<=t` (eq. 3a).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from qttdm_jax import checks, gpt
from qttdm_jax.config import TDMConfig

LEAKY_SLOPE = 0.01  # torch.nn.LeakyReLU's default, as in the authors' heads
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass(frozen=True)
class TDMSpec:
    """Static description of a TDM (hashable). `dtype`: compute dtype, "float32" or "bfloat16";
    `attention`: the GPT's attention (see `gpt.GPTSpec`)."""

    cfg: TDMConfig
    obs_size: int
    action_size: int
    num_bins: int
    dtype: str = "float32"
    attention: str = "einsum"

    @classmethod
    def from_config(cls, cfg, obs_size: int, action_size: int):
        """From an `ExperimentConfig` (its `tdm` section and `agent` fields)."""
        a = cfg.agent
        return cls(cfg.tdm, obs_size, action_size, a.num_bins, a.compute_dtype, a.attention)

    @property
    def tokens_per_step(self) -> int:
        return self.action_size + 1

    @property
    def gpt_spec(self) -> gpt.GPTSpec:
        c = self.cfg
        return gpt.GPTSpec(c.n_layer, c.n_head, c.d_model, c.context_steps * self.tokens_per_step,
                           c.embd_pdrop, c.attn_pdrop, c.resid_pdrop, self.dtype,
                           input_ln=True, attention=self.attention)


# ----------------------------------------------------------------------------- parameters

def _mlp_template(sizes):
    """Linear layers of `sizes`; the last one zero (weights and bias), as in the authors' heads."""
    pairs = list(zip(sizes[:-1], sizes[1:]))
    return [gpt.linear(a, b, zero=i == len(pairs) - 1) for i, (a, b) in enumerate(pairs)]


def init(spec: TDMSpec, key) -> dict:
    """Parameters: `obs_emb` (Linear M -> D), `action_emb [N, K, D]` (zeros), `gpt`, and the
    heads as lists of Linear layers; Linear weights N(0, 0.02), biases 0, the heads' last layers
    zero."""
    c = spec.cfg
    hidden = [c.d_model] + [c.head_hidden] * c.head_layers
    return gpt.fill_normal({
        "obs_emb": gpt.linear(spec.obs_size, c.d_model),
        "action_emb": jnp.zeros((spec.action_size, spec.num_bins, c.d_model), jnp.float32),
        "gpt": gpt.template(spec.gpt_spec),
        "state_head": _mlp_template(hidden + [spec.obs_size]),
        "reward_head": _mlp_template(hidden + [1]),
    }, key)


# ----------------------------------------------------------------------------- pieces

def action_tokens(spec: TDMSpec, params, action_bins):
    """`action_bins [..., N]` int -> `[..., N, D]`: dimension n looks up its own table."""
    gpt.check_last("action_bins", action_bins, spec.action_size, "action_size")
    table = jnp.asarray(params["action_emb"])  # numpy parameters index like device ones
    return table[jnp.arange(spec.action_size), action_bins.astype(jnp.int32)]


# The GPT rows the heads read (`gpt.apply`'s `rows`; flops.py counts with the same slices): in a
# forward over whole steps each step's last action token, in a rollout step its last token.
LAST_ROW = slice(-1, None)


def step_rows(spec: TDMSpec) -> slice:
    """Each step's last action token, in a chunk of whole steps."""
    return slice(spec.tokens_per_step - 1, None, spec.tokens_per_step)


def tokens(spec: TDMSpec, params, obs, action_bins):
    """`obs [B, T, M]`, `action_bins [B, T, N]` -> `[B, T*(N+1), D]` ordered
    `[s_0, a_0^1..a_0^N, s_1, ...]`."""
    B, T = action_bins.shape[:2]
    s = gpt.state_token(params, obs, spec.obs_size, spec.gpt_spec.compute_dtype)[:, :, None, :]
    a = action_tokens(spec, params, action_bins)
    return jnp.concatenate([s, a], axis=2).reshape(B, T * spec.tokens_per_step, -1)


def _mlp(layers, x, dtype, rate, bits):
    """LeakyReLU MLP with dropout after each hidden activation; float32 output.

    bits: None (no dropout) or [hidden layers, *x.shape[:-1], width] uint16 random bits."""
    for i, p in enumerate(layers[:-1]):
        x = jax.nn.leaky_relu(gpt.dense(p, x, dtype), LEAKY_SLOPE)
        if bits is not None:
            x = gpt.dropout_bits(x, rate, bits[i])
    return gpt.dense(layers[-1], x, dtype, jnp.float32)


def heads(spec: TDMSpec, params, h, *, key=None, train=False):
    """Hidden states of last action tokens `h [..., D]` -> `(next_obs [..., M], reward [...])`
    (eq. 3b: the absolute next state; eq. 3c: the mean of a unit-variance Gaussian)."""
    dt = spec.gpt_spec.compute_dtype
    rate = spec.cfg.head_pdrop
    bits = (None, None)
    if train and rate > 0:
        # Both heads' dropout masks from one draw (one random site to compile).
        shape = (2, spec.cfg.head_layers) + h.shape[:-1] + (spec.cfg.head_hidden,)
        with jax.named_scope("dropout_rng"):
            bits = jax.random.bits(key, shape, jnp.uint16)
    with jax.named_scope("tdm_heads"):
        next_obs = _mlp(params["state_head"], h, dt, rate, bits[0])
        reward = _mlp(params["reward_head"], h, dt, rate, bits[1])[..., 0]
    return next_obs, reward


# ----------------------------------------------------------------------------- training

def forward(spec: TDMSpec, params, obs, action_bins, *, key=None, train=False):
    """Predictions of every step of a segment (eq. 3).

    `obs [B, T, M]` (s_0..s_{T-1}), `action_bins [B, T, N]` -> `(next_obs [B, T, M] predicting
    s_1..s_T, reward [B, T] predicting r_0..r_{T-1})`, read at each step's last action token.
    """
    c = spec.cfg
    if train and key is None and max(c.embd_pdrop, c.attn_pdrop, c.resid_pdrop, c.head_pdrop) > 0:
        raise ValueError("train=True with dropout needs a PRNG key: pass key=...")
    B, T = action_bins.shape[:2]
    if obs.shape[:2] != (B, T):
        checks.fail("obs.shape[:2]", obs.shape[:2], f"action_bins.shape[:2]={(B, T)}")
    if T > spec.cfg.context_steps:
        checks.fail("T (steps)", T, f"at most tdm.context_steps={spec.cfg.context_steps}")
    k_gpt, k_head = jax.random.split(key) if key is not None else (None, None)
    h, _ = gpt.apply(spec.gpt_spec, params["gpt"], tokens(spec, params, obs, action_bins),
                     key=k_gpt, train=train, rows=step_rows(spec))  # [B, T, D]
    return heads(spec, params, h, key=k_head, train=train)


def loss(spec: TDMSpec, params, batch, key=None):
    """Eq. 8: `state_coef * MSE(next state) + reward_coef * NLL(reward | N(mean, 1))`.

    `batch = {"obs": [B, L+1, M], "action_bins": [B, L, N], "reward": [B, L]}`; `key` enables
    dropout (None: deterministic). Both terms are means over batch and steps; the squared error is
    also averaged over the M state dimensions (as the authors' `mse_loss`, with which the 1:2
    coefficients were tuned; eq. 8's squared norm would weigh it M times more). The NLL keeps its
    constant 0.5 log(2 pi). Returns `(scalar, metrics)`.
    """
    obs, bins, reward = batch["obs"], batch["action_bins"], batch["reward"]
    if obs.shape[1] != bins.shape[1] + 1:
        checks.fail("batch['obs'].shape[1]", obs.shape[1], f"action_bins steps + 1 = "
                    f"{bins.shape[1] + 1}")
    if reward.shape != bins.shape[:2]:
        checks.fail("batch['reward'].shape", reward.shape, f"{bins.shape[:2]}")
    pred_obs, pred_r = forward(spec, params, obs[:, :-1], bins, key=key, train=key is not None)
    state_mse = jnp.mean(jnp.square(pred_obs - obs[:, 1:]))
    sq_r = jnp.square(pred_r - reward)
    reward_nll = jnp.mean(0.5 * sq_r) + _HALF_LOG_2PI
    total = spec.cfg.state_coef * state_mse + spec.cfg.reward_coef * reward_nll
    return total, {"state_mse": state_mse, "reward_nll": reward_nll, "reward_mse": jnp.mean(sq_r)}


# ----------------------------------------------------------------------------- planning

def check_horizon(spec: TDMSpec, horizon):
    """ValueError unless 1 <= horizon <= context_steps (the positions a rollout needs)."""
    c = spec.cfg.context_steps
    checks.require(checks.is_int(horizon) and 0 < horizon <= c, "horizon", horizon,
                   f"integers in [1, tdm.context_steps={c}] (a rollout needs horizon*(N+1) of "
                   f"the TDM's context_steps*(N+1)={c * spec.tokens_per_step} positions)")


def rollout_init(spec: TDMSpec, params, batch: int, horizon: int) -> gpt.Cache:
    """An empty cache for `batch` imagined sequences of up to `horizon` steps."""
    del params  # the cache's shape and dtype depend on the spec only
    check_horizon(spec, horizon)
    return gpt.init_cache(spec.gpt_spec, batch, horizon * spec.tokens_per_step)


def rollout_step(spec: TDMSpec, params, cache: gpt.Cache, obs_t, action_bins_t):
    """One imagined step: append `[s_t, a_t^1..a_t^N]` to the cache in ONE GPT call.

    `obs_t [B, M]` (the real state at t = 0, the model's prediction after), `action_bins_t [B, N]`
    -> `(next_obs [B, M], reward [B], cache)`.
    """
    x = tokens(spec, params, obs_t[:, None], action_bins_t[:, None])
    y, cache = gpt.apply(spec.gpt_spec, params["gpt"], x, cache=cache, rows=LAST_ROW)
    next_obs, reward = heads(spec, params, y[:, 0])
    return next_obs, reward, cache


def rollout(spec: TDMSpec, params, obs0, action_bins, *, use_cache: bool = True):
    """Imagine H steps from `obs0 [B, M]` under `action_bins [B, H, N]` (Algorithm 2's inner loop).

    H sequential GPT calls. With the cache each call processes the step's N+1 new tokens; without
    it (`planner.use_kv_cache=false`), call t re-processes all (t+1)(N+1) tokens (same result),
    positions starting at 0 for `obs0` either way. The H loop is unrolled (H is small; XLA then
    sees constant cache offsets). Returns `(next_obs [B, H, M], reward [B, H])`.
    """
    B, H = action_bins.shape[:2]
    check_horizon(spec, H)
    states, rewards = [], []
    s = obs0
    if use_cache:
        cache = rollout_init(spec, params, B, H)
    for t in range(H):
        if use_cache:
            s, r, cache = rollout_step(spec, params, cache, s, action_bins[:, t])
        else:
            x = tokens(spec, params, jnp.stack([obs0] + states, axis=1), action_bins[:, :t + 1])
            y, _ = gpt.apply(spec.gpt_spec, params["gpt"], x, rows=LAST_ROW)
            s, r = heads(spec, params, y[:, 0])
        states.append(s)
        rewards.append(r)
    return jnp.stack(states, axis=1), jnp.stack(rewards, axis=1)
