"""One learning step: its losses are eq. 8 and eq. 9 on the sampled batches, with the
observations that `agent.obs_norm` normalises by numpy's mean and std of the stored data."""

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
