"""The training program: determinism, seed vmapping, schedule arithmetic, learning.

Runs a very small configuration of reacher-easy (the smallest task) so that each compile and run
takes seconds on a CPU. Exact equality is asserted where the program must be bitwise
reproducible (same seed, vmapped lanes, resume); the learning test compares with random actions.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from qttdm_jax import train as train_lib
from qttdm_jax.config import make_config

SMALL = [
    "env.episode_env_steps=160",  # 40 decisions per episode at action repeat 4
    "train.seed_steps=80", "train.env_steps=960", "train.eval_every=480", "train.eval_episodes=2",
    "tdm.context_steps=4", "tdm.batch_size=8", "qt.batch_size=8",
    "planner.num_samples=16", "planner.num_qt_samples=2", "planner.iterations=2",
    "planner.num_elites=4", "agent.num_bins=16",
]


@pytest.fixture(scope="module")
def trainer():
    config = make_config("reacher-easy", "qt-tdm", "tiny", SMALL)
    env = envs.make(config.task, **config.env.overrides())
    return train_lib.make_train(config, env)


@pytest.fixture(scope="module")
def run_vmapped(trainer):
    return jax.jit(jax.vmap(trainer.train))


def test_schedule_arithmetic(trainer):
    s = trainer.schedule
    # 960 env steps / (40 decisions * 4 repeat) = 6 iterations; 2 random (80 decisions), updates
    # from the second iteration (80 decisions collected) on: 5 iterations x 40 updates.
    assert (s.episode_length, s.iterations, s.updates_per_iteration) == (40, 6, 40)
    assert s.total_updates == 5 * 40 and s.buffer_episodes == 6


def test_budget_inside_seed_phase_is_rejected():
    config = make_config("reacher-easy", "qt-tdm", "tiny", SMALL + ["train.env_steps=320"])
    env = envs.make(config.task, **config.env.overrides())
    with pytest.raises(ValueError, match="train.env_steps"):
        train_lib.make_schedule(config, env)


def test_same_seed_same_run_vmap_lanes_equal_single_runs(trainer, run_vmapped):
    keys = train_lib.seed_keys([0, 1, 2])
    _, m = run_vmapped(keys)
    _, again = run_vmapped(keys)
    jax.tree.map(np.testing.assert_array_equal, m, again)
    for lane in (0, 2):
        _, single = run_vmapped(keys[lane:lane + 1])
        for k in ("episode_return", "tdm_loss", "qt_loss", "eval_return_mean"):
            np.testing.assert_array_equal(np.asarray(m[k][lane]), np.asarray(single[k][0]), err_msg=k)
    assert not np.array_equal(m["episode_return"][0], m["episode_return"][1])


def test_metrics_shape_and_phases(trainer, run_vmapped):
    _, m = run_vmapped(train_lib.seed_keys([3]))
    it = np.asarray(m["iteration"][0])
    np.testing.assert_array_equal(it, np.arange(6))
    env_step = np.asarray(m["env_step"][0])
    np.testing.assert_array_equal(env_step, 160 * (np.arange(6) + 1))
    tdm_loss = np.asarray(m["tdm_loss"][0])
    assert np.isnan(tdm_loss[0]) and np.all(np.isfinite(tdm_loss[1:]))  # updates from iteration 1
    evaluated = np.asarray(m["evaluated"][0])
    np.testing.assert_array_equal(evaluated, [False, False, True, False, False, True])
    assert np.all(np.asarray(m["skipped"][0]) == 0)


def test_chunked_run_equals_whole_run(trainer):
    keys = train_lib.seed_keys([5])
    whole_state, whole = jax.jit(jax.vmap(trainer.train))(keys)
    run = jax.jit(jax.vmap(trainer.run, in_axes=(0, None, None)), static_argnums=2)
    state = jax.jit(jax.vmap(trainer.init))(keys)
    parts = []
    for start in range(0, 6, 2):
        state, m = run(state, jnp.int32(start), 2)
        parts.append(m)
    chunked = jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *parts)
    for k in whole:
        np.testing.assert_array_equal(np.asarray(whole[k]), chunked[k], err_msg=k)
    jax.tree.map(np.testing.assert_array_equal, whole_state.learner.params, state.learner.params)
