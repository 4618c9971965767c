"""The shared wrappers (envs/core.py) on a real MJX task, and the registry.

The task is reacher-easy (the cheapest to compile) with action repeat 4 and 12 env steps per
episode, i.e. 3 decisions, so one compiled step covers every episode-limit case. References are
independent of the wrappers: the unwrapped one-control-step env called in a plain Python loop,
and hand-written expectations. As in test_envs_dmc.py, functions are compiled once, with LLVM's
optimisation level at 0 to cut CPU compile time.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.core import AutoReset
from helpers import state_from_physics

FAST_COMPILE = {"xla_backend_optimization_level": 0}
REPEAT, DECISIONS = 4, 3


def _compile(f, *args):
    return jax.jit(f).lower(*args).compile(FAST_COMPILE)


def _finite(tree) -> bool:
    leaves = [np.asarray(x) for x in jax.tree.leaves(tree)]
    return all(np.isfinite(x).all() for x in leaves if np.issubdtype(x.dtype, np.floating))


class Fixture:
    def __init__(self):
        self.env = envs.make("reacher-easy", action_repeat=REPEAT,
                             episode_env_steps=REPEAT * DECISIONS)
        self.base = self.env.unwrapped
        self.key = jax.random.key(5)
        self.reset = _compile(self.env.reset, self.key)
        self.s0 = self.reset(self.key)
        self.a = jnp.array([0.7, -0.4], jnp.float32)
        self.step = _compile(self.env.step, self.s0, self.a)

    @functools.cached_property
    def base_step(self):
        return _compile(self.base.step, self.s0, self.a)

    @functools.cached_property
    def auto(self):
        auto = AutoReset(self.env)
        reset = _compile(auto.reset, self.key)
        s = reset(self.key)
        return auto, s, _compile(auto.step, s, self.a)


@pytest.fixture(scope="module")
def fx():
    return Fixture()


def test_out_of_range_actions_are_clipped(fx):
    wild = fx.step(fx.s0, jnp.array([3.0, -7.5], jnp.float32))
    clipped = fx.step(fx.s0, jnp.array([1.0, -1.0], jnp.float32))
    for x, y in zip(jax.tree.leaves(wild), jax.tree.leaves(clipped)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not bool(wild.info["invalid_action"]) and not bool(wild.done)
    # and the clip mattered: full torque differs from a moderate one
    assert np.abs(np.asarray(clipped.obs) - np.asarray(fx.step(fx.s0, fx.a).obs)).max() > 1e-3


@pytest.mark.parametrize("action", [0.5, [0.5], [0.5, 0.1, 0.2], [[0.5, 0.1]]])
def test_an_action_of_another_shape_is_refused(fx, action):
    """dm_control refuses a reacher action of 3 values; a scalar or [1] one was taken silently at
    action repeat 1 and changed the state's shapes, others failed deep in the physics."""
    for env in (fx.env, envs.make("reacher-easy", action_repeat=1, episode_env_steps=5)):
        with pytest.raises(ValueError, match=r"accepted shape is \(2,\)"):
            jax.eval_shape(env.step, fx.s0, jnp.asarray(action, jnp.float32))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_is_flagged_and_ends_the_episode(fx, bad):
    nxt = fx.step(fx.s0, jnp.array([0.3, bad], jnp.float32))
    assert bool(nxt.info["invalid_action"]) and bool(nxt.done) and not bool(nxt.truncated)
    assert _finite(nxt.data) and bool(jnp.all(jnp.isfinite(nxt.obs)))
    assert np.isfinite(float(nxt.reward))
    # The simulator got a zero action instead (same as stepping with zeros).
    zero = fx.step(fx.s0, jnp.zeros(2, jnp.float32))
    np.testing.assert_array_equal(np.asarray(nxt.obs), np.asarray(zero.obs))


def test_action_repeat_is_repeated_single_steps_with_summed_reward(fx):
    # The arm straight along x (finger at (0.24, 0)) swinging at 10 rad/s, i.e. 2.4 m/s along
    # +y, past a target at (0.24, 0.05): the finger is within 6 cm of it for about the first two
    # of the four control steps, so the summed reward is neither 0 nor 4.
    qpos, qvel = jnp.zeros(2, jnp.float32), jnp.array([10.0, 0.0], jnp.float32)
    target = jnp.array([0.24, 0.05], jnp.float32)
    start = _compile(lambda q, v, t: state_from_physics(fx.base, q, v, target=t),
                     qpos, qvel, target)(qpos, qvel, target)
    np.testing.assert_allclose(np.asarray(start.obs[2:4]), [0.0, 0.05], atol=1e-6)
    s, total, rewards = start, 0.0, []
    for _ in range(REPEAT):
        s = fx.base_step(s, fx.a)
        rewards.append(float(s.reward))
        total += float(s.reward)
    assert 0 < sum(rewards) < REPEAT  # it enters or leaves the target within the decision
    wrapped = fx.step(start, fx.a)
    np.testing.assert_allclose(np.asarray(wrapped.obs), np.asarray(s.obs), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(wrapped.data.qpos), np.asarray(s.data.qpos), atol=1e-6)
    assert float(wrapped.reward) == pytest.approx(total, abs=1e-6)
    assert float(wrapped.data.time) == pytest.approx(REPEAT * fx.base.control_timestep, rel=1e-6)


