"""tdm (eq. 3, 8), its FLOP model and the describe command.

References: a plain numpy forward written from the paper's description (state token, one
embedding table per action dimension, positions and input LayerNorm, test_gpt's numpy GPT,
LeakyReLU heads at each step's last action token), hand-computed parameter and FLOP counts, exact
causality, the uncached recompute and teacher forcing for the cached rollout, a numpy eq. 8, a
known linear system, dm_control's and MetaWorld's own observation/action sizes, XLA's cost
analysis.
"""

import json
import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from experiments import describe
from qttdm_jax import flops, tdm
from qttdm_jax.config import TDMConfig, make_config
from helpers import numpy_gpt, random_params as _random_params

CFG = TDMConfig(n_layer=1, n_head=2, d_model=16, context_steps=4, head_hidden=16, head_layers=2,
                embd_pdrop=0.0, attn_pdrop=0.0, resid_pdrop=0.0, head_pdrop=0.0)
SPEC = tdm.TDMSpec(CFG, obs_size=3, action_size=2, num_bins=5)

forward = jax.jit(tdm.forward, static_argnums=0, static_argnames="train")
rollout = jax.jit(tdm.rollout, static_argnums=0, static_argnames="use_cache")
loss = jax.jit(tdm.loss, static_argnums=0)


def random_params(spec, seed=0, scale=0.3):
    return _random_params(tdm.init, spec, seed, scale)


