"""One planning decision of QT-TDM (paper Algorithm 2, eq. 10-11) as one jitted pure function.

MPPI over discretised action sequences: each iteration draws J sequences from a time-dependent
diagonal Gaussian, rolls them through the dynamics model, scores them with eq. 10 and refits the
Gaussian to the top-k (eq. 11); J_QT sequences chosen by the QT are built and scored once per
decision (the models are deterministic) and compete in every top-k. Shapes: `M` observation, `N`
action, `H` horizon, `K` bins, `J`/`J_QT` sequences, `k` elites, `B` any batch of sequences.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from qttdm_jax import checks
from qttdm_jax.bins import from_bins, to_bins
from qttdm_jax.config import ExperimentConfig

# A score that is not finite (a diverging model) is demoted to this, so it can neither be an elite
# ahead of a finite one nor turn the weights of eq. 11 into NaN.
_WORST_SCORE = -1e30


@struct.dataclass
class PlannerState:
    """What one agent carries from decision to decision.

    mean: [H, N] float32, the warm start of the next decision's Gaussian (the previous plan's mean
          shifted by one step, last step 0).
    """

    mean: jax.Array


@dataclasses.dataclass(frozen=True)
class Models:
    """The planner's view of the models: pure functions of an opaque `params` pytree.

    rollout(params, obs0 [B, M], bins [B, H, N] int32) -> (next_obs [B, H, M], reward [B, H])
    rollout_init(params, batch: int, horizon: int) -> cache
    rollout_step(params, cache, obs_t [B, M], bins_t [B, N] int32)
        -> (next_obs [B, M], reward [B], cache)
    greedy(params, obs [B, M], key, random_prob: float) -> (bins [B, N] int32, value [B])
        `value` is the QT's terminal value of the last action dimension (eq. 10).
    normalize(params, obs [M]) -> obs [M]: what the models see of a real observation (None: the
        observation itself), once per decision; imagined states stay in model space.

    Unused callables may be None ("tdm" needs only `rollout`, "qt" only `greedy`, "qt-tdm" all,
    rollout_init/rollout_step only when J_QT > 0). A static argument of `act`: hashable callables.
    """

    num_bins: int
    rollout: Callable[..., Any] | None = None
    rollout_init: Callable[..., Any] | None = None
    rollout_step: Callable[..., Any] | None = None
    greedy: Callable[..., Any] | None = None
    normalize: Callable[..., Any] | None = None


# State.


def init_state(cfg: ExperimentConfig, action_size: int) -> PlannerState:
    """A fresh agent: mean [H, N] zeros (mu^0 = 0, Algorithm 2)."""
    return PlannerState(mean=jnp.zeros((cfg.planner.horizon, action_size), jnp.float32))


def random_action(key: jax.Array, action_size: int, num_bins: int) -> jax.Array:
    """Uniform random bins [N] int32 (the seed phase of Algorithm 1)."""
    return jax.random.randint(key, (action_size,), 0, num_bins, dtype=jnp.int32)


def epsilon(cfg: ExperimentConfig, decision: jax.Array, total_decisions: int) -> jax.Array:
    """The epsilon-greedy rate [] float32 at training decision `decision` (0-based, of
    `total_decisions`), on the schedule that `PlannerConfig`'s epsilon fields describe."""
    p = cfg.planner
    span = max(p.epsilon_decay * total_decisions, 1.0)
    frac = jnp.minimum(jnp.asarray(decision, jnp.float32) / span, 1.0)
    return jnp.float32(p.epsilon_start) + frac * jnp.float32(p.epsilon_end - p.epsilon_start)


def epsilon_greedy(key: jax.Array, action_bins: jax.Array, eps: jax.Array,
                   num_bins: int) -> jax.Array:
    """`action_bins` [N], or with probability `eps` a whole uniform random action instead."""
    k_coin, k_action = jax.random.split(key)
    coin = jax.random.uniform(k_coin) < eps
    return jnp.where(coin, random_action(k_action, action_bins.shape[-1], num_bins), action_bins)


