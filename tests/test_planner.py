"""Planner (paper Algorithm 2, eq. 10-11) against hand-built models with known optima.

The models here are small deterministic jnp functions: an integrator state s_{t+1} = s_t + g a_t,
a reward -c ||a_t - a*_t||^2 - c_s ||s_t||^2 with a per-step target a*_t (the step index comes from
the rollout cache, so cache threading is checked too), a "QT" whose greedy action is an affine
function of the state and whose terminal value is -w ||s - goal||^2. References are closed-form
optima, numpy loops and hand computations.
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qttdm_jax import planner as P
from qttdm_jax.config import make_config

H, N = 3, 6


# ---------------------------------------------------------------------------------------------
# Hand-built models and their numpy twins.


def np_to_bins(x, k):
    return np.clip(np.floor((np.clip(x, -1, 1) + 1) * (k - 1) / 2 + 0.5), 0, k - 1).astype(np.int32)


def np_from_bins(b, k):
    return -1.0 + 2.0 * np.asarray(b, np.float64) / (k - 1)


def make_models(k):
    def from_bins(b):
        return -1.0 + 2.0 * b.astype(jnp.float32) / (k - 1)

    def reward(p, s, a, t):
        r = -p["scale"] * jnp.sum((a - p["target"][t]) ** 2, -1) - p["state_cost"] * jnp.sum(s**2, -1)
        return jnp.where(a[:, 0] > p["nan_above"], jnp.nan, r)

    def rollout(p, s0, bins):
        s, obs, rew = s0, [], []
        for t in range(bins.shape[1]):
            a = from_bins(bins[:, t])
            rew.append(reward(p, s, a, t))
            s = s + p["gain"] * a
            obs.append(s)
        return jnp.stack(obs, 1), jnp.stack(rew, 1)

    def rollout_init(p, batch, horizon):
        return {"t": jnp.zeros((batch,), jnp.int32)}

    def rollout_step(p, cache, s, b):
        a = from_bins(b)
        r = reward(p, s, a, cache["t"])
        return s + p["gain"] * a, r, {"t": cache["t"] + 1}

    def greedy(p, s, key, random_prob):
        x = jnp.clip(p["pol_bias"] + p["pol_gain"] * s, -1, 1)
        b = jnp.clip(jnp.floor((x + 1) * (k - 1) / 2 + 0.5), 0, k - 1).astype(jnp.int32)
        if random_prob:  # a static float: no random ops are traced for the value calls
            u = jax.random.uniform(key, (2 * b.size,)).reshape((2,) + b.shape)
            b = jnp.where(u[0] < random_prob, jnp.floor(u[1] * k).astype(jnp.int32), b)
        return b, -p["vw"] * jnp.sum((s - p["goal"]) ** 2, -1)

    return P.Models(num_bins=k, rollout=rollout, rollout_init=rollout_init,
                    rollout_step=rollout_step, greedy=greedy)


def make_params(target=None, n=N, **kw):
    p = dict(target=np.zeros((H, n)) if target is None else target, scale=1.0, state_cost=0.0,
             gain=1.0, goal=np.zeros(n), vw=0.0, pol_bias=np.zeros(n), pol_gain=0.0,
             nan_above=np.inf)
    p.update(kw)
    return {key: jnp.asarray(v, jnp.float32) for key, v in p.items()}


def np_rollout_return(p, k, s0, bins, gamma, with_value):
    """Eq. 10 by a plain loop: sum_t gamma^t r_t + gamma^H V(s_H)."""
    p = {key: np.asarray(v, np.float64) for key, v in p.items()}
    s, f = np.asarray(s0, np.float64), 0.0
    for t in range(bins.shape[0]):
        a = np_from_bins(bins[t], k)
        f += gamma**t * (-p["scale"] * np.sum((a - p["target"][t]) ** 2)
                         - p["state_cost"] * np.sum(s**2))
        s = s + p["gain"] * a
    if with_value:
        f += gamma ** bins.shape[0] * (-p["vw"] * np.sum((s - p["goal"]) ** 2))
    return f


@functools.lru_cache(maxsize=None)
def models_for(k):
    """One bundle per K, so that equal configs hit `act`'s compilation cache across tests."""
    return make_models(k)


def config(kind="qt-tdm", k=32, **planner):
    # num_elites first: every intermediate config must be valid, and the tests only lower it.
    items = sorted(planner.items(), key=lambda kv: kv[0] != "num_elites")
    over = [("agent.num_bins", k)] + [(f"planner.{n}", v) for n, v in items]
    return make_config("walker-walk", agent=kind, overrides=over)


