"""replay.py against a plain Python/numpy ring of episodes and hand-written n-step loops."""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qttdm_jax import replay

C, T, M, N, K = 4, 7, 3, 2, 256

# Eager JAX dispatches op by op (slow on a loaded CPU); the tests call jitted entry points.
add = jax.jit(replay.add)
segment_indices = jax.jit(replay.segment_indices, static_argnums=(2, 3, 4))
sample_segments = jax.jit(replay.sample_segments, static_argnums=(2, 3, 4))
gather_segments = jax.jit(replay.gather_segments, static_argnums=(3,))
nstep_indices = jax.jit(replay.nstep_indices, static_argnums=(2, 3))
sample_nstep = jax.jit(replay.sample_nstep, static_argnums=(2, 3, 5))
gather_nstep = jax.jit(replay.gather_nstep, static_argnums=(3,))
episode_probs = jax.jit(replay.episode_probs, static_argnums=(1,))


class NumpyRing:
    """Independent reference: a list of slots filled in order, oldest overwritten when full."""

    def __init__(self, capacity):
        self.capacity = capacity
        self.slots = [None] * capacity
        self.count = 0

    def add(self, obs, bins, rew):
        self.slots[self.count % self.capacity] = (np.asarray(obs, np.float64),
                                                  np.asarray(bins), np.asarray(rew, np.float64))
        self.count += 1

    @property
    def size(self):
        return min(self.count, self.capacity)


def random_episode(rng, t=T, m=M, n=N, k=K):
    return (rng.normal(size=(t + 1, m)).astype(np.float32),
            rng.integers(0, k, size=(t, n)).astype(np.int32),
            rng.uniform(0.0, 2.0, size=(t,)).astype(np.float32))


def filled(num_episodes, capacity=C, seed=0, num_bins=K):
    rng = np.random.default_rng(seed)
    buf = replay.init(capacity, T, M, N, num_bins=num_bins)
    ref = NumpyRing(capacity)
    for _ in range(num_episodes):
        ep = random_episode(rng)
        buf = add(buf, *ep)
        ref.add(*ep)
    return buf, ref


# ----------------------------------------------------------------------------- init / add

def test_init_layout_and_bins_dtype():
    b = replay.init(5, 6, 7, 8, num_bins=256)
    assert b.obs.shape == (5, 7, 7) and b.obs.dtype == jnp.float32
    assert b.action_bins.shape == (5, 6, 8) and b.action_bins.dtype == jnp.uint8
    assert b.reward.shape == (5, 6) and b.reward.dtype == jnp.float32
    assert replay.init(5, 6, 7, 8, num_bins=257).action_bins.dtype == jnp.int32
    assert replay.init(5, 6, 7, 8).action_bins.dtype == jnp.int32
    assert int(replay.size(b)) == 0 and not bool(replay.can_sample(b))


@pytest.mark.parametrize("num_bins", [256, None])
def test_add_ring_overwrite_matches_numpy(num_bins):
    for n_added in (1, C - 1, C, C + 3, 3 * C + 1):
        buf, ref = filled(n_added, num_bins=num_bins, seed=n_added)
        assert int(buf.count) == ref.count and int(replay.size(buf)) == ref.size
        assert int(buf.pointer) == ref.count % C
        host = jax.tree.map(np.asarray, buf)
        for i in range(C):
            if ref.slots[i] is None:
                assert not np.any(host.obs[i])  # never written
                continue
            obs, bins, rew = ref.slots[i]
            np.testing.assert_array_equal(host.obs[i], obs.astype(np.float32))
            np.testing.assert_array_equal(host.action_bins[i].astype(np.int64), bins)
            np.testing.assert_array_equal(host.reward[i], rew.astype(np.float32))
            np.testing.assert_allclose(host.episode_return[i], rew.sum(), rtol=1e-6)


def test_add_batch_equals_sequential_numpy_adds():
    rng = np.random.default_rng(3)
    eps = [random_episode(rng) for _ in range(C + 2)]  # more than capacity in one call
    ref = NumpyRing(C)
    ref.add(*random_episode(rng))
    first = ref.slots[0]
    buf = add(replay.init(C, T, M, N), *first)
    for e in eps:
        ref.add(*e)
    buf = jax.jit(replay.add_batch)(buf, *(np.stack(x) for x in zip(*eps)))
    assert int(buf.count) == ref.count and int(buf.pointer) == ref.count % C
    host = jax.tree.map(np.asarray, buf)
    for i in range(C):
        np.testing.assert_array_equal(host.obs[i], ref.slots[i][0].astype(np.float32))
        np.testing.assert_array_equal(host.reward[i], ref.slots[i][2].astype(np.float32))


