"""The training program: determinism, seed lanes, the one-program `train(key)`, schedule.

A very small configuration of reacher-easy (the smallest task) keeps each compile to about a
minute on a CPU; the chunked program is the one `experiments.train` runs (2 seeds, one
iteration per call), so the command-line tests reuse its compilation.

Exact equality is asserted where the same compiled program runs (same seeds twice; a lane whose
neighbours change). Between differently batched programs (one seed alone, the whole run in one
scan) XLA may pick other matmul kernels: the numbers then agree to rounding, and RL amplifies a
1-ulp difference once an argmax over bins flips, so those comparisons are exact only where no
learned model acts (the random seed phase) and close (rtol 1e-3) for the first updates.
"""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import helpers
from qttdm_jax import train as train_lib
from qttdm_jax.config import make_config

SMALL = helpers.SMALL + ["train.env_steps=960"]  # the command-line tests' run
ITERATIONS = 6
SEED_PHASE = 2  # iterations of random actions (80 decisions / 40)


@pytest.fixture(scope="module")
def trainer():
    config = make_config("reacher-easy", "qt-tdm", "tiny", SMALL)
    env = envs.make(config.task, **config.env.overrides())
    return train_lib.make_train(config, env)


@pytest.fixture(scope="module")
def chunked(trainer):
    """Run seeds with the command line's program: one jitted, vmapped iteration per call."""
    step = jax.jit(jax.vmap(trainer.run, in_axes=(0, None, None)), static_argnums=2)
    evaluate = jax.jit(jax.vmap(trainer.evaluate, in_axes=(0, None)))
    init = jax.jit(jax.vmap(trainer.init))

    def run(seeds):
        state = init(train_lib.seed_keys(seeds))
        parts, evals = [], []
        for i in range(ITERATIONS):
            state, m = step(state, jnp.int32(i), 1)
            parts.append(jax.device_get(m))
            if i in trainer.schedule.eval_iterations:
                evals.append(jax.device_get(evaluate(state, jnp.int32(i))))
        m = {k: np.concatenate([p[k] for p in parts], axis=1) for k in parts[0]}
        m.update({k: np.stack([e[k] for e in evals], axis=1) for k in evals[0]
                  if k.startswith("eval_")})
        return state, m

    return run


@pytest.fixture(scope="module")
def runs(chunked):
    return {"01": chunked([0, 1]), "01 again": chunked([0, 1]), "07": chunked([0, 7])}


def test_schedule_arithmetic(trainer):
    s = trainer.schedule
    # 960 env steps / (40 decisions * 4 repeat) = 6 iterations; 2 random (80 decisions), updates
    # from the second iteration (80 decisions collected) on: 5 iterations x 40 updates.
    assert (s.episode_length, s.iterations, s.updates_per_iteration) == (40, ITERATIONS, 40)
    assert s.total_updates == 5 * 40 and s.buffer_episodes == ITERATIONS
    assert s.eval_iterations == (2, 5)  # after 480 and 960 env steps


def test_budget_inside_seed_phase_is_rejected():
    config = make_config("reacher-easy", "qt-tdm", "tiny", SMALL + ["train.env_steps=320"])
    env = envs.make(config.task, **config.env.overrides())
    with pytest.raises(ValueError, match="train.env_steps"):
        train_lib.make_schedule(config, env)


def test_bad_env_sizes_are_rejected():
    config = make_config("reacher-easy", "qt-tdm", "tiny", SMALL)
    env = types.SimpleNamespace(observation_size=6, action_size=0, episode_length=40,
                                action_repeat=4)
    with pytest.raises(ValueError, match="action_size"):
        train_lib.make_train(config, env)


def test_same_seeds_same_run_and_lanes_are_independent(runs):
    (_, m), (_, again), (_, other) = runs["01"], runs["01 again"], runs["07"]
    for k in m:
        np.testing.assert_array_equal(m[k], again[k], err_msg=k)
        # seed 0's lane is bitwise the same whatever runs beside it
        np.testing.assert_array_equal(m[k][0], other[k][0], err_msg=k)
    assert not np.array_equal(m["episode_return"][0], m["episode_return"][1])
    assert not np.array_equal(m["tdm_loss"][0, SEED_PHASE:], m["tdm_loss"][1, SEED_PHASE:])


def test_metrics_follow_the_schedule(runs):
    _, m = runs["01"]
    np.testing.assert_array_equal(m["iteration"][0], np.arange(ITERATIONS))
    np.testing.assert_array_equal(m["env_step"][0], 160 * (np.arange(ITERATIONS) + 1))
    assert m["episode_return"].shape == (2, ITERATIONS, 1)  # [seeds, iterations, envs per seed]
    tdm_loss = m["tdm_loss"][0]
    # updates start once the seed phase's 80 decisions are stored: after iteration 1's episode
    assert np.isnan(tdm_loss[0]) and np.all(np.isfinite(tdm_loss[1:]))
    assert np.all(m["skipped"] == 0) and np.all(np.isfinite(m["qt_loss"][:, 1:]))
    assert m["eval_return_mean"].shape == (2, 2) and np.all(np.isfinite(m["eval_success"]))
    # reacher's reward is 0 or 1 per env step: 40 decisions x 4 steps bound an episode's return
    assert np.all((m["eval_return_mean"] >= 0) & (m["eval_return_mean"] <= 160))


def _agree(reference, m, lane):
    """Exact in the seed phase, close for the first updates (see the module docstring)."""
    np.testing.assert_array_equal(reference["episode_return"][lane, :SEED_PHASE],
                                  m["episode_return"][:SEED_PHASE])
    for k in ("tdm_loss", "qt_loss", "state_loss", "reward_loss"):
        np.testing.assert_allclose(m[k][1], reference[k][lane, 1], rtol=1e-3, err_msg=k)


