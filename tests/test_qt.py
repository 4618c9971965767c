"""qt (eq. 1, 2, 4, 9): Q-values, greedy decoding, per-dimension Bellman targets, loss, EMA.

References: a plain numpy forward written from the paper's description (state token, one
embedding table per action dimension, positions, test_gpt's numpy GPT, two ReLU Q heads),
brute-force enumeration of all K^N actions, plain Python loops written from eq. 2 and the
smooth-L1 definition, hand parameter counts, and a bandit with a known optimum.
"""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from qttdm_jax import qt
from qttdm_jax.config import QTConfig, make_config
from helpers import numpy_gpt, random_params as _random_params

CFG = QTConfig(n_layer=1, n_head=2, d_model=16, embd_pdrop=0.0, attn_pdrop=0.0, resid_pdrop=0.0)
SPEC = qt.QTSpec(CFG, obs_size=3, action_size=3, num_bins=5, discount=0.9)

q_values = jax.jit(qt.q_values, static_argnums=0, static_argnames="train")
greedy = jax.jit(qt.greedy, static_argnums=0)
td_targets = jax.jit(qt.td_targets, static_argnums=0)
loss = jax.jit(qt.loss, static_argnums=0)


def random_params(spec, seed=0, scale=0.5):
    return _random_params(qt.init, spec, seed, scale)


@jax.jit
def greedy_by_recompute(params, obs):
    """Reference for the cached decoding: q_values over the prefix chosen so far, dimension by
    dimension (token i of q_values reads only a^{1:i})."""
    chosen = jnp.zeros((obs.shape[0], SPEC.action_size), jnp.int32)
    for i in range(SPEC.action_size):
        q = qt.q_values(SPEC, params, obs, chosen).mean(0)[:, i]
        chosen = chosen.at[:, i].set(q.argmax(-1).astype(jnp.int32))
    return chosen, q.max(-1)