def test_add_rejects_wrong_shapes():
    buf = replay.init(C, T, M, N)
    obs, bins, rew = random_episode(np.random.default_rng(0))
    with pytest.raises(ValueError, match="obs"):
        replay.add(buf, obs[:-1], bins, rew)
    with pytest.raises(ValueError, match="action_bins"):
        replay.add(buf, obs, bins[:, :1], rew)
    with pytest.raises(ValueError, match="reward"):
        replay.add(buf, obs, bins, rew[:-1])


# ----------------------------------------------------------------------------- segments

def reference_segments(ref, episode, start, length):
    obs, bins, rew = [], [], []
    for e, s in zip(np.asarray(episode), np.asarray(start)):
        o, a, r = ref.slots[e]
        obs.append(o[s:s + length + 1])
        bins.append(a[s:s + length])
        rew.append(r[s:s + length])
    return np.stack(obs), np.stack(bins), np.stack(rew)


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def segments_and_indices(buf, key, batch, length, weighting):
    # one compilation for both: the indices the sampler uses and its output
    return (replay.segment_indices(buf, key, batch, length, weighting),
            replay.sample_segments(buf, key, batch, length, weighting))


@pytest.mark.parametrize("length,weighting", [(1, "uniform"), (3, "return"), (T, "uniform")])
def test_sample_segments_equals_numpy_gather(weighting, length):
    buf, ref = filled(C + 2)  # overwritten ring
    (ep, start), out = segments_and_indices(buf, jax.random.key(7), 64, length, weighting)
    ep, start = np.asarray(ep), np.asarray(start)
    assert ep.min() >= 0 and ep.max() < ref.size
    assert start.min() >= 0 and start.max() <= T - length
    assert out["obs"].shape == (64, length + 1, M)
    assert out["action_bins"].shape == (64, length, N) and out["action_bins"].dtype == jnp.int32
    assert out["reward"].shape == (64, length)
    obs, bins, rew = reference_segments(ref, ep, start, length)
    np.testing.assert_array_equal(np.asarray(out["obs"]), obs.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(out["action_bins"]), bins)
    np.testing.assert_array_equal(np.asarray(out["reward"]), rew.astype(np.float32))


def test_gather_segments_edges():
    buf, ref = filled(2)
    L = 3
    ep = jnp.array([0, 1, 1], jnp.int32)
    start = jnp.array([0, T - L, T - L], jnp.int32)  # the last start includes the last transition
    out = jax.tree.map(np.asarray, gather_segments(buf, ep, start, L))
    obs, bins, rew = reference_segments(ref, ep, start, L)
    np.testing.assert_array_equal(np.asarray(out["obs"]), obs.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(out["obs"][1, -1]), ref.slots[1][0][T])  # s_T
    np.testing.assert_array_equal(np.asarray(out["reward"][1, -1]), ref.slots[1][2][T - 1])


def test_segments_longer_than_an_episode_are_rejected():
    buf, _ = filled(1)
    with pytest.raises(ValueError, match="length"):
        replay.sample_segments(buf, jax.random.key(0), 4, T + 1)


def assert_uniform_counts(counts, total):
    """Every cell drawn, each count within 5 binomial standard deviations of uniform, and a
    chi-square statistic below its 0.9999 quantile (Wilson-Hilferty approximation)."""
    cells = counts.size
    p = 1.0 / cells
    expected = total * p
    assert counts.sum() == total
    assert np.all(counts > 0)
    sd = np.sqrt(total * p * (1 - p))
    assert np.max(np.abs(counts - expected)) < 5 * sd, (counts, expected)
    chi2 = np.sum((counts - expected) ** 2 / expected)
    dof = cells - 1
    z = 3.72  # 0.9999 normal quantile
    bound = dof * (1 - 2 / (9 * dof) + z * np.sqrt(2 / (9 * dof))) ** 3
    assert chi2 < bound, (chi2, bound)