def data(spec, B, T, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((B, T, spec.obs_size)).astype(np.float32)
    bins = rng.integers(0, spec.num_bins, (B, T, spec.action_size)).astype(np.int32)
    return obs, bins


# ----------------------------------------------------------------------------- init and sizes

def test_init_zero_tables_and_last_layers_and_counts():
    p = jax.jit(tdm.init, static_argnums=0)(SPEC, jax.random.key(0))
    assert p["action_emb"].shape == (2, 5, 16) and not np.any(np.asarray(p["action_emb"]))
    for head in ("state_head", "reward_head"):
        assert not np.any(np.asarray(p[head][-1]["w"])) and not np.any(np.asarray(p[head][-1]["b"]))
        assert np.std(np.asarray(p[head][0]["w"])) > 0.01  # hidden layers are N(0, 0.02)
    assert np.std(np.asarray(p["obs_emb"]["w"])) > 0.01
    # hand count, M=3, N=2, K=5, D=16, L=4 steps x 3 tokens, 1 layer, heads 16-16-16-out
    obs_emb = 3 * 16 + 16
    action_emb = 2 * 5 * 16
    pos, ln_in, ln_f = 12 * 16, 2 * 16, 2 * 16
    layer = 2 * 2 * 16 + (16 * 48 + 48) + (16 * 16 + 16) + (16 * 64 + 64) + (64 * 16 + 16)
    state_head = (16 * 16 + 16) + (16 * 16 + 16) + (16 * 3 + 3)
    reward_head = (16 * 16 + 16) + (16 * 16 + 16) + (16 * 1 + 1)
    expected = obs_emb + action_emb + pos + ln_in + layer + ln_f + state_head + reward_head
    assert sum(x.size for x in jax.tree.leaves(p)) == expected


def test_walker_parameter_count():
    spec = tdm.TDMSpec.from_config(make_config("walker-walk"), 24, 6)
    shapes = jax.eval_shape(lambda k: tdm.init(spec, k), jax.random.key(0))
    D, M, N, K = 256, 24, 6, 256
    layer = 4 * D + (D * 3 * D + 3 * D) + (D * D + D) + (D * 4 * D + 4 * D) + (4 * D * D + D)
    head_body = (D * 512 + 512) + 2 * (512 * 512 + 512)
    expected = ((M * D + D) + N * K * D + 20 * (N + 1) * D + 2 * D + 5 * layer + 2 * D
                + head_body + (512 * M + M) + head_body + (512 + 1))
    assert sum(x.size for x in jax.tree.leaves(shapes)) == expected == 5_711_897
    assert spec.tokens_per_step == 7 and spec.gpt_spec.max_len == 140


# ----------------------------------------------------------------------------- forward

def test_causality():
    params = random_params(SPEC)
    obs, bins = data(SPEC, 1, 4)
    obs = np.repeat(obs, 7, 0)
    bins = np.repeat(bins, 7, 0)
    # sequence 2t+1 changes s_{t+1}; sequence 2t+2 changes a_{t+1}^1 (t = 0, 1, 2); sequence 0 is
    # the original. Predictions of steps <= t must not move.
    for t in range(3):
        obs[2 * t + 1, t + 1] += 1.0
        bins[2 * t + 2, t + 1, 0] = (bins[2 * t + 2, t + 1, 0] + 1) % 5
    s, r = (np.asarray(a) for a in forward(SPEC, params, obs, bins))
    for t in range(3):
        for b in (2 * t + 1, 2 * t + 2):
            np.testing.assert_allclose(s[b, :t + 1], s[0, :t + 1], atol=1e-6)
            np.testing.assert_allclose(r[b, :t + 1], r[0, :t + 1], atol=1e-6)
            assert np.abs(s[b, t + 1] - s[0, t + 1]).min() > 0  # the changed step does move
    # the last action dimension is read: changing a_t^N changes step t's prediction
    bins2 = bins[:1].copy()
    bins2[0, 1, -1] = (bins2[0, 1, -1] + 1) % 5
    s2 = np.asarray(forward(SPEC, params, obs[:1], bins2)[0])
    np.testing.assert_allclose(s2[0, 0], s[0, 0], atol=1e-6)
    assert np.abs(s2[0, 1] - s[0, 1]).min() > 0


def numpy_forward(cfg, params, obs, action_bins):
    """TDM predictions in float64 numpy, written from the paper (Sec. III-A, Fig. 2a, Sec. V's
    heads, Tables 3-4): per step t the tokens `[s_t, a_t^1..a_t^N]`, s_t a learned Linear of the
    state and a_t^n the row of its bin in dimension n's OWN table (`action_emb[n-1]`); learned
    positions from 0 and a LayerNorm on the input sequence; the minGPT trunk; at each step's
    LAST action token (which has seen s_<=t, a_<=t) the next-state and reward MLPs, Linear layers
    with LeakyReLU (torch's default slope 0.01) between them. `obs [B, T, M]`,
    `action_bins [B, T, N]` -> `(next_obs [B, T, M], reward [B, T])`."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
    obs = np.asarray(obs, np.float64)
    B, T, N = action_bins.shape
    x = np.zeros((B, T * (N + 1), cfg.d_model))
    for b in range(B):
        for t in range(T):
            x[b, t * (N + 1)] = obs[b, t] @ p["obs_emb"]["w"] + p["obs_emb"]["b"]
            for n in range(1, N + 1):  # a_t^n (1-based) with table n
                x[b, t * (N + 1) + n] = p["action_emb"][n - 1, action_bins[b, t, n - 1]]
    trunk = SimpleNamespace(n_layer=cfg.n_layer, n_head=cfg.n_head,
                            head_dim=cfg.d_model // cfg.n_head, input_ln=True)
    y = numpy_gpt(trunk, p["gpt"], x)
    h = y[:, [t * (N + 1) + N for t in range(T)]]  # [B, T, D]

    def mlp(layers, v):
        for layer in layers[:-1]:
            v = v @ layer["w"] + layer["b"]
            v = np.where(v > 0, v, 0.01 * v)
        return v @ layers[-1]["w"] + layers[-1]["b"]

    return mlp(p["state_head"], h), mlp(p["reward_head"], h)[..., 0]


def test_forward_matches_a_numpy_reference():
    """forward against `numpy_forward` at a small spec whose every parameter (the
    zero-initialised tables and last layers, LayerNorms included) is random, over the whole
    context (every position). rollout is pinned to forward by the teacher-forcing test below."""
    cfg = TDMConfig(n_layer=2, n_head=2, d_model=16, context_steps=3, head_hidden=24,
                    head_layers=2, embd_pdrop=0.0, attn_pdrop=0.0, resid_pdrop=0.0,
                    head_pdrop=0.0)
    spec = tdm.TDMSpec(cfg, obs_size=4, action_size=3, num_bins=6)
    params = random_params(spec, 11)
    # the reference reads every leaf: nothing of the model goes unchecked
    assert set(params) == {"obs_emb", "action_emb", "gpt", "state_head", "reward_head"}
    assert set(params["gpt"]) == {"pos", "blocks", "ln_f", "ln_in"}
    assert set(params["gpt"]["blocks"]) == {"ln1", "qkv", "proj", "ln2", "fc", "out"}
    assert params["action_emb"].shape == (3, 6, 16) and params["gpt"]["pos"].shape == (12, 16)
    assert [layer["w"].shape for layer in params["state_head"]] == [(16, 24), (24, 24), (24, 4)]
    assert [layer["w"].shape for layer in params["reward_head"]] == [(16, 24), (24, 24), (24, 1)]
    obs, bins = data(spec, 3, 3, 11)
    s, r = (np.asarray(a) for a in forward(spec, params, obs, bins))
    s_ref, r_ref = numpy_forward(cfg, params, obs, bins)
    assert s.shape == (3, 3, 4) and r.shape == (3, 3) and s.dtype == r.dtype == np.float32
    assert np.abs(s_ref).max() > 0.5 and np.abs(r_ref).max() > 0.5
    np.testing.assert_allclose(s, s_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(r, r_ref, rtol=1e-5, atol=1e-5)


def test_loss_is_eq8():
    spec = tdm.TDMSpec(TDMConfig(n_layer=1, n_head=2, d_model=16, context_steps=4, head_hidden=16,
                                 head_layers=2, state_coef=1.5, reward_coef=2.0), 3, 2, 5)
    params = random_params(spec, 1)
    obs, bins = data(spec, 4, 5, 1)
    reward = np.random.default_rng(2).standard_normal((4, 4)).astype(np.float32)
    batch = {"obs": obs, "action_bins": bins[:, :4], "reward": reward}
    value, metrics = loss(spec, params, batch)
    s, r = (np.asarray(a, np.float64) for a in forward(spec, params, obs[:, :4], bins[:, :4]))
    mse = np.mean((s - obs[:, 1:]) ** 2)
    nll = np.mean(0.5 * (reward - r) ** 2 + 0.5 * math.log(2 * math.pi))  # -log N(r; mu, 1)
    np.testing.assert_allclose(float(value), 1.5 * mse + 2.0 * nll, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["state_mse"]), mse, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["reward_nll"]), nll, rtol=1e-5)


# ----------------------------------------------------------------------------- rollout

def test_cached_rollout_equals_recompute_and_teacher_forcing():
    horizon = 3  # the paper's H
    params = random_params(SPEC, 3, 0.2)
    obs, bins = data(SPEC, 5, horizon, 3)
    s_c, r_c = (np.asarray(a) for a in rollout(SPEC, params, obs[:, 0], bins, use_cache=True))
    s_f, r_f = (np.asarray(a) for a in rollout(SPEC, params, obs[:, 0], bins, use_cache=False))
    assert s_c.shape == (5, horizon, 3) and r_c.shape == (5, horizon)
    np.testing.assert_allclose(s_c, s_f, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(r_c, r_f, atol=1e-5, rtol=1e-5)
    # forward on [s_0, own predictions] reproduces the rollout
    seq = np.concatenate([obs[:, :1], s_c[:, :-1]], axis=1)
    s_t, r_t = (np.asarray(a) for a in forward(SPEC, params, seq, bins))
    np.testing.assert_allclose(s_t, s_c, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(r_t, r_c, atol=1e-5, rtol=1e-5)
    # rollout_init / rollout_step inside a lax.scan (as a planner may use them: the cache is a
    # loop carry, so its length is traced)
    @jax.jit
    def scanned(params, s0, bins):
        def body(carry, a):
            s, cache = carry
            s, r, cache = tdm.rollout_step(SPEC, params, cache, s, a)
            return (s, cache), (s, r)

        init = (s0, tdm.rollout_init(SPEC, params, 5, horizon))
        return jax.lax.scan(body, init, jnp.swapaxes(bins, 0, 1))[1]

    s_s, r_s = (np.swapaxes(np.asarray(a), 0, 1) for a in scanned(params, obs[:, 0], bins))
    np.testing.assert_allclose(s_s, s_c, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(r_s, r_c, atol=1e-5, rtol=1e-5)


def test_horizon_and_shape_validation():
    params = random_params(SPEC)
    obs, bins = data(SPEC, 2, 5)
    with pytest.raises(ValueError, match="context_steps"):
        tdm.rollout(SPEC, params, obs[:, 0], bins)
    with pytest.raises(ValueError, match="context_steps"):
        tdm.rollout_init(SPEC, params, 2, 5)
    with pytest.raises(ValueError, match="context_steps"):
        tdm.forward(SPEC, params, obs, bins)
    with pytest.raises(ValueError, match="obs_size"):
        tdm.rollout(SPEC, params, obs[:, 0, :2], bins[:, :2])
    with pytest.raises(ValueError, match="action_size"):
        tdm.forward(SPEC, params, obs[:, :2], bins[:, :2, :1])
    with pytest.raises(ValueError, match="key"):
        tdm.forward(tdm.TDMSpec(TDMConfig(n_layer=1, n_head=2, d_model=16, context_steps=4), 3, 2, 5),
                    params, obs[:, :2], bins[:, :2], train=True)


# ----------------------------------------------------------------------------- jit / vmap

def test_vmapped_seed_stack_equals_per_seed_losses():
    spec = tdm.TDMSpec(TDMConfig(n_layer=1, n_head=2, d_model=16, context_steps=4, head_hidden=16,
                                 head_layers=2, embd_pdrop=0.1, attn_pdrop=0.0, resid_pdrop=0.0,
                                 head_pdrop=0.0), 3, 2, 5)  # one dropout site: cheap to compile
    seeds = [random_params(spec, s) for s in range(3)]
    stacked = jax.tree.map(lambda *a: np.stack(a), *seeds)
    obs, bins = data(spec, 4, 4)
    batch = {"obs": np.concatenate([obs, obs[:, :1]], 1), "action_bins": bins,
             "reward": obs[..., 0]}
    keys = jax.random.split(jax.random.key(7), 3)
    f = jax.jit(lambda p, k: tdm.loss(spec, p, batch, k)[0])
    vm = np.asarray(jax.jit(jax.vmap(lambda p, k: tdm.loss(spec, p, batch, k)[0]))(stacked, keys))
    each = np.array([float(f(seeds[i], keys[i])) for i in range(3)])
    np.testing.assert_allclose(vm, each, rtol=1e-5)
    assert len(set(np.round(each, 4))) == 3  # the seeds do differ


# ----------------------------------------------------------------------------- learning

def test_learns_a_linear_system():
    """s' = A s + B a, r = c.s (a from the bins): the TDM fits it to low error in seconds."""
    spec = tdm.TDMSpec(TDMConfig(n_layer=1, n_head=2, d_model=32, context_steps=4, head_hidden=64,
                                 head_layers=2, embd_pdrop=0.0, attn_pdrop=0.0, resid_pdrop=0.0,
                                 head_pdrop=0.0), obs_size=3, action_size=2, num_bins=9)
    rng = np.random.default_rng(0)
    A = np.array([[0.9, -0.2, 0.0], [0.2, 0.9, 0.1], [0.0, -0.1, 0.8]])
    Bm = np.array([[0.5, 0.0], [0.0, 0.5], [0.3, -0.3]])
    c = np.array([1.0, -0.5, 0.25])

    def segments(n, L=4):
        s = np.zeros((n, L + 1, 3))
        s[:, 0] = rng.uniform(-1, 1, (n, 3))
        bins = rng.integers(0, 9, (n, L, 2))
        a = -1 + 2 * bins / 8
        for t in range(L):
            s[:, t + 1] = s[:, t] @ A.T + a[:, t] @ Bm.T
        return {"obs": s.astype(np.float32), "action_bins": bins.astype(np.int32),
                "reward": (s[:, :L] @ c).astype(np.float32)}

    train, test = segments(8192), segments(512)
    opt = optax.adam(8e-3)

    @jax.jit
    def fit(params, data, idx):  # the whole training run in one compiled scan
        def step(carry, i):
            params, opt_state = carry
            batch = jax.tree.map(lambda x: x[i], data)
            g = jax.grad(lambda p: tdm.loss(spec, p, batch)[0])(params)
            upd, opt_state = opt.update(g, opt_state)
            return (optax.apply_updates(params, upd), opt_state), None

        return jax.lax.scan(step, (params, opt.init(params)), idx)[0][0]

    params = jax.jit(tdm.init, static_argnums=0)(spec, jax.random.key(0))
    params = fit(params, train, rng.integers(0, 8192, (300, 128)))
    _, m = loss(spec, params, test)
    var_s = float(np.var(test["obs"][:, 1:]))
    var_r = float(np.var(test["reward"]))
    assert float(m["state_mse"]) < 0.01 * var_s, (float(m["state_mse"]), var_s)
    assert float(m["reward_mse"]) < 0.01 * var_r, (float(m["reward_mse"]), var_r)
    # the trained model's cached 3-step imagination tracks the true system
    s_hat, r_hat = rollout(spec, params, test["obs"][:, 0], test["action_bins"][:, :3])
    assert float(np.mean((np.asarray(s_hat) - test["obs"][:, 1:4]) ** 2)) < 0.03 * var_s


# ----------------------------------------------------------------------------- FLOPs

def test_rollout_and_update_flops_hand_counts():
    spec = tdm.TDMSpec(TDMConfig(n_layer=1, n_head=1, d_model=4, context_steps=2, head_hidden=8,
                                 head_layers=1), obs_size=3, action_size=1, num_bins=5)
    g = spec.gpt_spec
    # one step = 2 tokens; per token QKV 2*4*12, proj 2*4*4, MLP 2*(4*16 + 16*4) = 384 FLOPs
    per_token = 2 * 4 * 12 + 2 * 4 * 4 + 2 * (4 * 16 + 16 * 4)
    assert per_token == 384
    # step 0: pairs 1 + 2 = 3; step 1 (2 cached): 3 + 4 = 7; each pair 2*4 (score) + 2*4 (value)
    assert flops.gpt_forward(g, 2, 0) == 2 * per_token + 3 * 16
    assert flops.gpt_forward(g, 2, 2) == 2 * per_token + 7 * 16
    heads = 2 * (4 * 8 + 8 * 3) + 2 * (4 * 8 + 8 * 1)  # state head + reward head
    emb = 2 * 3 * 4
    # the (only, so last) layer computes every token's QKV (96) but the projection and MLP
    # (288) and attention only for the rows read: a step's last token, scoring P + 2 keys
    qkv, rest = 2 * 4 * 12, 2 * 4 * 4 + 2 * (4 * 16 + 16 * 4)
    assert flops.gpt_forward(g, 2, 2, rows=slice(1, 2)) == 2 * qkv + rest + 4 * 16
    cached = (emb + 2 * qkv + rest + 2 * 16 + heads) + (emb + 2 * qkv + rest + 4 * 16 + heads)
    assert flops.tdm_rollout(spec, 2) == cached
    # without cache, step 1 recomputes all 4 tokens' QKV and both state tokens, reads token 3
    recompute = (emb + 2 * qkv + rest + 2 * 16 + heads) + (2 * emb + 4 * qkv + rest + 4 * 16
                                                           + heads)
    assert flops.tdm_rollout(spec, 2, use_cache=False) == recompute
    # update: 3 x (forward over 2 steps, read at tokens 1 and 3: 2 + 4 pairs) x batch
    fwd = 2 * emb + 4 * qkv + 2 * rest + 6 * 16 + 2 * heads
    assert flops.update(spec, None, tdm_batch=7)["flops"] == 3 * 7 * fwd


def test_gpt_flops_agree_with_xla_cost_analysis():
    spec = tdm.TDMSpec.from_config(make_config("walker-walk"), 24, 6).gpt_spec
    shapes = jax.eval_shape(lambda k: tdm.init(tdm.TDMSpec.from_config(
        make_config("walker-walk"), 24, 6), k), jax.random.key(0))["gpt"]
    x = jax.ShapeDtypeStruct((1, 7, 256), jnp.float32)
    ours = flops.gpt_forward(spec, 7)
    from qttdm_jax import gpt
    xla = jax.jit(lambda p, x: gpt.apply(spec, p, x)[0]).lower(shapes, x).cost_analysis()["flops"]
    # XLA also counts elementwise work (LayerNorm, GELU, softmax) and the masked half of the
    # attention matrix, which the analytic count leaves out: a few percent here
    assert 0.95 < ours / xla <= 1.0, (ours, xla)


def test_qt_and_update_flops_agree_with_xla_cost_analysis():
    """The QT's forward and greedy decode, and both models' update (forward + backward, the QT's
    target passes), counted by hand in `flops`, against XLA's count of the same programs at
    walker-walk's `paper` sizes (lowered only, not compiled)."""
    from qttdm_jax import qt

    cfg = make_config("walker-walk")
    q_spec, t_spec = qt.QTSpec.from_config(cfg, 24, 6), tdm.TDMSpec.from_config(cfg, 24, 6)
    q_par = jax.eval_shape(lambda k: qt.init(q_spec, k), jax.random.key(0))
    t_par = jax.eval_shape(lambda k: tdm.init(t_spec, k), jax.random.key(0))

    def xla(fn, *args):
        return jax.jit(fn).lower(*args).cost_analysis()["flops"]

    S, f32, i32 = jax.ShapeDtypeStruct, jnp.float32, jnp.int32
    B, n, L, TB = q_spec.cfg.batch_size, cfg.qt.n_step, t_spec.cfg.context_steps, 8
    q_batch = {"obs": S((B, 24), f32), "next_obs": S((B, 24), f32),
               "action_bins": S((B, 6), i32), "rewards": S((B, n), f32),
               "discount": S((B,), f32), "mc_return": S((B,), f32)}
    t_batch = {"obs": S((TB, L + 1, 24), f32), "action_bins": S((TB, L, 6), i32),
               "reward": S((TB, L), f32)}
    pairs = {
        "qt_forward": (flops.qt_forward(q_spec), xla(
            lambda p, o, a: qt.q_values(q_spec, p, o, a), q_par, S((1, 24), f32), S((1, 6), i32))),
        "qt_greedy": (flops.qt_greedy(q_spec), xla(
            lambda p, o: qt.greedy(q_spec, p, o), q_par, S((1, 24), f32))),
        "qt_update": (flops.update(None, q_spec)["qt_flops"], xla(jax.value_and_grad(
            lambda p, t, b: qt.loss(q_spec, p, t, b)[0]), q_par, q_par, q_batch)),
        "tdm_update": (flops.update(t_spec, None, tdm_batch=TB)["tdm_flops"], xla(
            jax.value_and_grad(lambda p, b: tdm.loss(t_spec, p, b)[0]), t_par, t_batch)),
    }
    # XLA counts the elementwise rest too (LayerNorm, GELU, softmax, the losses): 5-8% here
    for name, (ours, theirs) in pairs.items():
        assert 0.9 < ours / theirs <= 1.0, (name, ours, theirs)


def test_walker_planning_and_update_flops_near_reference_estimates():
    cfg = make_config("walker-walk")
    d = describe.describe("walker-walk")
    p = d["planning"]
    assert (p["horizon"], p["samples"], p["qt_samples"], p["iterations"]) == (3, 512, 24, 6)
    # the 24 QT-sampled sequences are built and scored once per decision, as the planner does
    assert p["context_tokens_per_rollout"] == 21 and p["rollouts"] == 6 * 512 + 24
    assert p["tdm_calls"] == 6 * 3 + 3 and p["qt_calls"] == 6 * 6 + (3 + 1) * 6
    # the orders of magnitude expected for the paper's sizes: about 0.5 TFLOP per decision with
    # the cache, 0.9 without; about 1.6 per update (the last layer computing only the rows read:
    # 0.56, 1.1 and 1.9 before)
    assert 0.45e12 < p["flops"] < 0.55e12 and 0.85e12 < p["flops_without_cache"] < 1.0e12
    assert 1.5e12 < d["update_flops"] < 1.8e12
    assert cfg.planner.use_kv_cache


# ----------------------------------------------------------------------------- describe

def test_describe_command(capsys):
    assert describe.main(["--task", "walker-walk"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["tdm_params"] == 5_711_897 and out["tokens_per_step"] == 7
    assert out["total_params"] == out["tdm_params"] + out["qt_params"]
    assert 5.5e6 < out["tdm_params"] < 5.8e6 and 0.6e6 < out["qt_params"] < 0.7e6
    assert out["planning"]["sequential_calls"] == 81 and out["update_flops"] > 0
    assert describe.main(["--task", "reacher-easy", "--set", "planner.horizon=5"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["planning"]["horizon"] == 5 and out["planning"]["context_tokens_per_rollout"] == 15
    for agent, tdm_tokens, qt_tokens in (("qt", 0, 6), ("tdm", 7, 0)):  # walker: M=24, N=6
        assert describe.main(["--task", "walker-walk", "--agent", agent]) == 0
        out = json.loads(capsys.readouterr().out)
        assert (out["tokens_per_step"], out["qt_tokens"]) == (tdm_tokens, qt_tokens), agent
        assert out["tdm_training_tokens"] == 20 * tdm_tokens
    assert describe.main(["--task", "walker-walk", "--set", "planner.horizon=21"]) == 2
    assert "context_steps" in capsys.readouterr().err
    assert describe.main(["--task", "no-such-task"]) == 2
    assert "config.task" in capsys.readouterr().err
    with pytest.raises(ValueError, match="config.task.*walker-walk"):
        describe.describe("walker-run")


def test_describe_refuses_what_train_refuses(capsys):
    # a 2-decision episode cannot hold the 4-step segments the TDM trains on: describe printed
    # their FLOPs
    assert describe.main(["--task", "reacher-easy", "--preset", "tiny", "--set",
                          "env.episode_env_steps=8"]) == 2
    err = capsys.readouterr().err
    assert "invalid tdm.context_steps=4" in err and "2 decisions" in err, err
