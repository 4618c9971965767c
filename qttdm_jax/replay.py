"""Device-resident replay buffer of whole episodes (paper Algorithm 1, "B <- B u {...}"): a
fixed-capacity ring of `C` episodes of `T` decisions held as device arrays, so that collection,
storage and sampling stay inside one jitted program; every function is pure and jit/vmap-safe
(vmap: a leading seed axis over a stack of buffers). Sampling an empty buffer is the caller's
contract (`can_sample`): traced, the samplers return slot 0's zeros (never NaN); eager, they raise
ValueError.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from qttdm_jax import checks

@struct.dataclass
class Buffer:
    """Ring buffer of whole episodes (`C` capacity, `T` decisions, `M` observation size, `N`
    action size)."""

    obs: jax.Array  # [C, T+1, M] float32: s_0 .. s_T
    action_bins: jax.Array  # [C, T, N] uint8 when init had num_bins <= 256, else int32
    reward: jax.Array  # [C, T] float32: r_0 .. r_{T-1}
    episode_return: jax.Array  # [C] float32, undiscounted
    count: jax.Array  # [] int32, episodes added so far (never wraps)
    pointer: jax.Array  # [] int32, slot of the next episode (count mod C)

    @property
    def capacity(self) -> int:
        return self.reward.shape[-2]

    @property
    def episode_length(self) -> int:
        return self.reward.shape[-1]


def init(capacity: int, episode_length: int, obs_size: int, action_size: int,
         num_bins: int | None = None) -> Buffer:
    """An empty buffer for `capacity` episodes of `episode_length` decisions; action bins are
    stored as uint8 when `num_bins` (K, optional) is <= 256 (4x less memory), else as int32."""
    bins_dtype = jnp.uint8 if num_bins is not None and num_bins <= 256 else jnp.int32
    c, t = capacity, episode_length
    return Buffer(
        obs=jnp.zeros((c, t + 1, obs_size), jnp.float32),
        action_bins=jnp.zeros((c, t, action_size), bins_dtype),
        reward=jnp.zeros((c, t), jnp.float32),
        episode_return=jnp.zeros((c,), jnp.float32),
        count=jnp.zeros((), jnp.int32),
        pointer=jnp.zeros((), jnp.int32),
    )


def add(buffer: Buffer, obs, action_bins, reward) -> Buffer:
    """Store one episode, overwriting the oldest when full.

    obs: [T+1, M] (s_0 .. s_T), action_bins: [T, N] ints in [0, K), reward: [T].
    """
    checks.shape("obs", obs, buffer.obs.shape[-2:])
    checks.shape("action_bins", action_bins, buffer.action_bins.shape[-2:])
    checks.shape("reward", reward, buffer.reward.shape[-1:])
    reward = jnp.asarray(reward, jnp.float32)
    p = buffer.pointer
    return buffer.replace(
        obs=buffer.obs.at[p].set(jnp.asarray(obs, jnp.float32)),
        action_bins=buffer.action_bins.at[p].set(
            jnp.asarray(action_bins).astype(buffer.action_bins.dtype)),
        reward=buffer.reward.at[p].set(reward),
        episode_return=buffer.episode_return.at[p].set(jnp.sum(reward)),
        count=buffer.count + 1,
        pointer=(p + 1) % buffer.capacity,
    )


def add_batch(buffer: Buffer, obs, action_bins, reward) -> Buffer:
    """Store E episodes in order (as E calls of `add`): obs [E, T+1, M], action_bins [E, T, N],
    reward [E, T]; for several environments per seed."""
    if obs.ndim != 3 or action_bins.ndim != 3 or reward.ndim != 2:
        raise ValueError(f"invalid add_batch shapes obs {tuple(obs.shape)}, action_bins "
                         f"{tuple(action_bins.shape)}, reward {tuple(reward.shape)}: expected "
                         "[E, T+1, M], [E, T, N], [E, T]")
    return jax.lax.scan(lambda buf, ep: (add(buf, *ep), None), buffer,
                        (obs, action_bins, reward))[0]


def grow(buffer: Buffer, capacity: int) -> Buffer:
    """The same stored episodes in a buffer of larger `capacity` (a run resumed with a larger
    budget). Episodes keep their order of arrival; when none was overwritten yet they also keep
    their slots, so sampling draws exactly what it would have drawn from the original buffer."""
    old = buffer.capacity
    checks.require(capacity >= old, "capacity", capacity, f">= the current capacity {old}")
    stored = jnp.minimum(buffer.count, old)
    # Oldest first: from the write pointer once the ring has wrapped, from slot 0 before.
    order = jnp.where(buffer.count > old, (buffer.pointer + jnp.arange(old)) % old, jnp.arange(old))

    def widen(x):
        pad = jnp.zeros((capacity - old,) + x.shape[1:], x.dtype)
        return jnp.concatenate([x[order], pad])

    return buffer.replace(obs=widen(buffer.obs), action_bins=widen(buffer.action_bins),
                          reward=widen(buffer.reward), episode_return=widen(buffer.episode_return),
                          count=stored, pointer=stored % capacity)


def size(buffer: Buffer) -> jax.Array:
    """Episodes stored, in slots 0 .. size-1: [] int32, min(count, C)."""
    return jnp.minimum(buffer.count, buffer.capacity)


def can_sample(buffer: Buffer) -> jax.Array:
    """[] bool: whether the samplers return real data (at least one stored episode)."""
    return buffer.count > 0


def _check_not_empty_if_concrete(buffer: Buffer) -> None:
    # Only a concrete count can raise (a buffer passed into jit/vmap has a traced one); int(),
    # not `== 0`, since under jit a comparison of even a captured concrete count is traced.
    if not isinstance(buffer.count, jax.core.Tracer) and int(buffer.count) == 0:
        raise ValueError("cannot sample from an empty replay buffer (check can_sample(buffer))")


def episode_probs(buffer: Buffer, weighting: str = "uniform") -> jax.Array:
    """[C] float32 probability of drawing each slot (0 for slots not yet stored); never NaN,
    sums to 1 unless the buffer is empty (all zeros then).

    "uniform": 1 / size. "return" (the authors' return-weighted replay): w_i / sum_j w_j with
    w_i = R_i - min(0, min_j R_j), R_i the episode's undiscounted return (the authors' w_i = R_i
    for the non-negative DMC and MetaWorld rewards). A non-finite return weighs 0; with no usable
    weight (all 0, or a non-finite total) this falls back to "uniform".
    """
    stored = jnp.arange(buffer.capacity) < size(buffer)
    uniform = stored.astype(jnp.float32) / jnp.maximum(size(buffer), 1).astype(jnp.float32)
    if weighting == "uniform":
        return uniform
    ret = buffer.episode_return
    ok = stored & jnp.isfinite(ret)
    low = jnp.min(jnp.where(ok, ret, jnp.inf))
    shift = jnp.minimum(0.0, jnp.where(jnp.isfinite(low), low, 0.0))
    w = jnp.where(ok, ret - shift, 0.0)
    total = jnp.sum(w)
    usable = jnp.isfinite(total) & (total > 0)
    return jnp.where(usable, w / jnp.where(usable, total, 1.0), uniform)


def _draw(buffer: Buffer, key, batch: int, weighting: str, steps: int):
    """(episode [B] int32 drawn by `weighting`, step [B] int32 uniform in [0, steps))."""
    k_ep, k_step = jax.random.split(key)
    step = jax.random.randint(k_step, (batch,), 0, steps, jnp.int32)
    if weighting == "uniform":
        return jax.random.randint(k_ep, (batch,), 0, jnp.maximum(size(buffer), 1), jnp.int32), step
    # Inverse-CDF draw (jax.random.choice): zero-probability slots have empty CDF intervals and
    # so are never returned.
    p = episode_probs(buffer, weighting)
    episode = jax.random.choice(k_ep, buffer.capacity, (batch,), replace=True, p=p)
    return episode.astype(jnp.int32), step


def segment_indices(buffer: Buffer, key, batch: int, length: int,
                    weighting: str = "uniform") -> tuple[jax.Array, jax.Array]:
    """Draw `batch` segments of `length` transitions: (episode [B] int32, start [B] int32).

    The episode is drawn by `weighting`, the start uniformly in [0, T-L] (both ends included), so
    transition t lies in a drawn segment with probability (min(t, T-L) - max(0, t-L+1) + 1) /
    (T-L+1): L/(T-L+1) in the middle, falling linearly to 1/(T-L+1) at t = 0 and t = T-1.
    """
    t = buffer.episode_length
    checks.require(length <= t, "length", length, f"integers in [1, {t}] (the episode length)")
    return _draw(buffer, key, batch, weighting, t - length + 1)


def gather_segments(buffer: Buffer, episode, start, length: int) -> dict[str, jax.Array]:
    """The TDM batch (paper eq. 8) at given indices: {"obs": [B, L+1, M] (s_start .. s_start+L),
    "action_bins": [B, L, N] int32, "reward": [B, L]}."""
    steps = start[:, None] + jnp.arange(length + 1)  # [B, L+1]; transitions: the first L
    ep = episode[:, None]
    return {
        "obs": buffer.obs[ep, steps],
        "action_bins": buffer.action_bins[ep, steps[:, :-1]].astype(jnp.int32),
        "reward": buffer.reward[ep, steps[:, :-1]],
    }


def sample_segments(buffer: Buffer, key, batch: int, length: int,
                    weighting: str = "uniform") -> dict[str, jax.Array]:
    """`batch` segments of `length` consecutive transitions (tdm.loss's batch); indices as
    `segment_indices(buffer, key, ...)` draws them. `length <= T`."""
    _check_not_empty_if_concrete(buffer)
    episode, start = segment_indices(buffer, key, batch, length, weighting)
    return gather_segments(buffer, episode, start, length)


def nstep_indices(buffer: Buffer, key, batch: int,
                  weighting: str = "uniform") -> tuple[jax.Array, jax.Array]:
    """Draw `batch` transitions: (episode [B] int32, t [B] int32), t uniform over all T
    transitions of the episode (t = T-1 included: it bootstraps from s_T, episodes only
    truncate)."""
    return _draw(buffer, key, batch, weighting, buffer.episode_length)


def gather_nstep(buffer: Buffer, episode, t, n: int, discount) -> dict[str, jax.Array]:
    """The QT batch (paper eq. 2, 9 with n-step returns) at given indices, n_eff = min(n, T - t):
    obs [B, M] = s_t, action_bins [B, N] int32 = a_t, rewards [B, n] = r_t .. r_{t+n-1} (zero
    past the episode end), discount [B] = gamma^n_eff (the bootstrap weight of Q(next_obs)),
    next_obs [B, M] = s_{t+n_eff} (s_T at the end: episodes are truncated, not terminated),
    mc_return [B] = sum_{k=0}^{T-1-t} gamma^k r_{t+k} (the sparse tasks' Monte-Carlo bound).
    """
    big_t = buffer.episode_length
    gamma = jnp.asarray(discount, jnp.float32)
    rows = buffer.reward[episode]  # [B, T]
    k = jnp.arange(n)
    idx = t[:, None] + k  # [B, n]
    inside = idx < big_t
    rewards = jnp.where(inside, jnp.take_along_axis(rows, jnp.minimum(idx, big_t - 1), axis=1),
                        0.0)
    n_eff = jnp.minimum(n, big_t - t)
    # Return-to-go over the whole remaining episode; masked powers keep it one pass over [B, T].
    offset = jnp.arange(big_t)[None, :] - t[:, None]  # [B, T]
    weights = jnp.where(offset >= 0, gamma ** jnp.maximum(offset, 0).astype(jnp.float32), 0.0)
    return {
        "obs": buffer.obs[episode, t],
        "action_bins": buffer.action_bins[episode, t].astype(jnp.int32),
        "rewards": rewards,
        "discount": gamma ** n_eff.astype(jnp.float32),
        "next_obs": buffer.obs[episode, t + n_eff],
        "mc_return": jnp.sum(weights * rows, axis=1),
    }


def sample_nstep(buffer: Buffer, key, batch: int, n: int, discount,
                 weighting: str = "uniform") -> dict[str, jax.Array]:
    """`batch` n-step transitions (qt.loss's batch, see `gather_nstep`); indices as
    `nstep_indices(buffer, key, ...)` draws them."""
    _check_not_empty_if_concrete(buffer)
    episode, t = nstep_indices(buffer, key, batch, weighting)
    return gather_nstep(buffer, episode, t, n, discount)
