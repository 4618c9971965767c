"""One learning step: its losses are eq. 8 and eq. 9 on the sampled batches, with the
observations that `agent.obs_norm` normalises by numpy's mean and std of the stored data."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qttdm_jax import models, qt, replay, tdm
from qttdm_jax.config import make_config
from qttdm_jax.update import make_learner, observe

M, N, T, EPISODES = 6, 2, 12, 5


def _buffer_and_obs(rng, config):
    buf = replay.init(EPISODES, T, M, N, num_bins=config.agent.num_bins)
    # Offsets and scales far from 0 and 1, so that normalising changes the losses a lot.
    obs = (rng.normal(size=(EPISODES, T + 1, M)) * [1, 10, 0.1, 3, 30, 1] + [5, -20, 0, 1, 100, 0])
    acts = rng.integers(0, config.agent.num_bins, (EPISODES, T, N))
    rew = rng.uniform(0, 1, (EPISODES, T))
    return replay.add_batch(buf, jnp.asarray(obs, jnp.float32), jnp.asarray(acts),
                            jnp.asarray(rew, jnp.float32)), obs


@pytest.mark.parametrize("obs_norm", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_losses_are_the_models_losses_on_normalised_batches(obs_norm):
    config = make_config("reacher-easy", "qt-tdm", "tiny",
                         [("agent.obs_norm", obs_norm), "tdm.batch_size=16", "qt.batch_size=16"])
    tdm_spec, qt_spec = models.make_specs(config, M, N)
    buffer, obs = _buffer_and_obs(np.random.default_rng(0), config)
    fns = make_learner(config, tdm_spec, qt_spec, 100)
    learner = observe(fns.init(jax.random.key(1)), jnp.asarray(obs, jnp.float32))
    key = jax.random.key(2)
    new, metrics = jax.jit(fns.update)(learner, buffer, key)

    flat = obs.reshape(-1, M)
    mean, std = flat.mean(0), flat.std(0)
    norm = (lambda x: (np.asarray(x) - mean) / std) if obs_norm else (lambda x: np.asarray(x))
    k_seg, k_tdm, k_nstep, k_qt = jax.random.split(key, 4)
    seg = replay.sample_segments(buffer, k_seg, 16, config.tdm.context_steps,
                                 config.train.replay_sampling)
    seg = dict(seg, obs=jnp.asarray(norm(seg["obs"]), jnp.float32))
    ref_tdm, _ = tdm.loss(tdm_spec, learner.params["tdm"], seg, k_tdm)
    nstep = replay.sample_nstep(buffer, k_nstep, 16, config.qt.n_step, config.agent.discount,
                                config.train.replay_sampling)
    nstep = dict(nstep, obs=jnp.asarray(norm(nstep["obs"]), jnp.float32),
                 next_obs=jnp.asarray(norm(nstep["next_obs"]), jnp.float32))
    ref_qt, _ = qt.loss(qt_spec, learner.params["qt"], learner.target_qt, nstep, k_qt)
    np.testing.assert_allclose(metrics["tdm_loss"], ref_tdm, rtol=2e-4)
    np.testing.assert_allclose(metrics["qt_loss"], ref_qt, rtol=2e-4)
    assert metrics["skipped"] == 0
    # the statistics are not trained; the models are
    jax.tree.map(np.testing.assert_array_equal, new.obs_stats, learner.obs_stats)
    assert not np.array_equal(new.params["tdm"]["obs_emb"]["w"], learner.params["tdm"]["obs_emb"]["w"])


@pytest.mark.parametrize("kind", ["qt-tdm", "tdm", "qt"])
def test_a_learner_holds_only_the_models_its_agent_trains(kind):
    """The ablations keep neither the other model nor its Adam moments: the learner's bytes are
    those of each trained model counted by its own init, times 3 (parameters and Adam's two
    moments; 4 for the QT, with its EMA target), plus the observation statistics and counters."""
    config = make_config("reacher-easy", kind, "tiny")
    tdm_spec, qt_spec = models.make_specs(config, 11, 2)
    fns = make_learner(config, tdm_spec, qt_spec, total_updates=100)
    learner = jax.eval_shape(fns.init, jax.random.key(0))
    trained = {"qt-tdm": {"tdm", "qt"}, "tdm": {"tdm"}, "qt": {"qt"}}[kind]
    assert set(learner.params) == set(learner.opt_state) == trained
    assert (learner.target_qt is None) == ("qt" not in trained)

    def nbytes(tree):
        return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))

    def init_bytes(init, spec):
        return nbytes(jax.eval_shape(lambda k: init(spec, k), jax.random.key(0)))

    model_bytes = {"tdm": init_bytes(tdm.init, tdm_spec), "qt": init_bytes(qt.init, qt_spec)}
    want = sum({"tdm": 3, "qt": 4}[m] * model_bytes[m] for m in trained)
    small = nbytes(learner.obs_stats) + 64  # counters: Adam's counts, updates, skipped
    assert want <= nbytes(learner) <= want + small, (nbytes(learner), want)


# ---- the learning step over several updates, against numpy --------------------------------
# One jitted update (its compile is most of this module's time) runs a sequence of updates on a
# config whose optimiser numbers are far from the defaults, so that a wrong wiring (another
# section's value, optax's default, a missing term) moves the parameters measurably.

B, TOTAL_UPDATES = 8, 8
HEALTHY = 6  # updates 1..6 on finite data, then the non-finite ones of BAD, then a healthy one
BAD = ("inf reward", "nan obs", "inf reward")  # updates 7, 8, 9 (9: an EMA step of every=3)
OPTIMISER = [
    "tdm.batch_size=8", "qt.batch_size=8", "train.replay_sampling=uniform", "agent.obs_norm=false",
    # the TDM's gradients are clipped (their norm, about 0.7, is above 0.15 at every step), the
    # QT's (about 0.25) are not; either section's clip on the other model would change its steps
    "tdm.lr=2e-3", "tdm.adam_b1=0.8", "tdm.adam_b2=0.9", "tdm.adam_eps=1e-3",
    "tdm.weight_decay=0.1", "tdm.grad_clip=0.15", "tdm.state_coef=0.7", "tdm.reward_coef=1.3",
    "qt.lr=1e-3", "qt.lr_decay=true", "qt.adam_b1=0.7", "qt.adam_b2=0.95", "qt.adam_eps=1e-4",
    "qt.weight_decay=0.2", "qt.grad_clip=100", "qt.target_update_every=3", "qt.ema_tau=0.25",
]


def _np(tree):
    """Leaves as float64 numpy arrays (a list, in tree order)."""
    return [np.asarray(x, np.float64) for x in jax.tree.leaves(tree)]


def _global_norm(leaves):
    return np.sqrt(sum(np.sum(x * x) for x in leaves))


@pytest.fixture(scope="module")
def run():
    config = make_config("reacher-easy", "qt-tdm", "tiny", OPTIMISER)
    tdm_spec, qt_spec = models.make_specs(config, M, N)
    rng = np.random.default_rng(3)
    buffer = replay.add_batch(
        replay.init(EPISODES, T, M, N, num_bins=config.agent.num_bins),
        jnp.asarray(rng.normal(size=(EPISODES, T + 1, M)), jnp.float32),
        jnp.asarray(rng.integers(0, config.agent.num_bins, (EPISODES, T, N))),
        jnp.asarray(rng.uniform(0, 1, (EPISODES, T)), jnp.float32))
    bad = {"inf reward": buffer.replace(reward=jnp.full_like(buffer.reward, jnp.inf)),
           "nan obs": buffer.replace(obs=buffer.obs.at[:, :, 0].set(jnp.nan))}
    fns = make_learner(config, tdm_spec, qt_spec, TOTAL_UPDATES)
    update = jax.jit(fns.update)
    buffers = [buffer] * HEALTHY + [bad[b] for b in BAD] + [buffer]
    keys = list(jax.random.split(jax.random.key(11), len(buffers)))
    states, metrics = [fns.init(jax.random.key(5))], []
    for buf, key in zip(buffers, keys):
        learner, m = update(states[-1], buf, key)
        states.append(learner)
        metrics.append(jax.device_get(m))
    # the states before and after each update of the sequence, and each update's metrics
    return SimpleNamespace(config=config, tdm_spec=tdm_spec, qt_spec=qt_spec, buffer=buffer,
                           keys=keys, states=[jax.device_get(s) for s in states],
                           metrics=metrics)


@pytest.fixture(scope="module")
def reference(run):
    """Per healthy update i (0-based): the model losses, their gradients at the parameters
    before it, and the TDM's predictions, on the batches that update i draws from its key."""
    c = run.config

    @jax.jit
    def ref(params, target, buffer, key):
        k_seg, k_tdm, k_nstep, k_qt = jax.random.split(key, 4)
        seg = replay.sample_segments(buffer, k_seg, B, c.tdm.context_steps, "uniform")
        tdm_loss, tdm_grads = jax.value_and_grad(
            lambda p: tdm.loss(run.tdm_spec, p, seg, k_tdm)[0])(params["tdm"])
        pred_obs, pred_r = tdm.forward(run.tdm_spec, params["tdm"], seg["obs"][:, :-1],
                                       seg["action_bins"], key=k_tdm, train=True)
        nstep = replay.sample_nstep(buffer, k_nstep, B, c.qt.n_step, c.agent.discount,
                                    "uniform")
        qt_loss, qt_grads = jax.value_and_grad(
            lambda p: qt.loss(run.qt_spec, p, target, nstep, k_qt)[0])(params["qt"])
        return dict(tdm_loss=tdm_loss, tdm_grads=tdm_grads, qt_loss=qt_loss, qt_grads=qt_grads,
                    pred_obs=pred_obs, pred_r=pred_r, seg=seg)

    return [jax.device_get(ref(run.states[i].params, run.states[i].target_qt, run.buffer,
                               run.keys[i]))
            for i in range(HEALTHY)]