def test_train_is_one_program_that_vmaps_over_seeds(trainer, runs):
    _, reference = runs["01"]
    keys = train_lib.seed_keys([0, 1])
    state, m, ev = jax.jit(jax.vmap(trainer.train))(keys)
    assert m["episode_return"].shape == (2, ITERATIONS, 1) and ev["eval_return_mean"].shape == (2, 2)
    np.testing.assert_array_equal(np.asarray(ev["iteration"][0]), [2, 5])
    assert np.all(np.asarray(state.iteration) == ITERATIONS)
    m = jax.device_get(m)
    for lane in (0, 1):
        _agree(reference, {k: v[lane] for k, v in m.items()}, lane)


@pytest.mark.slow
def test_a_single_unbatched_run_matches_its_lane(trainer, runs):
    _, reference = runs["01"]
    _, m, _ = jax.jit(trainer.train)(train_lib.seed_keys([1])[0])
    _agree(reference, jax.device_get(m), 1)


def test_evaluation_reset_key_is_the_first_evaluation_episodes(trainer, runs):
    # what evaluate's video replays from: the reset of episode 0 of Trainer.evaluate(state, i)
    state, m = runs["01"]
    i = [e for e in trainer.schedule.eval_iterations if e < ITERATIONS][-1]
    obs0 = jax.vmap(lambda k: trainer.env.reset(trainer.evaluation_reset_key(k, i)).obs)(state.key)
    np.testing.assert_array_equal(np.asarray(obs0), m["eval_first_obs"][:, -1, 0])
    other = jax.vmap(lambda k: trainer.env.reset(trainer.evaluation_reset_key(k, i - 1)).obs)(
        state.key)
    assert not np.allclose(np.asarray(other), m["eval_first_obs"][:, -1, 0])


def test_observation_statistics_cover_every_stored_observation(runs, trainer):
    """The tiny preset normalises observations: its running statistics after the run equal
    numpy's mean and std over all observations in the replay buffer."""
    assert trainer.config.agent.obs_norm
    state, _ = runs["01"]
    for lane in range(2):
        obs = np.asarray(state.buffer.obs[lane], np.float64)  # [capacity, T+1, M], all filled
        stats = jax.tree.map(lambda x: np.asarray(x[lane]), state.learner.obs_stats)
        ref = obs.reshape(-1, obs.shape[-1])
        assert stats.count == ref.shape[0] == ITERATIONS * (trainer.schedule.episode_length + 1)
        np.testing.assert_allclose(stats.mean, ref.mean(0), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.sqrt(stats.m2 / stats.count), ref.std(0), rtol=1e-3,
                                   atol=1e-5)


def test_diverged_physics_is_counted_and_never_stored(runs):
    """A lane whose MJX physics goes non-finite mid-episode: the iteration's metrics count it,
    the replay buffer holds only finite numbers, and the next episode is healthy."""
    from envs.core import Wrapper

    class DivergeAt(Wrapper):  # the physics of decision 5 of the first episodes blows up
        def step(self, state, action):
            bad = (state.info["steps"] == 5) & (state.data.time < 1.0)
            d = state.data
            return self.env.step(state.replace(data=d.replace(
                qvel=jnp.where(bad, jnp.nan, d.qvel))), action)

    config = make_config("reacher-easy", "qt-tdm", "tiny", SMALL)
    env = envs.make(config.task, **config.env.overrides())
    t = train_lib.make_train(config, DivergeAt(env))
    state = t.init(jax.random.PRNGKey(0))
    state, m = jax.jit(t.run, static_argnums=2)(state, 0, 1)
    assert int(m["physics_errors"][0, 0]) == 1
    assert np.isfinite(np.asarray(state.buffer.obs)).all()
    assert np.isfinite(np.asarray(state.buffer.reward)).all()
    rewards = np.asarray(state.buffer.reward[0])
    assert np.all(rewards[5:] == 0)  # after the divergence: the last finite obs, reward 0
    # the same run on the healthy env (the module's runs) counts none
    assert np.all(runs["01"][1]["physics_errors"] == 0)


def test_an_env_not_built_from_the_config_is_refused():
    """`envs.make(config.task)` without the config's env overrides: the schedule would be sized
    for a run the config does not describe."""
    config = make_config("reacher-easy", "qt-tdm", "tiny", SMALL)  # episodes of 160 env steps
    with pytest.raises(ValueError, match="episode_length is 250, but config.env makes it 40"):
        train_lib.make_train(config, envs.make(config.task))
    mw = make_config("mw-reach-wall", "qt-tdm", "tiny")  # the paper preset's reward_scale 0.5
    with pytest.raises(ValueError, match="reward_scale is 1.0, but config.env makes it 0.5"):
        train_lib.make_train(mw, envs.make(mw.task))


def test_a_typed_key_starts_the_same_run_as_its_raw_data(trainer):
    typed, raw = jax.eval_shape(trainer.init, jax.random.key(3)), trainer.init(
        jax.random.PRNGKey(3))
    assert jax.tree.structure(typed) == jax.tree.structure(raw)
    np.testing.assert_array_equal(trainer.init(jax.random.key(3)).key, raw.key)


def test_a_state_of_another_config_is_refused_when_traced(trainer):
    config = make_config("reacher-easy", "qt-tdm", "tiny", SMALL + ["agent.num_bins=8"])
    other = train_lib.make_train(config, envs.make(config.task, **config.env.overrides()))
    state = jax.eval_shape(other.init, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="this trainer's config makes it"):
        jax.eval_shape(lambda s: trainer.run(s, 0, 1), state)
    with pytest.raises(ValueError, match="this trainer's config makes it"):
        jax.eval_shape(lambda s: trainer.evaluate(s, 0), state)