def test_segment_index_distribution_covers_exactly_valid_starts():
    size_, L, draws = 3, 3, 120_000
    buf, _ = filled(size_, capacity=5)  # two slots never written: must never be drawn
    ep, start = segment_indices(buf, jax.random.key(1), draws, L, "uniform")
    ep, start = np.asarray(ep), np.asarray(start)
    valid = set(itertools.product(range(size_), range(T - L + 1)))
    assert set(zip(ep.tolist(), start.tolist())) == valid
    counts = np.zeros((size_, T - L + 1), np.int64)
    np.add.at(counts, (ep, start), 1)
    assert_uniform_counts(counts, draws)
    # the documented per-position coverage: P(t in segment) = (min(t, T-L) - max(0, t-L+1) + 1)
    # / (T-L+1), checked against the drawn segments counted position by position
    covered = np.zeros(T)
    for s in start:
        covered[s:s + L] += 1
    formula = np.array([(min(t, T - L) - max(0, t - L + 1) + 1) / (T - L + 1) for t in range(T)])
    np.testing.assert_allclose(covered / draws, formula, atol=0.01)
    assert formula[0] == formula[-1] == 1 / (T - L + 1) and formula[T // 2] == L / (T - L + 1)


def test_nstep_index_distribution_covers_every_transition():
    size_, draws = 3, 120_000
    buf, _ = filled(size_, capacity=5)
    ep, t = nstep_indices(buf, jax.random.key(2), draws, "uniform")
    ep, t = np.asarray(ep), np.asarray(t)
    assert set(zip(ep.tolist(), t.tolist())) == set(itertools.product(range(size_), range(T)))
    counts = np.zeros((size_, T), np.int64)
    np.add.at(counts, (ep, t), 1)
    assert_uniform_counts(counts, draws)


# ----------------------------------------------------------------------------- n-step

def reference_nstep(ref, episode, t, n, gamma):
    out = {k: [] for k in ("obs", "action_bins", "rewards", "discount", "next_obs", "mc_return")}
    for e, s in zip(np.asarray(episode), np.asarray(t)):
        o, a, r = ref.slots[e]
        big_t = len(r)
        rewards = np.zeros(n)
        n_eff = 0
        for k in range(n):
            if s + k < big_t:
                rewards[k] = r[s + k]
                n_eff += 1
        mc, g = 0.0, 1.0
        for k in range(s, big_t):
            mc += g * r[k]
            g *= gamma
        out["obs"].append(o[s])
        out["action_bins"].append(a[s])
        out["rewards"].append(rewards)
        out["discount"].append(gamma ** n_eff)
        out["next_obs"].append(o[s + n_eff])
        out["mc_return"].append(mc)
    return {k: np.stack(v) for k, v in out.items()}


def assert_nstep_equal(out, expected):
    np.testing.assert_array_equal(np.asarray(out["obs"]), expected["obs"].astype(np.float32))
    np.testing.assert_array_equal(np.asarray(out["action_bins"]), expected["action_bins"])
    np.testing.assert_array_equal(np.asarray(out["next_obs"]),
                                  expected["next_obs"].astype(np.float32))
    np.testing.assert_allclose(np.asarray(out["rewards"]), expected["rewards"], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out["discount"]), expected["discount"], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out["mc_return"]), expected["mc_return"], rtol=1e-5)


@pytest.mark.parametrize("n", [1, 3, T + 2])
def test_gather_nstep_edges_against_loop(n):
    buf, ref = filled(C + 1)
    gamma = 0.9
    ep = np.array([0, 1, 2, 3, 0, 3], np.int32)
    t = np.array([0, T - 1, T - 2, T - 3, 3, T - 1], np.int32)  # T-1: n_eff = 1, next_obs = s_T
    out = jax.tree.map(np.asarray, gather_nstep(buf, jnp.asarray(ep), jnp.asarray(t), n, gamma))
    expected = reference_nstep(ref, ep, t, n, gamma)
    assert_nstep_equal(out, expected)
    # the last transition: one reward, discount gamma, bootstrap from s_T (hand values)
    np.testing.assert_allclose(float(out["discount"][1]), gamma, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(out["next_obs"][1]),
                                  ref.slots[1][0][T].astype(np.float32))
    np.testing.assert_allclose(float(out["mc_return"][1]), ref.slots[1][2][T - 1], rtol=1e-6)
    if n > 1:
        assert float(out["rewards"][1, 1]) == 0.0


@functools.partial(jax.jit, static_argnums=(2, 3, 5))
def nstep_and_indices(buf, key, batch, n, discount, weighting):
    return (replay.nstep_indices(buf, key, batch, weighting),
            replay.sample_nstep(buf, key, batch, n, discount, weighting))