def _assert_same(a, b):
    jax.tree.map(np.testing.assert_array_equal, a, b)


def _differs(a, b):
    return any(not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_a_non_finite_update_is_skipped_and_counted(run):
    """Updates 7-9 see an infinite reward or a NaN observation: each leaves the parameters, the
    optimiser states and the EMA target bitwise as they were (update 9 is an EMA step), counts
    itself in `skipped` (consecutive) and `skipped_total`, and reports `skipped` 1.0; the healthy
    update 10 applies (parameters move, the EMA of update 9 is not made up for), resets
    `skipped` to 0 and keeps `skipped_total`."""
    consecutive = total = 0
    for i in range(len(run.metrics)):  # update i+1: states[i] -> states[i+1]
        before, after, m = run.states[i], run.states[i + 1], run.metrics[i]
        bad = HEALTHY <= i < HEALTHY + len(BAD)
        consecutive, total = (consecutive + 1, total + 1) if bad else (0, total)
        assert int(after.updates) == i + 1
        assert (int(after.skipped), int(after.skipped_total)) == (consecutive, total), i + 1
        assert m["skipped"] == (1.0 if bad else 0.0) and m["skipped"].dtype == np.float32
        if bad:
            assert not (np.isfinite(m["tdm_loss"]) and np.isfinite(m["qt_loss"]))
            _assert_same(after.params, before.params)
            _assert_same(after.opt_state, before.opt_state)
            _assert_same(after.target_qt, before.target_qt)
        else:
            assert np.isfinite(m["tdm_loss"]) and np.isfinite(m["qt_loss"])
            for name in ("tdm", "qt"):
                assert _differs(after.params[name], before.params[name]), (i + 1, name)
                assert _differs(after.opt_state[name], before.opt_state[name]), (i + 1, name)
    assert (consecutive, total) == (0, len(BAD))
    # update 10 (counter 10) is no EMA step: the target is still that of update 6
    _assert_same(run.states[-1].target_qt, run.states[HEALTHY].target_qt)
    jax.tree.map(np.testing.assert_array_equal, run.states[-1].obs_stats, run.states[0].obs_stats)


def test_the_ema_target_moves_only_every_target_update_every_updates(run):
    """qt.target_update_every=3, qt.ema_tau=0.25: over updates 1..6 the target starts as a copy of
    the online QT, stays bitwise unchanged after updates 1, 2, 4, 5 and becomes
    (1 - tau) * target + tau * online (the online QT after the update) after updates 3 and 6."""
    tau, every = run.config.qt.ema_tau, run.config.qt.target_update_every
    assert (tau, every) == (0.25, 3)
    _assert_same(run.states[0].target_qt, run.states[0].params["qt"])
    want = _np(run.states[0].target_qt)
    moved = []
    for k in range(1, HEALTHY + 1):
        before, after = run.states[k - 1], run.states[k]
        if k % every:
            _assert_same(after.target_qt, before.target_qt)
        else:
            moved.append(k)
            want = [(1 - tau) * t + tau * o for t, o in zip(want, _np(after.params["qt"]))]
            got = _np(after.target_qt)
            for g, w in zip(got, want):
                np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-9)
            # the online QT has moved off the target: the blend is no copy of either
            assert _differs(after.target_qt, after.params["qt"])
    assert moved == [3, 6]