def test_action_repeat_one_is_one_control_step(fx):
    env1 = envs.make("reacher-easy", action_repeat=1, episode_env_steps=5)
    assert env1.action_repeat == 1 and env1.episode_length == 5
    one = jax.jit(env1.step)(fx.s0, fx.a)
    ref = fx.base_step(fx.s0, fx.a)
    np.testing.assert_allclose(np.asarray(one.obs), np.asarray(ref.obs), atol=1e-6)
    assert int(one.info["steps"]) == 1 and not bool(one.done)


def test_episode_limit_truncates_exactly_at_episode_length(fx):
    assert fx.env.episode_length == DECISIONS and fx.env.action_repeat == REPEAT
    s = fx.s0
    assert int(s.info["steps"]) == 0
    for t in range(1, DECISIONS + 1):
        s = fx.step(s, fx.a)
        last = t == DECISIONS
        assert int(s.info["steps"]) == t
        assert bool(s.done) == last and bool(s.truncated) == last
        assert not bool(s.info["invalid_action"])


def test_invalid_action_at_the_limit_is_not_a_truncation(fx):
    s = fx.s0
    for _ in range(DECISIONS - 1):
        s = fx.step(s, fx.a)
    s = fx.step(s, jnp.array([np.nan, 0.0], jnp.float32))
    assert bool(s.done) and not bool(s.truncated) and bool(s.info["invalid_action"])


def test_auto_reset_keeps_final_obs_and_starts_a_fresh_episode(fx):
    auto, s, step = fx.auto
    plain = fx.s0  # the same key: AutoReset's first episode is the plain env's episode
    np.testing.assert_array_equal(np.asarray(s.obs), np.asarray(plain.obs))
    for t in range(1, DECISIONS + 1):
        s, plain = step(s, fx.a), fx.step(plain, fx.a)
        np.testing.assert_allclose(np.asarray(s.info["final_obs"]), np.asarray(plain.obs),
                                   atol=1e-6)
        assert float(s.reward) == pytest.approx(float(plain.reward), abs=1e-6)
    assert bool(s.done) and bool(s.truncated) and int(s.info["episode"]) == 1
    assert int(s.info["steps"]) == 0
    fresh = fx.reset(jax.random.fold_in(fx.key, 1))
    np.testing.assert_array_equal(np.asarray(s.obs), np.asarray(fresh.obs))
    assert float(s.data.time) == 0.0
    # The next decision continues the new episode, not the old one.
    s, fresh = step(s, fx.a), fx.step(fresh, fx.a)
    np.testing.assert_allclose(np.asarray(s.obs), np.asarray(fresh.obs), atol=1e-6)
    assert not bool(s.done) and int(s.info["steps"]) == 1


def _diverged(state):
    """`state` with NaN velocities in its physics (what a blown-up simulation leaves)."""
    return state.replace(data=state.data.replace(qvel=jnp.full_like(state.data.qvel, jnp.nan)))


def test_physics_error_ends_the_episode_with_finite_outputs(fx):
    assert not bool(fx.step(fx.s0, fx.a).info["physics_error"])
    bad = fx.step(_diverged(fx.s0), fx.a)  # four control steps, all from non-finite physics
    assert bool(bad.done) and not bool(bad.truncated) and bool(bad.info["physics_error"])
    assert not bool(bad.info["invalid_action"]) and int(bad.info["steps"]) == 1
    assert float(bad.reward) == 0.0  # summed over the repeat: 0 at every control step
    np.testing.assert_array_equal(np.asarray(bad.obs), np.asarray(fx.s0.obs))  # last finite obs
    again = fx.step(bad, fx.a)  # the state stays broken until a reset, and says so
    assert bool(again.info["physics_error"]) and _finite((again.obs, again.reward))
    # At the episode limit it is still a termination, not a truncation.
    s = fx.step(fx.step(fx.s0, fx.a), fx.a)
    s = fx.step(_diverged(s), fx.a)
    assert int(s.info["steps"]) == DECISIONS
    assert bool(s.done) and not bool(s.truncated) and bool(s.info["physics_error"])
    # A plain reset starts a healthy episode.
    fresh = fx.step(fx.reset(fx.key), fx.a)
    assert not bool(fresh.info["physics_error"]) and not bool(fresh.done)