@pytest.mark.parametrize("weighting", ["uniform", "return"])
def test_sample_nstep_equals_loop_at_drawn_indices(weighting):
    buf, ref = filled(C + 2, seed=5)
    n, gamma = 3, 0.98
    (ep, t), out = nstep_and_indices(buf, jax.random.key(11), 256, n, gamma, weighting)
    assert out["rewards"].shape == (256, n) and out["discount"].shape == (256,)
    assert out["action_bins"].dtype == jnp.int32
    assert_nstep_equal(out, reference_nstep(ref, ep, t, n, gamma))
    assert np.any(np.asarray(t) == T - 1)  # the last transition is drawn


def test_nstep_discount_can_be_traced():
    buf, ref = filled(2)
    ep, t = jnp.array([0, 1]), jnp.array([T - 2, 1])
    out = gather_nstep(buf, ep, t, 3, jnp.float32(0.5))
    assert_nstep_equal(out, reference_nstep(ref, ep, t, 3, 0.5))


# ----------------------------------------------------------------------------- weighting

def reference_probs(returns, size_, capacity):
    """The documented rule, written independently in float64."""
    r = np.asarray(returns, np.float64)[:size_]
    p = np.zeros(capacity)
    ok = np.isfinite(r)
    if ok.any():
        w = np.where(ok, r - min(0.0, r[ok].min()), 0.0)
    else:
        w = np.zeros_like(r)
    if w.sum() > 0 and np.isfinite(w.sum()):
        p[:size_] = w / w.sum()
    else:
        p[:size_] = 1.0 / size_
    return p


def buffer_with_returns(returns, capacity=6):
    buf = replay.init(capacity, 2, 1, 1)
    for r in returns:
        buf = add(buf, np.zeros((3, 1)), np.zeros((2, 1), np.int32),
                         np.array([r, 0.0], np.float32))
    return buf


@pytest.mark.parametrize("returns", [
    [1.0, 3.0, 0.5, 5.5],  # proportional
    [0.0, 2.0, 0.0, 1.0],  # zero-return episodes never drawn
    [0.0, 0.0, 0.0],  # all zero -> uniform
    [2.0, 2.0, 2.0],  # all equal -> uniform
    [-4.0, -4.0],  # all equal negative -> uniform
    [-2.0, 1.0, 3.0],  # shifted by the minimum
    [1.0, np.nan, 2.0, np.inf],  # non-finite returns get weight 0
    [np.nan, np.nan],  # nothing usable -> uniform
])
def test_return_weighting_probabilities(returns):
    buf = buffer_with_returns(returns)
    p = np.asarray(replay.episode_probs(buf, "return"))
    assert np.all(np.isfinite(p)) and np.isclose(p.sum(), 1.0, atol=1e-6)
    np.testing.assert_allclose(p, reference_probs(returns, len(returns), 6), atol=1e-7)
    assert np.all(p[len(returns):] == 0)  # unstored slots
    ep, _ = nstep_indices(buf, jax.random.key(0), 512, "return")
    assert np.all(p[np.asarray(ep)] > 0)  # only episodes of positive probability are drawn


def test_return_weighting_draw_frequencies():
    returns = [1.0, 3.0, 0.0, 6.0]
    buf = buffer_with_returns(returns)
    draws = 200_000
    ep, _ = segment_indices(buf, jax.random.key(3), draws, 1, "return")
    counts = np.bincount(np.asarray(ep), minlength=6)
    p = np.array(returns + [0, 0]) / sum(returns)
    assert counts[2] == 0 and counts[4] == 0 and counts[5] == 0
    sd = np.sqrt(draws * p * (1 - p))
    assert np.all(np.abs(counts - draws * p) <= 5 * sd + 1e-9), (counts, draws * p)


def test_uniform_weighting_after_overwrite_uses_all_slots():
    buf, _ = filled(C + 3)
    p = np.asarray(replay.episode_probs(buf, "uniform"))
    np.testing.assert_allclose(p, np.full(C, 1.0 / C))


# ----------------------------------------------------------------------------- vmap / empty