# Pieces of a decision, each a small pure function.


def sample_sequences(key: jax.Array, mean: jax.Array, std: jax.Array, num_samples: int,
                     num_bins: int) -> jax.Array:
    """J sequences from N(mean, std^2), clipped to [-1, 1] and discretised.

    mean, std: [H, N]. Returns bins [J, H, N] int32.
    """
    # Drawn flat and reshaped: the same distribution, and XLA:CPU compiles a flat threefry draw
    # much faster than a rank-3 one.
    eps = jax.random.normal(key, (num_samples * mean.size,), jnp.float32)
    return to_bins(mean + std * eps.reshape((num_samples,) + mean.shape), num_bins)


def discounted_return(reward: jax.Array, terminal_value: jax.Array | None,
                      discount: float) -> jax.Array:
    """Eq. 10: F = sum_{t<H} gamma^t r_t + gamma^H V(s_H).

    reward: [B, H]; terminal_value: [B] or None (the "tdm" agent). Returns [B] float32.
    """
    horizon = reward.shape[-1]
    weights = jnp.asarray([discount ** t for t in range(horizon)], jnp.float32)
    f = reward.astype(jnp.float32) @ weights
    if terminal_value is not None:
        f = f + (discount ** horizon) * terminal_value.astype(jnp.float32)
    return f


def _terminal_value(cfg, models, params, final_obs, key):
    """V(s_H) [B] for "qt-tdm" (the QT's value at its own greedy prefix, no random bins); None
    for "tdm"."""
    if not cfg.agent.terminal_value:
        return None
    with jax.named_scope("terminal_value"):
        _, value = models.greedy(params, final_obs, key, 0.0)
    return value


def sequence_returns(cfg: ExperimentConfig, models: Models, params: Any, obs: jax.Array,
                     bins: jax.Array, key: jax.Array) -> jax.Array:
    """Eq. 10 for given sequences: roll them out from obs and score them.

    obs: [M]; bins: [B, H, N] int32. Returns F [B] float32.
    """
    batch = bins.shape[0]
    obs0 = jnp.broadcast_to(obs, (batch,) + obs.shape)
    with jax.named_scope("rollout"):
        next_obs, reward = models.rollout(params, obs0, bins)
    checks.shape("models.rollout next_obs", next_obs, (batch, bins.shape[1], obs.shape[0]))
    checks.shape("models.rollout reward", reward, (batch, bins.shape[1]))
    value = _terminal_value(cfg, models, params, next_obs[:, -1], key)
    return discounted_return(reward, value, cfg.agent.discount)


def qt_sequences(cfg: ExperimentConfig, models: Models, params: Any, obs: jax.Array,
                 key: jax.Array, random_prob: float) -> tuple[jax.Array, jax.Array]:
    """The J_QT sequences chosen by the QT while the TDM rolls forward, and their eq. 10 returns.

    At each imagined state the QT picks the action greedily (each dimension a uniform bin with
    probability `random_prob`), then the TDM predicts the next state and reward from its cache.
    obs: [M]. Returns (bins [J_QT, H, N] int32, F [J_QT] float32).
    """
    num, horizon = cfg.qt_samples, cfg.planner.horizon
    s = jnp.broadcast_to(obs, (num,) + obs.shape)
    cache = models.rollout_init(params, num, horizon)
    keys = jax.random.split(key, horizon + 1)
    actions, rewards = [], []
    # H is small and static; a Python loop also leaves the cache free to hold static fields.
    for t in range(horizon):
        a, _ = models.greedy(params, s, keys[t], random_prob)
        s, r, cache = models.rollout_step(params, cache, s, a)
        actions.append(a.astype(jnp.int32))
        rewards.append(r)
    bins = jnp.stack(actions, axis=1)
    value = _terminal_value(cfg, models, params, s, keys[horizon])
    return bins, discounted_return(jnp.stack(rewards, axis=1), value, cfg.agent.discount)