def over_keys(cfg, explore):
    """One decision per key (params, pstate, obs shared), stacked. A loop over the single-agent
    act rather than a vmap: on this CPU a vmapped compile costs more than the calls (the vmapped
    planner is tested on its own)."""
    m = models_for(cfg.agent.num_bins)

    def run(p, s, o, ks):
        outs = [P.act(cfg, m, p, s, o, kk, explore) for kk in ks]
        return jax.tree.map(lambda *x: np.stack(x), *outs)

    return run


# Shared configurations, so the (CPU-slow) compilations are reused between tests.
BIG_TDM = config("tdm", 32, iterations=12)  # paper sizes, more iterations
BIG_QTTDM = config("qt-tdm", 32, iterations=12)
SMALL_QTTDM = config("qt-tdm", 32, num_samples=64, num_qt_samples=8, num_elites=16, iterations=3)
# Pinned Gaussian samples; QT proposals without random bins (J_QT copies of the greedy sequence)
TINY_STD = {kind: config(kind, 33, iterations=1, init_std=1e-3, min_std=1e-3, max_std=1e-3,
                         qt_random_prob=0.0)
            for kind in ("qt-tdm", "tdm")}


def keys(n, seed=0):
    return jax.random.split(jax.random.key(seed), n)


# ---------------------------------------------------------------------------------------------
# Small pure pieces.


def test_discounted_return_hand_computed():
    r = jnp.array([[1.0, 2.0, 3.0], [0.0, 0.0, -1.0]])
    v = jnp.array([10.0, 4.0])
    # gamma = 0.5: 1 + 0.5*2 + 0.25*3 + 0.125*10 = 4.0 ; 0.25*(-1) + 0.125*4 = 0.25
    np.testing.assert_allclose(P.discounted_return(r, v, 0.5), [4.0, 0.25], rtol=1e-6)
    np.testing.assert_allclose(P.discounted_return(r, None, 0.5), [2.75, -0.25], rtol=1e-6)


@pytest.mark.parametrize("kind", ["qt-tdm", "tdm"])
def test_sequence_returns_match_python_loop(kind):
    k = 16
    cfg = config(kind, k)
    m = models_for(k)
    rng = np.random.default_rng(1)
    p = make_params(rng.uniform(-0.5, 0.5, (H, N)), scale=0.7, state_cost=0.3, gain=0.5,
                    goal=rng.uniform(-1, 1, N), vw=2.0)
    obs = rng.uniform(-1, 1, N).astype(np.float32)
    bins = rng.integers(0, k, (5, H, N)).astype(np.int32)
    f = jax.jit(P.sequence_returns, static_argnums=(0, 1))(cfg, m, p, jnp.asarray(obs),
                                                         jnp.asarray(bins), jax.random.key(0))
    ref = [np_rollout_return(p, k, obs, b, 0.98, kind == "qt-tdm") for b in bins]
    np.testing.assert_allclose(f, ref, rtol=1e-5, atol=1e-5)


def test_the_terminal_value_is_the_greedy_prefixs_even_when_proposals_take_random_bins():
    """V(s_H) is the QT's value at its own greedy prefix (no random bins) however many random
    bins the QT-sampled proposals take (`planner.qt_random_prob`): here the value depends on the
    bins the QT chose, so a random prefix would change F."""
    k, gain = 16, 10.0
    base = models_for(k)

    def greedy(p, s, key, random_prob):  # the value of the bins actually chosen
        b, _ = base.greedy(p, s, key, random_prob)
        return b, gain * jnp.sum(-1.0 + 2.0 * b.astype(jnp.float32) / (k - 1), -1)

    m = dataclasses.replace(base, greedy=greedy)
    cfg = config("qt-tdm", k, qt_random_prob=0.9)
    rng = np.random.default_rng(4)
    p = make_params(rng.uniform(-0.5, 0.5, (H, N)), pol_bias=rng.uniform(-0.9, 0.9, N))
    obs = rng.uniform(-1, 1, N).astype(np.float32)
    bins = rng.integers(0, k, (5, H, N)).astype(np.int32)
    f = jax.jit(P.sequence_returns, static_argnums=(0, 1))(cfg, m, p, jnp.asarray(obs),
                                                         jnp.asarray(bins), jax.random.key(0))
    # pol_gain 0: the greedy bins are the nearest bins of pol_bias whatever the state
    greedy_bins = np.floor((np.asarray(p["pol_bias"], np.float64) + 1) * (k - 1) / 2 + 0.5)
    value = gain * np.sum(np_from_bins(greedy_bins, k))
    ref = [np_rollout_return(p, k, obs, b, 0.98, False) + 0.98 ** H * value for b in bins]
    np.testing.assert_allclose(f, ref, rtol=1e-5, atol=1e-5)