def _numpy_adam(run, reference, name, lr_of):
    """Check `name`'s parameters over the healthy updates against Adam in numpy (float64):
    g <- g * clip / |g| when the global norm |g| >= clip (optax.clip_by_global_norm), then
    u = g + weight_decay * params (optax.add_decayed_weights, before Adam: torch's L2), then
    m = b1 m + (1 - b1) u, v = b2 v + (1 - b2) u^2, step k (1-based)
    params -= lr_of(k - 1) * (m / (1 - b1^k)) / (sqrt(v / (1 - b2^k)) + eps)."""
    c = getattr(run.config, name)
    m = v = [np.zeros_like(x) for x in _np(run.states[0].params[name])]
    norms = []
    for i in range(HEALTHY):
        p = _np(run.states[i].params[name])
        g = _np(reference[i][f"{name}_grads"])
        norm = _global_norm(g)
        norms.append(norm)
        if norm >= c.grad_clip:
            g = [x * c.grad_clip / norm for x in g]
        u = [x + c.weight_decay * y for x, y in zip(g, p)]
        m = [c.adam_b1 * a + (1 - c.adam_b1) * x for a, x in zip(m, u)]
        v = [c.adam_b2 * a + (1 - c.adam_b2) * x * x for a, x in zip(v, u)]
        k = i + 1
        lr = lr_of(i)
        want = [-lr * (a / (1 - c.adam_b1 ** k)) / (np.sqrt(b / (1 - c.adam_b2 ** k)) + c.adam_eps)
                for a, b in zip(m, v)]
        got = [a - b for a, b in zip(_np(run.states[i + 1].params[name]), p)]
        for leaf, (gt, w) in enumerate(zip(got, want)):
            np.testing.assert_allclose(gt, w, rtol=1e-3, atol=lr * 1e-4,
                                       err_msg=f"{name} update {k} leaf {leaf}")
    return np.array(norms)