def batch_for(spec, B, n, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.standard_normal(s).astype(np.float32)  # noqa: E731
    return {"obs": f(B, spec.obs_size), "action_bins": rng.integers(0, spec.num_bins, (B, spec.action_size)).astype(np.int32),
            "rewards": f(B, n), "discount": rng.uniform(0, 1, B).astype(np.float32),
            "next_obs": f(B, spec.obs_size), "mc_return": f(B)}


# ----------------------------------------------------------------------------- init and sizes

def test_init_zeros_and_counts():
    p = jax.jit(qt.init, static_argnums=0)(SPEC, jax.random.key(0))
    assert p["action_emb"].shape == (2, 5, 16) and not np.any(np.asarray(p["action_emb"]))
    h = p["heads"]
    assert not np.any(np.asarray(h["w2"])) and not np.any(np.asarray(h["b2"]))
    assert np.std(np.asarray(h["w1"])) > 0.01 and not np.any(np.asarray(h["b1"]))
    # hand count: M=3, N=3 (tokens), K=5, D=16, 1 layer, 2 heads 16-16-5
    layer = 4 * 16 + (16 * 48 + 48) + (16 * 16 + 16) + (16 * 64 + 64) + (64 * 16 + 16)
    heads = 2 * ((16 * 16 + 16) + (16 * 5 + 5))
    expected = (3 * 16 + 16) + 2 * 5 * 16 + 3 * 16 + layer + 2 * 16 + heads
    assert sum(x.size for x in jax.tree.leaves(p)) == expected
    # the walker QT: D=128, 2 layers, K=256, N=6, M=24
    spec = qt.QTSpec.from_config(make_config("walker-walk"), 24, 6)
    D, K = 128, 256
    layer = 4 * D + (D * 3 * D + 3 * D) + (D * D + D) + (D * 4 * D + 4 * D) + (4 * D * D + D)
    expected = ((24 * D + D) + 5 * K * D + 6 * D + 2 * layer + 2 * D
                + 2 * ((D * D + D) + (D * K + K)))
    shapes = jax.eval_shape(lambda k: qt.init(spec, k), jax.random.key(0))
    assert sum(x.size for x in jax.tree.leaves(shapes)) == expected == 663_680
    assert spec.discount == 0.98 and spec.gpt_spec.max_len == 6


# ----------------------------------------------------------------------------- Q-values

def test_q_values_are_autoregressive():
    params = random_params(SPEC)
    b = batch_for(SPEC, 1, 1)
    obs = np.repeat(b["obs"], 4, 0)
    bins = np.repeat(b["action_bins"], 4, 0)
    for j in range(3):  # sequence j+1 changes a^{j+1} (0-based column j)
        bins[j + 1, j] = (bins[j + 1, j] + 1) % 5
    q = np.asarray(q_values(SPEC, params, obs, bins))
    assert q.shape == (2, 4, 3, 5)
    for j in range(3):
        # token i sees a^{1:i}: changing a^{j+1} leaves tokens 0..j as they were
        np.testing.assert_allclose(q[:, j + 1, :j + 1], q[:, 0, :j + 1], atol=1e-6)
        if j + 1 < 3:
            assert np.abs(q[:, j + 1, j + 1] - q[:, 0, j + 1]).max() > 1e-4
    # a^N is never an input
    np.testing.assert_allclose(q[:, 3], q[:, 0], atol=1e-6)


def numpy_q_values(cfg, num_bins, params, obs, action_bins):
    """Both heads' Q in float64 numpy, written from the paper (Sec. III-A, Fig. 2b, Sec. V's
    heads): N tokens `[s, a^1..a^{N-1}]` (a^N is never an input), s a learned Linear of the
    state and a^i the row of its bin in dimension i's OWN table (`action_emb[i-1]`), learned
    positions from 0, no input LayerNorm, the minGPT trunk, then per head
    `Linear(D, D) - ReLU - Linear(D, K)` on every token: token i gives Q over the bins of
    dimension i+1. `obs [B, M]`, `action_bins [B, N]` -> `[2, B, N, K]`."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
    obs = np.asarray(obs, np.float64)
    B, N = action_bins.shape
    x = np.zeros((B, N, cfg.d_model))
    for b in range(B):
        x[b, 0] = obs[b] @ p["obs_emb"]["w"] + p["obs_emb"]["b"]
        for i in range(1, N):  # token i embeds a^i (1-based) with table i
            x[b, i] = p["action_emb"][i - 1, action_bins[b, i - 1]]
    trunk = SimpleNamespace(n_layer=cfg.n_layer, n_head=cfg.n_head,
                            head_dim=cfg.d_model // cfg.n_head, input_ln=False)
    h = numpy_gpt(trunk, p["gpt"], x)
    hp = p["heads"]
    q = np.zeros((2, B, N, num_bins))
    for head in range(2):
        z = np.maximum(h @ hp["w1"][head] + hp["b1"][head], 0.0)
        q[head] = z @ hp["w2"][head] + hp["b2"][head]
    return q


def test_q_values_match_a_numpy_reference():
    """q_values against `numpy_q_values` at a small spec whose every parameter (the
    zero-initialised tables and last layers, LayerNorms included) is random. greedy is pinned to
    q_values by the brute-force and recompute tests below."""
    cfg = QTConfig(n_layer=2, n_head=2, d_model=16, embd_pdrop=0.0, attn_pdrop=0.0,
                   resid_pdrop=0.0)
    spec = qt.QTSpec(cfg, obs_size=4, action_size=3, num_bins=6, discount=0.9)
    params = random_params(spec, 11)
    # the reference reads every leaf: nothing of the model goes unchecked
    assert set(params) == {"obs_emb", "action_emb", "gpt", "heads"}
    assert set(params["gpt"]) == {"pos", "blocks", "ln_f"}
    assert set(params["gpt"]["blocks"]) == {"ln1", "qkv", "proj", "ln2", "fc", "out"}
    assert set(params["heads"]) == {"w1", "b1", "w2", "b2"}
    assert params["action_emb"].shape == (2, 6, 16) and params["gpt"]["pos"].shape == (3, 16)
    rng = np.random.default_rng(11)
    obs = rng.standard_normal((4, 4)).astype(np.float32)
    bins = rng.integers(0, 6, (4, 3)).astype(np.int32)
    got = np.asarray(q_values(spec, params, obs, bins))
    want = numpy_q_values(cfg, 6, params, obs, bins)
    assert got.shape == (2, 4, 3, 6) and got.dtype == np.float32
    assert np.abs(want).max() > 0.5 and np.abs(want[0] - want[1]).max() > 0.1  # heads differ
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_greedy_equals_brute_force_argmax():
    spec = qt.QTSpec(CFG, obs_size=3, action_size=2, num_bins=8, discount=0.9)
    params = random_params(spec, 1)
    B = 6
    obs = np.random.default_rng(1).standard_normal((B, 3)).astype(np.float32)
    grid = np.array([(a, b) for a in range(8) for b in range(8)], np.int32)  # all K^N actions
    q = np.asarray(q_values(spec, params, np.repeat(obs, 64, 0), np.tile(grid, (B, 1))))
    q = q.mean(0).reshape(B, 64, 2, 8)  # mean of the two heads, per (state, action)
    bins, value = (np.asarray(a) for a in greedy(spec, params, obs))
    for s in range(B):
        a1 = int(np.argmax(q[s, 0, 0]))  # Q_1 does not depend on the action
        row = [k for k in range(64) if grid[k, 0] == a1][0]
        a2 = int(np.argmax(q[s, row, 1]))
        assert (bins[s, 0], bins[s, 1]) == (a1, a2)
        np.testing.assert_allclose(value[s], q[s, row, 1].max(), rtol=1e-5, atol=1e-6)


def test_greedy_cache_and_recompute_agree_and_random_bins():
    params = random_params(SPEC, 2)
    obs = np.random.default_rng(2).standard_normal((2000, 3)).astype(np.float32)
    b_c, v_c = greedy(SPEC, params, obs)
    b_r, v_r = greedy_by_recompute(params, obs)
    np.testing.assert_array_equal(np.asarray(b_c), np.asarray(b_r))
    np.testing.assert_allclose(np.asarray(v_c), np.asarray(v_r), atol=1e-5)
    # random bins (random_prob traced: one compilation serves both probabilities)
    noisy = jax.jit(lambda p, o, k, r: qt.greedy(SPEC, p, o, key=k, random_prob=r))
    # random_prob = 1: uniform bins in every dimension
    b1, v1 = noisy(params, obs, jax.random.key(0), 1.0)
    counts = np.stack([np.bincount(np.asarray(b1)[:, i], minlength=5) for i in range(3)])
    assert np.all(np.abs(counts / 2000 - 0.2) < 0.04), counts
    # the value is Q_N's max given the prefix actually chosen, random or not
    q = np.asarray(q_values(SPEC, params, obs, np.asarray(b1))).mean(0)
    np.testing.assert_allclose(np.asarray(v1), q[:, -1].max(-1), rtol=1e-5, atol=1e-5)
    # random_prob = 0.5: the first dimension keeps the greedy bin w.p. 0.5 + 0.5/K
    b5, _ = noisy(params, obs, jax.random.key(1), 0.5)
    same = np.mean(np.asarray(b5)[:, 0] == np.asarray(b_c)[:, 0])
    assert abs(same - 0.6) < 0.05, same
    with pytest.raises(ValueError, match="key"):
        qt.greedy(SPEC, params, obs, random_prob=0.1)
    with pytest.raises(ValueError, match="random_prob"):
        qt.greedy(SPEC, params, obs, key=jax.random.key(0), random_prob=1.5)


# ----------------------------------------------------------------------------- targets and loss

@pytest.mark.parametrize("mc", [False, True])
def test_td_targets_equal_a_loop_over_eq2(mc):
    spec = qt.QTSpec(QTConfig(n_layer=1, n_head=2, d_model=16, mc_lower_bound=mc), 3, 3, 5, 0.9)
    target = random_params(spec, 3)
    batch = batch_for(spec, 5, 3, 4)  # n-step: 3 rewards
    got = np.asarray(td_targets(spec, target, batch))
    assert got.shape == (5, 3)
    for b in range(5):
        q = np.asarray(q_values(spec, target, batch["obs"][b:b + 1], batch["action_bins"][b:b + 1]))
        qbar = np.minimum(q[0, 0], q[1, 0])  # [N, K], min of the two EMA heads
        qn = np.asarray(q_values(spec, target, batch["next_obs"][b:b + 1],
                                 np.zeros((1, 3), np.int32)))
        qn_bar = np.minimum(qn[0, 0, 0], qn[1, 0, 0])  # Q_1 at s_{t+n}
        for i in range(3):
            if i < 2:  # eq. 2, i < N: the next dimension's max, same step, no discount
                want = qbar[i + 1].max()
            else:  # eq. 2, i = N: n-step discounted rewards + discount * max Q_1(s_{t+n})
                want = sum(0.9 ** k * batch["rewards"][b, k] for k in range(3))
                want += batch["discount"][b] * qn_bar.max()
            if mc:
                want = max(want, batch["mc_return"][b])
            np.testing.assert_allclose(got[b, i], want, rtol=1e-5, atol=1e-5)
    if mc:  # the bound binds somewhere in this batch, so the case is exercised
        assert np.any(got == batch["mc_return"][:, None])


def test_loss_is_smooth_l1_on_both_heads_with_conservative_term():
    spec = qt.QTSpec(QTConfig(n_layer=1, n_head=2, d_model=16, conservative_weight=0.3),
                     3, 3, 5, 0.9)
    params, target = random_params(spec, 5), random_params(spec, 6)
    batch = batch_for(spec, 6, 3, 7)
    batch["rewards"] *= 3.0  # errors on both sides of the Huber kink
    value, metrics = loss(spec, params, target, batch)
    tgt = np.asarray(td_targets(spec, target, batch))
    q = np.asarray(q_values(spec, params, batch["obs"], batch["action_bins"]), np.float64)
    td, cons, n = 0.0, 0.0, 0
    for h in range(2):
        for b in range(6):
            for i in range(3):
                taken = batch["action_bins"][b, i]
                e = q[h, b, i, taken] - tgt[b, i]
                td += 0.5 * e * e if abs(e) < 1 else abs(e) - 0.5
                cons += sum(q[h, b, i, k] ** 2 for k in range(5) if k != taken) / 4
                n += 1
    td, cons = td / n, cons / n
    np.testing.assert_allclose(float(metrics["td_loss"]), td, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["conservative"]), cons, rtol=1e-5)
    np.testing.assert_allclose(float(value), td + 0.3 * cons, rtol=1e-5)
    # no gradient reaches the target network
    g = jax.jit(jax.grad(lambda t: qt.loss(spec, params, t, batch)[0]))(target)
    assert all(not np.any(np.asarray(x)) for x in jax.tree.leaves(g))


def test_ema():
    t = {"a": np.array([1.0, 2.0], np.float32), "b": [np.array(4.0, np.float32)]}
    o = {"a": np.array([3.0, -2.0], np.float32), "b": [np.array(0.0, np.float32)]}
    out = qt.ema(t, o, 0.25)
    np.testing.assert_allclose(np.asarray(out["a"]), [1.5, 1.0])
    np.testing.assert_allclose(np.asarray(out["b"][0]), 3.0)


def test_vmapped_seed_stack_equals_per_seed_losses():
    spec = qt.QTSpec(QTConfig(n_layer=1, n_head=2, d_model=16, embd_pdrop=0.1, attn_pdrop=0.0,
                              resid_pdrop=0.0), 3, 3, 5, 0.9)
    on = [random_params(spec, s) for s in range(3)]
    tg = [random_params(spec, 10 + s) for s in range(3)]
    stack = lambda ps: jax.tree.map(lambda *a: np.stack(a), *ps)  # noqa: E731
    batch = batch_for(spec, 8, 3)
    keys = jax.random.split(jax.random.key(3), 3)
    f = lambda p, t, k: qt.loss(spec, p, t, batch, k)[0]  # noqa: E731
    vm = np.asarray(jax.jit(jax.vmap(f))(stack(on), stack(tg), keys))
    each = np.array([float(jax.jit(f)(on[i], tg[i], keys[i])) for i in range(3)])
    np.testing.assert_allclose(vm, each, rtol=1e-5)
    assert len(set(np.round(each, 4))) == 3


# ----------------------------------------------------------------------------- learning

def test_recovers_the_optimal_action_of_a_bandit():
    """One-step bandit, N=2, K=5, r = -(v1 - 0.5)^2 - (v2 + v1)^2 (v the bins' values), no
    bootstrap (discount 0): the per-dimension targets must carry the best a^2 back to a^1."""
    spec = qt.QTSpec(QTConfig(n_layer=1, n_head=2, d_model=32, embd_pdrop=0.0, attn_pdrop=0.0,
                              resid_pdrop=0.0), obs_size=2, action_size=2, num_bins=5,
                     discount=0.9)
    rng = np.random.default_rng(0)
    S, B = 400, 128
    bins = rng.integers(0, 5, (S, B, 2)).astype(np.int32)
    v = -1 + 2 * bins / 4
    data = {"obs": rng.standard_normal((S, B, 2)).astype(np.float32), "action_bins": bins,
            "rewards": (-(v[..., 0] - 0.5) ** 2 - (v[..., 1] + v[..., 0]) ** 2)[..., None]
            .astype(np.float32),
            "discount": np.zeros((S, B), np.float32),
            "next_obs": rng.standard_normal((S, B, 2)).astype(np.float32),
            "mc_return": np.zeros((S, B), np.float32)}
    opt = optax.adam(3e-3)

    @jax.jit
    def fit(params, data):
        def step(carry, batch):
            params, target, opt_state = carry
            g = jax.grad(lambda p: qt.loss(spec, p, target, batch)[0])(params)
            upd, opt_state = opt.update(g, opt_state)
            params = optax.apply_updates(params, upd)
            return (params, qt.ema(target, params, 0.1), opt_state), None

        return jax.lax.scan(step, (params, params, opt.init(params)), data)[0][0]

    params = fit(jax.jit(qt.init, static_argnums=0)(spec, jax.random.key(0)), data)
    obs = rng.standard_normal((64, 2)).astype(np.float32)
    chosen, value = greedy(spec, params, obs)
    assert np.all(np.asarray(chosen) == [3, 1]), np.asarray(chosen)[:8]
    assert np.all(np.abs(np.asarray(value)) < 0.05), np.asarray(value)[:8]  # optimum r = 0