def update_distribution(values: jax.Array, scores: jax.Array, num_elites: int, temperature: float,
                        min_std: float, max_std: float):
    """Top-k refit of the Gaussian (eq. 11).

    values: [B, H, N] continuous action values of the candidates (their bin values);
    scores: [B] their returns F. Omega_i = exp(tau (F_i - max F)) over the k elites (the shift by
    max F leaves the normalised weights of eq. 11 unchanged and keeps exp finite).
    Returns (mean [H, N], std [H, N] clamped to [min_std, max_std], elite_idx [k] int32 best
    first, log_weights [k] = tau (F_i - max F)).
    """
    elite_scores, elite_idx = lax.top_k(scores, num_elites)
    log_w = temperature * (elite_scores - elite_scores[0])
    w = jnp.exp(log_w)
    w = w / jnp.sum(w)
    elites = values[elite_idx]
    mean = jnp.einsum("k,khn->hn", w, elites)
    var = jnp.einsum("k,khn->hn", w, jnp.square(elites - mean))
    std = jnp.clip(jnp.sqrt(var), min_std, max_std)
    return mean, std, elite_idx, log_w


def _explore(key: jax.Array, bins: jax.Array, prob: float, num_bins: int) -> jax.Array:
    """Each dimension replaced by a uniform random bin with probability `prob`.

    One draw of raw bits serves both the coin and the bin (one random kernel instead of three);
    `bits % K` is off uniform by at most K / 2^32, nothing for K <= 2^16.
    """
    bits = jax.random.bits(key, (2 * bins.size,), jnp.uint32).reshape((2,) + bins.shape)
    mask = bits[0] < jnp.uint32(min(int(prob * 2.0**32), 2**32 - 1))
    return jnp.where(mask, (bits[1] % jnp.uint32(num_bins)).astype(jnp.int32), bins)


# Validation (at trace time: plain Python on static config and shapes).


def _validate(cfg: ExperimentConfig, models: Models, pstate: PlannerState, obs: jax.Array,
              explore: Any) -> None:
    agent, p = cfg.agent, cfg.planner
    if not isinstance(models, Models):
        raise ValueError(f"models must be a planner.Models bundle, got {type(models).__name__}")
    checks.require(models.num_bins == agent.num_bins, "models.num_bins", models.num_bins,
                   f"agent.num_bins={agent.num_bins!r}")
    checks.require(isinstance(explore, bool), "explore", explore,
                   "True or False (a Python bool, static)")
    if obs.ndim != 1:
        raise ValueError(f"obs has shape {tuple(obs.shape)}: expected [M] (one agent; "
                         "jax.vmap over agents)")
    needed = (("rollout",) if agent.plans else ()) + (("greedy",) if agent.uses_qt else ())
    if cfg.qt_samples:
        needed += ("rollout_init", "rollout_step")
    for name in needed:
        checks.require(getattr(models, name) is not None, f"models.{name}", None,
                       f"callables (agent.kind={agent.kind!r} needs it)")
    if agent.plans and (pstate.mean.ndim != 2 or pstate.mean.shape[0] != p.horizon):
        raise ValueError(f"pstate.mean has shape {tuple(pstate.mean.shape)}: expected "
                         f"[planner.horizon={p.horizon}, N] (build it with init_state(cfg, N))")


# One decision.