def test_update_distribution_matches_numpy_eq11():
    rng = np.random.default_rng(2)
    values = rng.uniform(-1, 1, (40, H, 2)).astype(np.float32)
    values[:, 0, 0] = 0.3  # a dimension with no spread: std clamped up to min_std
    scores = rng.normal(0, 3, 40).astype(np.float32)
    k, tau, lo, hi = 10, 0.5, 0.05, 0.4
    mean, std, idx, log_w = P.update_distribution(jnp.asarray(values), jnp.asarray(scores), k, tau,
                                                  lo, hi)
    order = np.argsort(-scores)[:k]
    elites, fs = values[order].astype(np.float64), scores[order].astype(np.float64)
    w = np.exp(tau * fs)  # eq. 11 as written (no shift): the normalised weights are the same
    w /= w.sum()
    mu = np.einsum("k,khn->hn", w, elites)
    sd = np.clip(np.sqrt(np.einsum("k,khn->hn", w, (elites - mu) ** 2)), lo, hi)
    np.testing.assert_array_equal(idx, order)
    np.testing.assert_allclose(mean, mu, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(std, sd, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_w, tau * (fs - fs.max()), rtol=1e-5, atol=1e-6)
    assert float(std[0, 0]) == pytest.approx(lo) and np.isclose(np.asarray(std), hi).any()


def test_sample_sequences_shapes_keys_and_clipping():
    mean, std = jnp.full((H, N), 0.9), jnp.full((H, N), 2.0)
    sample = jax.jit(P.sample_sequences, static_argnums=(3, 4))
    a, b, c = (sample(jax.random.key(i), mean, std, 300, 32) for i in (0, 0, 1))
    assert a.shape == (300, H, N) and a.dtype == jnp.int32
    np.testing.assert_array_equal(a, b)
    assert np.mean(np.asarray(a) != np.asarray(c)) > 0.5
    # Clipping to [-1, 1] before discretising puts about P(0.9 + 2 eps > 1) ~ 48% on the top bin.
    assert int(a.min()) >= 0 and int(a.max()) == 31
    assert 0.42 < np.mean(np.asarray(a) == 31) < 0.54


def test_sample_sequences_follow_each_cells_own_clipped_normal():
    """Each (t, n) cell's bins against the exact mass of N(mean, std^2) between bin boundaries
    (clipping to [-1, 1] sends the tails to the two end bins), and cells drawn independently."""
    k, j = 8, 6000
    rng = np.random.default_rng(4)
    mean = rng.uniform(-1.2, 1.2, (H, N)).astype(np.float32)
    std = rng.uniform(0.05, 1.5, (H, N)).astype(np.float32)
    std[0, 0], mean[0, 0] = 1e-4, -1 + 2 * 3 / (k - 1) + 0.01  # all of it in bin 3
    a = np.asarray(jax.jit(P.sample_sequences, static_argnums=(3, 4))(
        jax.random.key(7), jnp.asarray(mean), jnp.asarray(std), j, k))
    edges = -1 + 2 * (np.arange(k - 1) + 0.5) / (k - 1)  # halfway between bin values
    cdf = np.vectorize(lambda x: 0.5 * (1 + math.erf(x / math.sqrt(2))))
    for t in range(H):
        for n in range(N):
            c = np.concatenate([[0.0], cdf((edges - mean[t, n]) / std[t, n]), [1.0]])
            p = np.diff(c)
            freq = np.bincount(a[:, t, n], minlength=k) / j
            bound = 5 * np.sqrt(p * (1 - p) / j) + 2 / j  # + 2 counts: bins of mass ~1e-6
            assert (np.abs(freq - p) <= bound).all(), (t, n, freq, p)
    assert (a[:, 0, 0] == 3).all()
    flat = a.reshape(j, -1).astype(np.float64)
    flat = flat[:, flat.std(axis=0) > 0]  # a cell always in one bin (cell 0, 0) has no correlation
    corr = np.corrcoef(flat, rowvar=False)
    assert np.abs(corr - np.eye(len(corr))).max() < 0.08


def test_random_action_uniform_bins():
    a = P.random_action(jax.random.key(0), 12000, 4)
    assert a.shape == (12000,) and a.dtype == jnp.int32
    freq = np.bincount(np.asarray(a).ravel(), minlength=4) / a.size
    np.testing.assert_allclose(freq, 0.25, atol=0.02)


def test_init_state():
    cfg = config("qt-tdm", horizon=5)
    s = P.init_state(cfg, 4)
    assert s.mean.shape == (5, 4) and s.mean.dtype == jnp.float32 and not s.mean.any()


# ---------------------------------------------------------------------------------------------
# QT-sampled sequences.


def test_qt_sequences_equal_greedy_rolled_through_tdm():
    k = 32
    cfg = config("qt-tdm", k, num_qt_samples=5)
    m = models_for(k)
    rng = np.random.default_rng(3)
    p = make_params(rng.uniform(-0.5, 0.5, (H, N)), state_cost=0.2, gain=0.4,
                    pol_bias=rng.uniform(-0.6, 0.6, N), pol_gain=-0.7, goal=rng.uniform(-1, 1, N),
                    vw=1.5)
    obs = rng.uniform(-1, 1, N).astype(np.float32)
    qt_sequences = jax.jit(P.qt_sequences, static_argnums=(0, 1, 5))
    bins, f = qt_sequences(cfg, m, p, jnp.asarray(obs), jax.random.key(0), 0.0)

    # Reference: a Python loop calling the models one step at a time, and a numpy policy.
    s, cache, ref = jnp.asarray(obs)[None], m.rollout_init(p, 1, H), []
    sn = obs.astype(np.float64)
    for t in range(H):
        b, _ = m.greedy(p, s, jax.random.key(t), 0.0)
        s, _, cache = m.rollout_step(p, cache, s, b)
        b_np = np_to_bins(np.asarray(p["pol_bias"]) + float(p["pol_gain"]) * sn, k)
        np.testing.assert_array_equal(b[0], b_np)
        sn = sn + float(p["gain"]) * np_from_bins(b_np, k)
        ref.append(b_np)
    ref = np.stack(ref)
    assert bins.shape == (5, H, N) and bins.dtype == jnp.int32
    for j in range(5):
        np.testing.assert_array_equal(bins[j], ref)
    np.testing.assert_allclose(f, np_rollout_return(p, k, obs, ref, 0.98, True), rtol=1e-5)

    # With random bins switched on, the sequences differ from the greedy ones (and each other).
    noisy, _ = qt_sequences(cfg, m, p, jnp.asarray(obs), jax.random.key(0), 0.5)
    assert np.mean(np.asarray(noisy) != ref[None]) > 0.2
    assert len({np.asarray(noisy[j]).tobytes() for j in range(5)}) > 1


def test_qt_sequences_compete_in_top_k():
    """A greedy QT that already knows the optimum: with the Gaussian pinned at 0 (tiny std, one
    iteration), only "qt-tdm" (which adds the J_QT QT-sampled sequences) reaches the target."""
    k = 33
    p = make_params(np.full((H, N), 0.75), pol_bias=np.full(N, 0.75))  # 0.75 is bin 28 of 33
    ps, obs = P.init_state(TINY_STD["tdm"], N), jnp.zeros(N)
    a, _, info = P.act(TINY_STD["qt-tdm"], models_for(k), p, ps, obs, jax.random.key(0), False)
    np.testing.assert_array_equal(a, np.full(N, 28))
    assert float(info["qt_elite_frac"]) == pytest.approx(24 / 64)
    np.testing.assert_allclose(info["elite_return"], 0.0, atol=1e-6)
    a, _, info = P.act(TINY_STD["tdm"], models_for(k), p, ps, obs, jax.random.key(0), False)
    np.testing.assert_array_equal(a, np.full(N, 16))  # bin 16 is 0, the warm start
    assert float(info["qt_elite_frac"]) == 0.0


# ---------------------------------------------------------------------------------------------
# Whole decisions.


def test_converges_to_best_sequence_within_one_bin():
    """r_t = -||a_t - a*_t||^2 with an interior target per step: paper sizes (J=512, top-64,
    tau 0.5, sigma from 2 down to 0.05) with 12 iterations. The fitted plan converges to a* within
    half a bin (seen through the warm start, which holds a*_1, a*_2 and 0); the executed action,
    one elite drawn by weight, is within one bin of a*_0 almost everywhere (the elites keep a
    spread of about min_std = 0.8 bins)."""
    k = 32
    rng = np.random.default_rng(0)
    target_bins = rng.integers(k // 5, 4 * k // 5, size=(H, N))
    target = np_from_bins(target_bins, k)
    a, ps, info = over_keys(BIG_TDM, False)(make_params(target), P.init_state(BIG_TDM, N),
                                            jnp.zeros(N), keys(8))
    err = np.abs(np.asarray(a) - target_bins[0])
    assert err.max() <= 2 and np.mean(err <= 1) >= 0.9, err
    np.testing.assert_allclose(ps.mean[:, :-1], np.broadcast_to(target[1:], (8, H - 1, N)),
                               atol=0.5 * 2 / (k - 1))
    np.testing.assert_array_equal(ps.mean[:, -1], 0.0)
    assert np.all(np.asarray(info["std_mean"]) < 0.07)
    # F of the executed elite: its first step's term alone bounds it above, and a sequence within
    # two bins of a* everywhere (width 2/31) keeps it above -H N (2 width)^2
    first = -np.sum((np_from_bins(np.asarray(a), k) - target[0]) ** 2, axis=-1)
    f = np.asarray(info["elite_return"])
    assert np.all(f <= first + 1e-6) and np.all(f >= -H * N * (4 / (k - 1)) ** 2), (f, first)


def test_terminal_value_changes_choice_as_eq10():
    """Integrator s_{t+1} = s_t + a_t from 0, r_t = -c ||a_t||^2, V(s) = -w ||s - g||^2.
    Without V ("tdm") the optimum is a_t = 0. With it, per dimension, minimising
    sum_t c gamma^t a_t^2 + gamma^H w (sum_t a_t - g)^2 gives a_t = lam / gamma^t with
    lam = gamma^H w g / (c + gamma^H w sum_t gamma^-t)."""
    k, gamma, c, w, g = 32, 0.98, 0.1, 0.3, 2.4
    width = 2 / (k - 1)
    lam = gamma**H * w * g / (c + gamma**H * w * sum(gamma**-t for t in range(H)))
    assert lam > 0.7  # far from the myopic 0
    p = make_params(np.zeros((H, N)), scale=c, goal=np.full(N, g), vw=w)
    ps = P.init_state(BIG_TDM, N)
    a, new, _ = over_keys(BIG_QTTDM, False)(p, ps, jnp.zeros(N), keys(8))
    # The fitted plan is within a bin of the optimum; drawing one elite to execute (Algorithm 2)
    # adds a few bins of spread along the flat direction (a_0 against a_1, a_2) - still 8 bins
    # or more from the other agent's choice.
    np.testing.assert_allclose(new.mean[:, 0], lam / gamma, atol=1.5 * width)  # next optimum
    np.testing.assert_allclose(np_from_bins(np.asarray(a), k), lam, atol=3 * width)
    a, new, _ = over_keys(BIG_TDM, False)(p, ps, jnp.zeros(N), keys(8))
    np.testing.assert_allclose(new.mean[:, 0], 0.0, atol=1.5 * width)
    np.testing.assert_allclose(np_from_bins(np.asarray(a), k), 0.0, atol=2.6 * width)


def test_executed_elite_is_drawn_by_weight():
    """Two groups of identical candidates: the 512 pinned Gaussian samples (all 0, return F_g)
    and the 24 QT sequences (the target, return 0). The top-64 are the 24 QT ones and 40 Gaussian
    ones, so a QT one is executed with probability 24 / (24 + 40 exp(tau F_g)); F_g is set to
    make that 2/3 (uniform weights would give 3/8, the argmax 1)."""
    gamma, tau = 0.98, 0.5  # K = 33 (TINY_STD)
    target = 0.25  # bin 20 of 33; the Gaussian sits at bin 16 (0)
    per_unit = sum(gamma**t for t in range(H)) * N * target**2
    scale = -np.log(0.3) / tau / per_unit  # exp(tau F_g) = 0.3
    p = make_params(np.full((H, N), target), scale=scale, pol_bias=np.full(N, target))
    a, _, info = over_keys(TINY_STD["qt-tdm"], False)(p, P.init_state(TINY_STD["qt-tdm"], N),
                                                       jnp.zeros(N), keys(400))
    qt = np.all(a == 20, axis=1)
    assert np.all(qt | np.all(a == 16, axis=1))
    np.testing.assert_allclose(info["elite_return"], np.where(qt, 0.0, -scale * per_unit),
                               atol=1e-5)
    assert abs(qt.mean() - 2 / 3) < 0.08, qt.mean()  # sd 0.024


def test_warm_start_is_the_sampling_centre_and_is_shifted():
    """With sigma fixed tiny, every Gaussian sample is the warm start's bins: the executed action
    is to_bins(mean[0]), the new warm start is [from_bins(to_bins(mean[1:])), 0], and the reported
    return is that sequence's eq. 10 value (the QT-sampled ones score worse here)."""
    k = 33
    rng = np.random.default_rng(4)
    seq = rng.integers(0, k, (H, N))
    mean = np_from_bins(seq, k) + rng.uniform(-0.01, 0.01, (H, N))
    p = make_params(np_from_bins(seq, k), goal=np.ones(N), vw=0.05, state_cost=0.1,
                    pol_bias=-np_from_bins(seq[0], k))
    obs = rng.uniform(-1, 1, N).astype(np.float32)
    ps = P.PlannerState(mean=jnp.asarray(mean, jnp.float32))
    a, new, info = P.act(TINY_STD["qt-tdm"], models_for(k), p, ps, jnp.asarray(obs),
                         jax.random.key(0), False)
    np.testing.assert_array_equal(a, seq[0])
    want = np.concatenate([np_from_bins(seq[1:], k), np.zeros((1, N))])
    np.testing.assert_allclose(new.mean, want, atol=1e-6)
    np.testing.assert_allclose(info["elite_return"], np_rollout_return(p, k, obs, seq, 0.98, True),
                               rtol=1e-5)
    np.testing.assert_allclose(info["std_mean"], 1e-3, rtol=1e-5)
    assert float(info["qt_elite_frac"]) == 0.0


def _small_lanes():
    rng = np.random.default_rng(5)
    lanes = [make_params(rng.uniform(-0.8, 0.8, (H, N)), state_cost=0.1, gain=0.5,
                         pol_bias=rng.uniform(-0.5, 0.5, N), pol_gain=0.3,
                         goal=rng.uniform(-1, 1, N), vw=1.0) for _ in range(3)]
    obs = jnp.asarray(rng.uniform(-1, 1, (3, N)), jnp.float32)
    mean = jnp.asarray(rng.uniform(-0.5, 0.5, (3, H, N)), jnp.float32)
    return lanes, obs, mean


def test_vmapped_planner_equals_per_agent():
    cfg, m = SMALL_QTTDM, models_for(32)
    lanes, obs, mean = _small_lanes()
    params = jax.tree.map(lambda *x: jnp.stack(x), *lanes)
    ks = keys(3, seed=7)
    batched = jax.jit(jax.vmap(lambda p, s, o, kk: P.act(cfg, m, p, s, o, kk, True)))
    a, ps, info = batched(params, P.PlannerState(mean=mean), obs, ks)
    for i in range(3):
        a_i, ps_i, info_i = P.act(cfg, m, lanes[i], P.PlannerState(mean=mean[i]), obs[i], ks[i],
                                  True)
        np.testing.assert_array_equal(a[i], a_i)
        np.testing.assert_allclose(ps.mean[i], ps_i.mean, atol=1e-6)
        for name in info_i:
            np.testing.assert_allclose(info[name][i], info_i[name], rtol=1e-5, atol=1e-6)
    assert len({np.asarray(a[i]).tobytes() for i in range(3)}) == 3


def test_same_key_same_decision_different_keys_differ():
    cfg, m = SMALL_QTTDM, models_for(32)
    lanes, obs, mean = _small_lanes()
    ps = P.PlannerState(mean=mean[0])
    one = P.act(cfg, m, lanes[0], ps, obs[0], jax.random.key(3), True)
    two = P.act(cfg, m, lanes[0], ps, obs[0], jax.random.key(3), True)
    for x, y in zip(jax.tree.leaves(one), jax.tree.leaves(two)):
        np.testing.assert_array_equal(x, y)
    # A flat reward and no value: every sequence ties, so the executed action is whichever
    # elite the key drew, and different keys must give different actions and plans.
    flat = make_params(scale=0.0)
    outs = [P.act(cfg, m, flat, ps, obs[0], kk, True) for kk in keys(4)]
    assert len({np.asarray(o[0]).tobytes() for o in outs}) == 4
    assert len({np.asarray(o[1].mean).tobytes() for o in outs}) == 4


def test_explore_replaces_dims_at_explore_prob():
    """With "tdm" the plan itself does not depend on `explore`, so explore=True vs False under the
    same key differ only by the per-dimension random bins: rate p (1 - 1/K)."""
    k, lanes = 32, 600
    cfg = config("tdm", k, num_samples=32, num_elites=4, iterations=1)
    args = (make_params(np.full((H, N), 0.3)), P.init_state(cfg, N), jnp.zeros(N), keys(lanes))
    (a0, s0, _), (a1, s1, _) = over_keys(cfg, False)(*args), over_keys(cfg, True)(*args)
    np.testing.assert_array_equal(s0.mean, s1.mean)
    changed = np.asarray(a0) != np.asarray(a1)
    want = cfg.planner.explore_prob * (1 - 1 / k)  # sd ~ 0.005 over 3600 dims
    assert abs(changed.mean() - want) < 0.025, (changed.mean(), want)


def test_evaluation_keeps_the_qt_proposals_random():
    """The J_QT QT-sampled sequences are proposals, as the Gaussian samples are: in evaluation
    too they carry planner.qt_random_prob's random bins (as the authors' evaluation does), so the
    plan does not depend on `explore`. Without them, a QT whose greedy sequence is the best would
    propose J_QT copies of it, which would fill J_QT of the final top-k."""
    cfg = SMALL_QTTDM  # 64 Gaussian and 8 QT-sampled sequences, top 16
    params = make_params(np.full((H, N), 0.5), pol_bias=np.full(N, 0.5))
    args = (params, P.init_state(cfg, N), jnp.zeros(N), keys(8))
    (_, s0, i0), (_, s1, i1) = over_keys(cfg, False)(*args), over_keys(cfg, True)(*args)
    np.testing.assert_array_equal(s0.mean, s1.mean)
    np.testing.assert_array_equal(i0["qt_elite_frac"], i1["qt_elite_frac"])
    copies = cfg.planner.num_qt_samples / cfg.planner.num_elites
    assert np.mean(i0["qt_elite_frac"]) < copies, i0["qt_elite_frac"]


def test_explore_bins_are_uniform():
    """The replacement bins themselves: with probability 1 every one is replaced, uniformly over
    all K bins (a chi-square test at the 0.1% level); with probability 0 none is."""
    k, n = 32, 32000
    bins = jnp.zeros((n,), jnp.int32)
    out = np.asarray(jax.jit(lambda kk: P._explore(kk, bins, 1.0, k))(jax.random.key(0)))
    hist = np.bincount(out, minlength=k)
    chi2 = np.sum((hist - n / k) ** 2 / (n / k))
    assert len(hist) == k and chi2 < 61.1  # 0.999 quantile of chi-square with 31 dof
    same = jax.jit(lambda kk: P._explore(kk, bins + 5, 0.0, k))(jax.random.key(1))
    np.testing.assert_array_equal(same, 5)


def test_qt_agent_acts_greedily():
    k = 32
    cfg = config("qt", k)
    m = models_for(k)
    rng = np.random.default_rng(6)
    p = make_params(pol_bias=rng.uniform(-0.7, 0.7, N), pol_gain=0.5, goal=np.ones(N), vw=1.0)
    obs = rng.uniform(-1, 1, N).astype(np.float32)
    ps = P.init_state(cfg, N)
    a, new, info = P.act(cfg, m, p, ps, jnp.asarray(obs), jax.random.key(0), False)
    np.testing.assert_array_equal(a, np_to_bins(np.asarray(p["pol_bias"]) + 0.5 * obs, k))
    np.testing.assert_allclose(info["value"], -np.sum((obs - 1.0) ** 2), rtol=1e-5)
    np.testing.assert_array_equal(new.mean, ps.mean)
    a1, _, _ = over_keys(cfg, True)(p, ps, jnp.asarray(obs), keys(600))
    rate = np.mean(np.asarray(a1) != np.asarray(a)[None])
    assert abs(rate - cfg.planner.explore_prob * (1 - 1 / k)) < 0.025


def test_non_finite_returns_are_never_chosen():
    """A model that predicts NaN rewards whenever a^1 > 0 (the QT's own proposals included): the
    plan avoids that half-space and its warm start and metrics stay finite; it still presses
    towards the best admissible a^1, the bin just below 0 (bin 15 of 32)."""
    k = 32
    p = make_params(np.full((H, N), 0.8), nan_above=0.0, pol_bias=np.full(N, 0.8))
    a, ps, info = over_keys(BIG_QTTDM, False)(p, P.init_state(BIG_QTTDM, N), jnp.zeros(N), keys(8))
    a = np.asarray(a)
    assert np.all(a[:, 0] <= 15) and np.median(a[:, 0]) >= 13, a[:, 0]
    assert np.all(np.asarray(ps.mean[:, 0, 0]) <= 0.0)
    # Half the samples are wasted on NaN, so the other dimensions are only roughly at 0.8.
    assert np.mean(np.abs(np_from_bins(a[:, 1:], k) - 0.8)) < 0.15
    assert np.all(np.isfinite(np.asarray(ps.mean)))
    assert all(np.all(np.isfinite(np.asarray(v))) for v in info.values())


# ---------------------------------------------------------------------------------------------
# Input validation.


@pytest.mark.parametrize(
    "case, words",
    [
        ("num_bins", ["models.num_bins=16", "agent.num_bins=32"]),
        ("horizon", ["pstate.mean", "planner.horizon=3"]),
        ("elites", ["planner.num_elites=32", "integers <= 16"]),
        ("greedy", ["models.greedy", "qt-tdm"]),
        ("explore", ["explore", "True or False"]),
        ("obs", ["obs", "[M]"]),
        ("rollout_shape", ["models.rollout reward", "expected (16, 3)"]),
    ],
)
def test_bad_input_raises_clear_value_error(case, words):
    cfg, m, ps, obs, explore = config("qt-tdm"), models_for(32), P.init_state(config(), N), \
        jnp.zeros(N), False
    with pytest.raises(ValueError) as err:  # the elites: already when the config is built
        if case == "num_bins":
            m = models_for(16)
        elif case == "horizon":
            ps = P.init_state(config(horizon=4), N)
        elif case == "elites":
            cfg = config("tdm", num_samples=16, num_qt_samples=24, num_elites=32)
        elif case == "greedy":
            m = dataclasses.replace(m, greedy=None)
        elif case == "explore":
            explore = "yes"
        elif case == "obs":
            obs = jnp.zeros((2, N))
        elif case == "rollout_shape":
            cfg = config("tdm", num_samples=16, num_elites=4)
            m = dataclasses.replace(m, rollout=lambda p, s, b: (jnp.zeros(b.shape[:2] + (N,)),
                                                                jnp.zeros(b.shape[:1])))
        P.act(cfg, m, make_params(), ps, obs, jax.random.key(0), explore)
    for w in words:
        assert w in str(err.value), (w, str(err.value))


def _halve_and_shift(p, obs):
    return (obs - 0.5) * 2.0


@pytest.mark.parametrize("kind", ["qt", "qt-tdm"])
def test_normalize_is_what_the_models_see_of_the_observation(kind):
    """With `Models.normalize`, a decision equals the one made without it on the normalised
    observation (imagined states are not normalised again)."""
    k = 32
    cfg = SMALL_QTTDM if kind == "qt-tdm" else config("qt", k)
    plain = models_for(k)
    normed = dataclasses.replace(plain, normalize=_halve_and_shift)
    rng = np.random.default_rng(8)
    p = make_params(target=rng.uniform(-1, 1, (H, N)), pol_bias=rng.uniform(-0.5, 0.5, N),
                    pol_gain=0.3, goal=np.ones(N), vw=0.5, state_cost=0.1)
    obs = rng.uniform(-1, 1, N).astype(np.float32)
    ps = P.init_state(cfg, N)
    key = jax.random.key(3)
    a, s, _ = P.act(cfg, normed, p, ps, jnp.asarray(obs), key, False)
    b, t, _ = P.act(cfg, plain, p, ps, jnp.asarray((obs - 0.5) * 2.0), key, False)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(s.mean, t.mean)
    c, _, _ = P.act(cfg, plain, p, ps, jnp.asarray(obs), key, False)
    assert kind == "qt-tdm" or not np.array_equal(a, c)  # the greedy QT here depends on obs


def test_epsilon_schedule_values():
    cfg = make_config("walker-walk", "qt")  # 1.0 -> 0.01 over the first half of the decisions
    eps = [float(P.epsilon(cfg, d, 1000)) for d in (0, 100, 250, 499, 500, 900)]
    np.testing.assert_allclose(eps, [1.0, 1.0 - 0.99 * 0.2, 1.0 - 0.99 * 0.5,
                                     1.0 - 0.99 * 0.998, 0.01, 0.01], rtol=1e-5)
    assert float(P.epsilon(make_config("walker-walk"), 0, 1000)) == 0.0  # off for planners


def test_epsilon_greedy_replaces_whole_actions_at_its_rate():
    greedy = jnp.full((6,), 7, jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    draw = jax.jit(jax.vmap(lambda k, e: P.epsilon_greedy(k, greedy, e, 256), (0, None)))
    for eps in (0.0, 0.3, 1.0):
        a = np.asarray(draw(keys, jnp.float32(eps)))
        replaced = np.any(a != 7, axis=1)
        assert abs(replaced.mean() - eps) < 0.03
        # a replaced action is random in every dimension, not in one
        if eps > 0:
            assert np.mean(a[replaced] != 7) > 0.95