@pytest.mark.parametrize("fault", ["physics", "action"])
def test_auto_reset_after_a_termination_starts_a_healthy_episode(fx, fault):
    auto, s, step = fx.auto
    nan_action = jnp.array([np.nan, 0.0], jnp.float32)
    s1 = step(_diverged(s), fx.a) if fault == "physics" else step(s, nan_action)
    flag = "physics_error" if fault == "physics" else "invalid_action"
    assert bool(s1.done) and not bool(s1.truncated) and bool(s1.info[flag])
    assert int(s1.info["episode"]) == 1 and int(s1.info["steps"]) == 0
    assert _finite((s1.obs, s1.reward, s1.info["final_obs"]))
    fresh = fx.reset(jax.random.fold_in(fx.key, 1))
    np.testing.assert_array_equal(np.asarray(s1.obs), np.asarray(fresh.obs))
    # The new episode: flags clear at its first step, and it ends by the time limit.
    for t in range(1, DECISIONS + 1):
        s1, fresh = step(s1, fx.a), fx.step(fresh, fx.a)
        assert not bool(s1.info["physics_error"]) and not bool(s1.info["invalid_action"])
        assert bool(s1.done) == (t == DECISIONS) and bool(s1.truncated) == (t == DECISIONS)
        np.testing.assert_allclose(np.asarray(s1.info["final_obs"]), np.asarray(fresh.obs),
                                   atol=1e-6)


def test_registry_names_and_errors():
    assert envs.names() == ("walker-walk", "cheetah-run", "reacher-easy", "mw-drawer-open",
                            "mw-plate-slide", "mw-reach-wall", "mw-hammer", "mw-door-unlock",
                            "mw-button-press-wall")
    with pytest.raises(ValueError) as err:
        envs.make("walker-run")
    assert "walker-run" in str(err.value)
    assert all(n in str(err.value) for n in envs.names())
    with pytest.raises(ValueError) as err:
        envs.make("reacher-easy", episode_steps=10)
    assert "episode_steps" in str(err.value)
    assert "action_repeat" in str(err.value) and "episode_env_steps" in str(err.value)
    assert envs.names("dmc") == ("walker-walk", "cheetah-run", "reacher-easy")
    with pytest.raises(ValueError, match="unknown suite 'DMC': accepted values are dmc, metaworld"):
        envs.names("DMC")  # was () in silence


def test_a_spec_with_overrides_sizes_the_episode_as_the_env_does():
    from envs import registry

    # 1000 env steps at repeat 4 (paper: 2) are 250 decisions; 480 at MetaWorld's 2, 240
    assert registry.spec("walker-walk", action_repeat=4).episode_length == 250
    assert registry.spec("mw-hammer", episode_env_steps=480, workers=2).episode_length == 240
    assert registry.spec("walker-walk", action_repeat=None) == registry.spec("walker-walk")
    assert envs.make("cheetah-run", action_repeat=2).episode_length == 500
    with pytest.raises(ValueError, match="episode_env_steps=1000 is not a multiple of "
                                         "action_repeat=3 for walker-walk"):
        registry.spec("walker-walk", action_repeat=3)
    with pytest.raises(ValueError, match="'workers'.*accepted keys are .*ls_iterations"):
        registry.spec("walker-walk", workers=2)


def test_task_table_matches_the_simulators():
    """The one task table (envs/registry.py) against dm_control, MetaWorld and our envs."""
    from dm_control import suite
    from envs import registry
    for task, (domain, name) in {"walker-walk": ("walker", "walk"),
                                 "cheetah-run": ("cheetah", "run"),
                                 "reacher-easy": ("reacher", "easy")}.items():
        env = suite.load(domain, name)
        m = sum(int(np.prod(v.shape)) for v in env.observation_spec().values())
        spec = registry.spec(task)
        assert (spec.observation_size, spec.action_size) == (m, env.action_spec().shape[0]), task
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers Meta-World/MT1)
    env = gym.make("Meta-World/MT1", env_name="hammer-v3", seed=0)
    for task in registry.names("metaworld"):
        spec = registry.spec(task)
        assert (spec.observation_size, spec.action_size) == (env.observation_space.shape[0],
                                                              env.action_space.shape[0])
    # paper Table 1: action repeat 2 for walker and MetaWorld, 4 for cheetah and reacher
    assert [registry.spec(t).action_repeat for t in registry.names()] == [2, 4, 4] + [2] * 6
    for task in ("walker-walk", "cheetah-run", "reacher-easy"):
        ours, spec = envs.make(task), registry.spec(task)
        assert (ours.observation_size, ours.action_size, ours.action_repeat,
                ours.episode_length) == (spec.observation_size, spec.action_size,
                                         spec.action_repeat, spec.episode_length)