def test_the_tdm_steps_as_numpy_adam_with_clip_and_weight_decay(run, reference):
    """The TDM's parameter change at each of 6 updates is the numpy Adam step (its own section's
    b1, b2, eps, weight decay, clip and constant lr) on the gradients of its loss; its
    gradients' norm is above tdm.grad_clip at every step, so each step is clipped."""
    lr = run.config.tdm.lr
    norms = _numpy_adam(run, reference, "tdm", lambda k: lr)
    assert np.all(norms > run.config.tdm.grad_clip), norms


def test_the_qt_steps_as_numpy_adam_with_a_linearly_decaying_lr(run, reference):
    """qt.lr_decay with 8 updates in the run: the QT's step at update k (0-based) is the numpy
    Adam step with lr * (1 - k/8), unclipped (its gradients' norm stays below qt.grad_clip)."""
    lr = run.config.qt.lr
    norms = _numpy_adam(run, reference, "qt", lambda k: lr * (1 - k / TOTAL_UPDATES))
    # unclipped by its own section, but it would be by the TDM's
    assert np.all((norms < run.config.qt.grad_clip) & (norms > run.config.tdm.grad_clip)), norms


def test_metrics_are_the_loss_parts_and_the_gradient_norms(run, reference):
    """`state_loss` is the mean squared error of the TDM's next-state predictions, `reward_loss`
    the unit-Gaussian NLL of its reward predictions (numpy, from `tdm.forward` with the update's
    dropout key), `tdm_loss` their 0.7/1.3 blend, `qt_loss` the QT loss, and `*_grad_norm` the
    global norm of that model's (unclipped) gradients; the metrics are exactly METRIC_NAMES."""
    c = run.config.tdm
    for i in range(HEALTHY):
        m, ref = run.metrics[i], reference[i]
        assert set(m) == {"tdm_loss", "state_loss", "reward_loss", "qt_loss", "tdm_grad_norm",
                          "qt_grad_norm", "skipped"}
        obs = np.asarray(ref["seg"]["obs"], np.float64)
        state = np.mean((np.asarray(ref["pred_obs"], np.float64) - obs[:, 1:]) ** 2)
        sq = (np.asarray(ref["pred_r"], np.float64) - ref["seg"]["reward"]) ** 2
        reward = np.mean(0.5 * sq) + 0.5 * np.log(2 * np.pi)
        np.testing.assert_allclose(m["state_loss"], state, rtol=1e-5)
        np.testing.assert_allclose(m["reward_loss"], reward, rtol=1e-5)
        np.testing.assert_allclose(m["tdm_loss"], 0.7 * state + 1.3 * reward, rtol=1e-5)
        np.testing.assert_allclose(m["qt_loss"], ref["qt_loss"], rtol=1e-5)
        for name in ("tdm", "qt"):
            g = _np(ref[f"{name}_grads"])
            np.testing.assert_allclose(m[f"{name}_grad_norm"], _global_norm(g), rtol=1e-4)
    # the heads start at zero: only later updates test predictions that are not all 0
    assert np.any(reference[-1]["pred_obs"] != 0) and np.any(reference[-1]["pred_r"] != 0)


@pytest.mark.parametrize("kind, names", [
    ("tdm", {"tdm_loss", "state_loss", "reward_loss", "tdm_grad_norm", "skipped"}),
    ("qt", {"qt_loss", "qt_grad_norm", "skipped"}),
])
def test_an_ablation_reports_only_its_models_metrics(kind, names):
    """The ablations' updates leave out the metrics of the model they do not train (traced
    only: no compile)."""
    config = make_config("reacher-easy", kind, "tiny", ["tdm.batch_size=8", "qt.batch_size=8"])
    tdm_spec, qt_spec = models.make_specs(config, M, N)
    buffer, _ = _buffer_and_obs(np.random.default_rng(0), config)
    fns = make_learner(config, tdm_spec, qt_spec, 10)
    learner = jax.eval_shape(fns.init, jax.random.key(0))
    _, metrics = jax.eval_shape(fns.update, learner, buffer, jax.random.key(1))
    assert set(metrics) == names
    assert all(v.shape == () and v.dtype == jnp.float32 for v in metrics.values())