def test_vmap_over_buffers_equals_per_buffer_calls():
    bufs = [filled(n, seed=n)[0] for n in (1, 3, C + 2)]  # different sizes per seed
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *bufs)
    key_list = [jax.random.key(5 + i) for i in range(3)]
    keys = jnp.stack(key_list)

    def both(b, k):  # each weighting on one sampler, so two compilations cover all paths
        k1, k2 = jax.random.split(k)
        seg = replay.sample_segments(b, k1, 16, 3, "uniform")
        seg_r = replay.sample_segments(b, k1, 16, 3, "return")
        nst = replay.sample_nstep(b, k2, 16, 3, 0.9, "return")
        nst_u = replay.sample_nstep(b, k2, 16, 3, 0.9, "uniform")
        return seg, seg_r, nst, nst_u

    batched = jax.tree.map(np.asarray, jax.jit(jax.vmap(both))(stacked, keys))
    single = jax.jit(both)
    for i, b in enumerate(bufs):
        one = jax.tree.map(np.asarray, single(b, key_list[i]))
        for got, want in zip(jax.tree.leaves(batched), jax.tree.leaves(one)):
            np.testing.assert_allclose(got[i], want, rtol=1e-6)
    # vmapped add writes each buffer at its own pointer
    rng = np.random.default_rng(9)
    eps = [random_episode(rng) for _ in bufs]
    added = jax.tree.map(np.asarray, jax.jit(jax.vmap(replay.add))(
        stacked, *(np.stack(x) for x in zip(*eps))))
    for i, b in enumerate(bufs):
        one = add(b, *eps[i])
        for a, c in zip(jax.tree.leaves(one), jax.tree.leaves(added)):
            np.testing.assert_array_equal(c[i], np.asarray(a))


def test_empty_buffer_contract():
    buf = replay.init(C, T, M, N)
    assert not bool(replay.can_sample(buf))
    with pytest.raises(ValueError, match="empty"):
        replay.sample_segments(buf, jax.random.key(0), 4, 2)
    with pytest.raises(ValueError, match="empty"):
        replay.sample_nstep(buf, jax.random.key(0), 4, 3, 0.9)
    def samples(b, k):
        return ([replay.sample_nstep(b, k, 4, 3, 0.9, w) for w in ("uniform", "return")]
                + [replay.sample_segments(b, k, 4, 2, "return")])

    outs = jax.jit(samples)(buf, jax.random.key(0))
    for out in jax.tree.map(np.asarray, outs):  # zeros of slot 0, never NaN
        assert all(np.all(v == 0) for k, v in out.items() if k != "discount")
        assert np.all(np.isfinite(out.get("discount", 0.0)))
    full = add(buf, *random_episode(np.random.default_rng(0)))
    assert bool(replay.can_sample(full))
    # a buffer captured by a jitted function (not passed in) has a concrete count: checked
    with pytest.raises(ValueError, match="empty"):
        jax.jit(lambda k: replay.sample_segments(buf, k, 4, 2))(jax.random.key(0))
    seg = jax.jit(lambda k: replay.sample_segments(full, k, 4, 2))(jax.random.key(0))
    assert seg["obs"].shape == (4, 3, M)


def test_grow_keeps_episodes_in_order_and_sampling():
    rng = np.random.default_rng(0)
    T, M, N = 5, 3, 2
    eps = [(rng.normal(size=(T + 1, M)).astype(np.float32), rng.integers(0, 8, (T, N)),
            rng.normal(size=T).astype(np.float32)) for _ in range(5)]
    # Not wrapped (3 of capacity 3): slots and samples unchanged.
    buf = replay.init(3, T, M, N)
    for e in eps[:3]:
        buf = replay.add(buf, *e)
    big = replay.grow(buf, 7)
    assert big.capacity == 7 and int(replay.size(big)) == 3
    np.testing.assert_array_equal(np.asarray(big.obs[:3]), np.stack([e[0] for e in eps[:3]]))
    key = jax.random.PRNGKey(3)
    a = replay.sample_nstep(buf, key, 16, 2, 0.9)
    b = replay.sample_nstep(big, key, 16, 2, 0.9)
    jax.tree.map(np.testing.assert_array_equal, a, b)
    big = replay.add(big, *eps[3])
    np.testing.assert_array_equal(np.asarray(big.obs[3]), eps[3][0])
    # Wrapped (5 added to capacity 3): the three newest, oldest first.
    for e in eps[3:]:
        buf = replay.add(buf, *e)
    big = replay.grow(buf, 4)
    np.testing.assert_array_equal(np.asarray(big.reward[:3]), np.stack([e[2] for e in eps[2:5]]))
    assert int(replay.size(big)) == 3 and int(big.pointer) == 3
    with pytest.raises(ValueError, match="capacity"):
        replay.grow(buf, 2)