def _plan(cfg: ExperimentConfig, models: Models, params, pstate: PlannerState, obs, key,
          explore: bool):
    p, num_bins = cfg.planner, cfg.agent.num_bins
    k_iter, k_qt, k_pick, k_explore = jax.random.split(key, 4)
    use_qt = cfg.qt_samples > 0
    if use_qt:
        # random bins in evaluation too: they make the J_QT proposals differ (the QT is
        # deterministic), as the authors' code does
        with jax.named_scope("qt_sequences"):
            qt_bins, qt_f = qt_sequences(cfg, models, params, obs, k_qt, p.qt_random_prob)
    init_std = jnp.full(pstate.mean.shape, p.init_std, jnp.float32)

    def iteration(i, carry):
        mean, std = carry[0], carry[1]
        k_sample, k_value = jax.random.split(jax.random.fold_in(k_iter, i))
        bins = sample_sequences(k_sample, mean, std, p.num_samples, num_bins)
        f = sequence_returns(cfg, models, params, obs, bins, k_value)
        if use_qt:
            bins = jnp.concatenate([bins, qt_bins], axis=0)
            f = jnp.concatenate([f, qt_f], axis=0)
        f = jnp.where(jnp.isfinite(f), f, _WORST_SCORE)
        mean, std, idx, log_w = update_distribution(
            from_bins(bins, num_bins), f, p.num_elites, p.temperature, p.min_std, p.max_std)
        first = bins[idx, 0]
        qt_frac = jnp.mean((idx >= p.num_samples).astype(jnp.float32))
        return mean, std, first, f[idx], log_w, qt_frac

    n, k = pstate.mean.shape[1], p.num_elites
    carry = (pstate.mean.astype(jnp.float32), init_std, jnp.zeros((k, n), jnp.int32),
             jnp.zeros((k,), jnp.float32), jnp.zeros((k,), jnp.float32), jnp.zeros((), jnp.float32))
    # A fori_loop: each iteration needs the previous one's mean and std, so unrolling leaves XLA
    # nothing to overlap, compiles longer and made the training program slower (BENCHMARKS.md).
    carry = lax.fori_loop(0, p.iterations, iteration, carry)
    mean, std, first, elite_f, log_w, qt_frac = carry

    # Algorithm 2's return: the first action of one elite drawn by its weight Omega.
    j = jax.random.categorical(k_pick, log_w)
    action = first[j]
    if explore:
        action = _explore(k_explore, action, p.explore_prob, num_bins)
    new_mean = jnp.concatenate([mean[1:], jnp.zeros_like(mean[:1])], axis=0)
    info = {
        "elite_return": elite_f[j],
        "elite_return_mean": jnp.mean(elite_f),
        "std_mean": jnp.mean(std),
        "qt_elite_frac": qt_frac,
    }
    return action, PlannerState(mean=new_mean), info


@functools.partial(jax.jit, static_argnames=("cfg", "models", "explore"))
def act(cfg: ExperimentConfig, models: Models, params: Any, pstate: PlannerState, obs: jax.Array,
        key: jax.Array, explore: bool):
    """One decision of one agent (paper Algorithm 2) at `obs [M]`; `jax.vmap` it over agents.

    explore: True in training: planner.explore_prob's random bins on the executed action (the
    QT-sampled sequences have planner.qt_random_prob's in evaluation too).
    agent.kind "qt-tdm": MPPI with the QT's terminal value (eq. 10) and J_QT QT-sampled sequences;
    "tdm": the same without either; "qt": the QT's greedy action, model-free.
    Returns (action_bins [N] int32, new pstate, info). info for "qt-tdm"/"tdm": `elite_return` (F
    of the executed elite), `elite_return_mean` (mean F of the last top-k), `std_mean` (mean of the
    final std), `qt_elite_frac` (share of the last top-k that are QT-sampled); for "qt": `value`.
    """
    _validate(cfg, models, pstate, obs, explore)
    if models.normalize is not None:
        obs = models.normalize(params, obs)
    if not cfg.agent.plans:
        # The QT explores inside its own autoregression (later dimensions see the random earlier
        # ones), as the Q-Transformer acts: `greedy`'s random_prob is that per-dimension rate.
        prob = cfg.planner.explore_prob if explore else 0.0
        bins, value = models.greedy(params, obs[None], key, prob)
        return bins[0].astype(jnp.int32), pstate, {"value": value[0]}
    return _plan(cfg, models, params, pstate, obs, key, explore)
