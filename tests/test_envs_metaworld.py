"""MetaWorld through the host callback: call counts and order, lanes, references, errors.

(The ordered host call itself, without MetaWorld, is tested in test_host_call.py.)

References: a plain MetaWorld loop on `<task>-v3-goal-observable` (the same simulator, driven
directly from numpy, seeded per the documented recipe: the reset key's `jax.random.bits(key, (2,),
uint32)` as a numpy SeedSequence), MetaWorld's own scripted policies, and hand-checked counts.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.core import AutoReset
TASKS = {n: n[3:] for n in envs.names('metaworld')}

POLICIES = {
    "mw-drawer-open": "SawyerDrawerOpenV3Policy",
    "mw-plate-slide": "SawyerPlateSlideV3Policy",
    "mw-reach-wall": "SawyerReachWallV3Policy",
    "mw-hammer": "SawyerHammerV3Policy",
    "mw-door-unlock": "SawyerDoorUnlockV3Policy",
    "mw-button-press-wall": "SawyerButtonPressWallV3Policy",
}


class Reference:
    """A plain MetaWorld environment stepped from numpy, seeded as our reset documents."""

    def __init__(self, task: str, max_path_length: int):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        self.env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-v3-goal-observable"](seed=0)
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.env.max_path_length = max_path_length

    def reset(self, key) -> np.ndarray:
        words = [int(w) for w in np.asarray(jax.random.bits(key, (2,), jnp.uint32))]
        self.env.np_random = np.random.Generator(np.random.PCG64(np.random.SeedSequence(words)))
        obs, _ = self.env.reset()
        return obs

    def decision(self, action, repeat: int):
        total = 0.0
        for _ in range(repeat):
            obs, r, _, _, info = self.env.step(np.asarray(action, np.float32))
            total += r
        return obs, total, float(info["success"])


def rollout(env, state, actions):
    """actions [T, ...] -> (final state, (obs, reward, success, done) stacked over T)."""

    def body(s, a):
        s = env.step(s, a)
        return s, (s.obs, s.reward, s.info["success"], s.done)

    return jax.lax.scan(body, state, actions)


def record_steps(monkeypatch, env):
    """Wraps the pool's step so each host call's lanes and actions are recorded in order."""
    pool = env.unwrapped.pool
    calls = []
    inner = pool.step

    def step(lanes, gens, ts, actions, repeat):
        calls.append((np.array(lanes), np.array(actions), repeat))
        return inner(lanes, gens, ts, actions, repeat)

    monkeypatch.setattr(pool, "step", step)
    return calls


# ---- factory and registry ---------------------------------------------------------------------

def test_registry_defaults_and_override_errors():
    assert set(TASKS) <= set(envs.names())
    env = envs.make("mw-hammer")
    assert (env.observation_size, env.action_size) == (39, 4)
    assert (env.action_repeat, env.episode_length) == (2, 100)
    assert env.unwrapped.pool.max_path_length == 200
    env = envs.make("mw-drawer-open", action_repeat=4, episode_env_steps=400, reward_scale=0.5)
    assert (env.action_repeat, env.episode_length, env.unwrapped.reward_scale) == (4, 100, 0.5)
    assert env.unwrapped.pool.max_path_length == 400

    with pytest.raises(ValueError, match="mw-nope.*valid names are.*mw-hammer"):
        envs.make("mw-nope")
    for bad in (dict(frame_skip=3), dict(parallel="gpu")):  # parallel: thread shards are gone
        with pytest.raises(ValueError, match=f"'{next(iter(bad))}'.*accepted keys are "
                                             "action_repeat, episode_env_steps, reward_scale"):
            envs.make("mw-hammer", **bad)
    with pytest.raises(ValueError, match="episode_env_steps=200.*action_repeat=3"):
        envs.make("mw-plate-slide", action_repeat=3)
    # a scale of 0 or below would train on no reward or the reverse of it (the config refuses
    # them as well, with the same message)
    for bad in (dict(action_repeat=0), dict(episode_env_steps=2.5), dict(reward_scale="x"),
                dict(reward_scale=0), dict(reward_scale=-0.5), dict(max_lanes=0),
                dict(workers=True)):
        with pytest.raises(ValueError, match=f"invalid {next(iter(bad))}="):
            envs.make("mw-reach-wall", **bad)


def test_control_timestep_matches_metaworld():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    sim = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["door-unlock-v3-goal-observable"](seed=0)
    assert envs.make("mw-door-unlock").unwrapped.control_timestep == pytest.approx(sim.dt)


# ---- host calls: one per decision, whole batch, program order ----------------------------------

def test_one_ordered_host_call_per_decision_matches_plain_loop(monkeypatch):
    env = envs.make("mw-hammer", episode_env_steps=20)
    calls = record_steps(monkeypatch, env)
    keys = jax.random.split(jax.random.key(1), 3)
    actions = jax.random.uniform(jax.random.key(2), (3, 5, 4), minval=-1.0, maxval=1.0)

    state0 = jax.jit(jax.vmap(env.reset))(keys)
    final, (obs, rew, succ, done) = jax.jit(jax.vmap(rollout, in_axes=(None, 0, 0)),
                                            static_argnums=0)(env, state0, actions)
    jax.block_until_ready(obs)

    assert len(calls) == 5  # one per decision for the whole batch, the repeat fused
    for t, (lanes, acts, repeat) in enumerate(calls):
        assert repeat == 2 and lanes.shape == (3,)
        np.testing.assert_array_equal(acts, np.asarray(actions[:, t]))  # in step order
    assert obs.dtype == jnp.float32 and obs.shape == (3, 5, 39)
    assert rew.dtype == jnp.float32 and succ.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(final.data["t"]), 10)
    assert not np.any(np.asarray(done))

    for lane in range(3):  # every lane equals the plain loop with the same seed and actions
        ref = Reference("hammer", 20)
        np.testing.assert_array_equal(np.asarray(state0.obs[lane]),
                                      ref.reset(keys[lane]).astype(np.float32))
        for t in range(5):
            o, r, s = ref.decision(actions[lane, t], 2)
            np.testing.assert_array_equal(np.asarray(obs[lane, t]), o.astype(np.float32))
            np.testing.assert_allclose(float(rew[lane, t]), r, rtol=1e-6)
            assert float(succ[lane, t]) == s


def test_nested_vmap_and_unbatched_are_single_calls(monkeypatch):
    env = envs.make("mw-reach-wall", episode_env_steps=20)
    calls = record_steps(monkeypatch, env)
    keys = jax.random.split(jax.random.key(3), 6).reshape(2, 3)
    actions = jax.random.uniform(jax.random.key(4), (2, 3, 4, 4), minval=-1.0, maxval=1.0)
    nested = jax.jit(jax.vmap(jax.vmap(rollout, in_axes=(None, 0, 0)), in_axes=(None, 0, 0)),
                     static_argnums=0)
    state = jax.jit(jax.vmap(jax.vmap(env.reset)))(keys)
    _, (obs, *_rest) = nested(env, state, actions)
    jax.block_until_ready(obs)
    assert [c[0].shape for c in calls] == [(6,)] * 4  # seeds x envs flattened into one call
    for t, (_, acts, _) in enumerate(calls):
        np.testing.assert_array_equal(acts, np.asarray(actions[:, :, t]).reshape(6, 4))

    calls.clear()
    one = jax.jit(env.reset)(keys[1, 2])
    _, (obs1, *_rest) = jax.jit(rollout, static_argnums=0)(env, one, actions[1, 2])
    assert [c[0].shape for c in calls] == [(1,)] * 4
    assert obs1.shape == (4, 39)
    # Same key, same actions: the unbatched lane repeats the nested batch's lane (1, 2).
    np.testing.assert_array_equal(np.asarray(obs1), np.asarray(obs[1, 2]))

    # AutoReset under the nested vmap: masked_reset is one call for all 6 lanes, made only on
    # the decision that ends the episodes (the 10th), skipped on the other 9.
    auto = AutoReset(env)
    pool = env.unwrapped.pool
    resets = []
    inner = pool.masked_reset

    def masked_reset(lanes, gens, done, seeds):
        resets.append(np.array(done))
        return inner(lanes, gens, done, seeds)

    monkeypatch.setattr(pool, "masked_reset", masked_reset)
    calls.clear()
    s = jax.jit(jax.vmap(jax.vmap(auto.reset)))(keys)
    s, (_, _, _, done) = nested(auto, s, jnp.zeros((2, 3, 10, 4)))
    assert len(calls) == 10 and [d.tolist() for d in resets] == [[True] * 6]
    assert bool(np.all(done[:, :, -1])) and not bool(np.any(done[:, :, :-1]))
    assert np.asarray(s.data["t"]).tolist() == [[0] * 3] * 2


# ---- lanes: determinism, goals, sharing, bounded growth ----------------------------------------

def test_same_key_same_episode_different_keys_different_goals():
    env = envs.make("mw-plate-slide", episode_env_steps=10)
    ka, kb, kc = jax.random.split(jax.random.key(5), 3)
    actions = jax.random.uniform(jax.random.key(6), (5, 4), minval=-1.0, maxval=1.0)
    reset = jax.jit(jax.vmap(env.reset))
    run = jax.jit(jax.vmap(rollout, in_axes=(None, 0, None)), static_argnums=0)

    s = reset(jnp.stack([ka, kb, ka]))
    _, (obs, rew, _, _) = run(env, s, actions)
    np.testing.assert_array_equal(np.asarray(s.obs[0]), np.asarray(s.obs[2]))
    np.testing.assert_array_equal(np.asarray(obs[0]), np.asarray(obs[2]))
    np.testing.assert_array_equal(np.asarray(rew[0]), np.asarray(rew[2]))
    assert not np.allclose(s.obs[0, -3:], s.obs[1, -3:])  # goal (last 3 entries) re-drawn

    # Later, in whatever lanes the pool hands out after other episodes: the same episodes.
    s2 = reset(jnp.stack([kc, ka]))
    _, (obs2, _, _, _) = run(env, s2, actions)
    np.testing.assert_array_equal(np.asarray(obs2[1]), np.asarray(obs[0]))
    goals = {tuple(np.asarray(g)) for g in (s.obs[0, -3:], s.obs[1, -3:], s2.obs[0, -3:])}
    assert len(goals) == 3

    # reward_scale multiplies MetaWorld's reward and nothing else (0.5: the authors' scaling).
    half = envs.make("mw-plate-slide", episode_env_steps=10, reward_scale=0.5)
    sh = jax.vmap(half.reset)(jnp.stack([ka]))
    _, (obs_h, rew_h, _, _) = run(half, sh, actions)
    np.testing.assert_array_equal(np.asarray(obs_h[0]), np.asarray(obs[0]))
    np.testing.assert_allclose(np.asarray(rew_h[0]), 0.5 * np.asarray(rew[0]), rtol=1e-6)


def test_two_programs_share_an_env_without_corrupting_lanes():
    env = envs.make("mw-door-unlock", episode_env_steps=8)
    shared_train, shared_eval = [], []
    keys_train = jax.random.split(jax.random.key(7), 2)
    keys_eval = jax.random.split(jax.random.key(8), 3)
    a_train = jax.random.uniform(jax.random.key(9), (2, 4), minval=-1.0, maxval=1.0)
    a_eval = -a_train[0]

    step_train = jax.jit(jax.vmap(env.step))
    step_eval = jax.jit(jax.vmap(env.step, in_axes=(0, None)))
    reset = jax.jit(jax.vmap(env.reset))
    st, se = reset(keys_train), reset(keys_eval)
    for _ in range(4):  # interleaved, as collection and evaluation would be
        st = step_train(st, a_train)
        se = step_eval(se, a_eval)
        shared_train.append(np.asarray(st.obs))
        shared_eval.append(np.asarray(se.obs))

    for keys, acts, got, in_axes in ((keys_train, a_train, shared_train, 0),
                                     (keys_eval, a_eval, shared_eval, None)):
        alone = envs.make("mw-door-unlock", episode_env_steps=8)  # independent pool
        s = jax.jit(jax.vmap(alone.reset))(keys)
        step = jax.jit(jax.vmap(alone.step, in_axes=(0, in_axes)))
        for t in range(4):
            s = step(s, acts)
            np.testing.assert_array_equal(np.asarray(s.obs), got[t])


def test_repeated_episodes_reuse_lanes_and_the_pool_is_bounded():
    env = envs.make("mw-reach-wall", episode_env_steps=2, action_repeat=2)  # 1 decision
    pool = env.unwrapped.pool
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    zeros = jnp.zeros((3, 4))
    for i in range(6):  # evaluation-style: reset, play the episode to its end, drop the State
        s = step(reset(jax.random.split(jax.random.key(i), 3)), zeros)
        assert bool(np.all(s.done))
    assert pool.num_lanes == 3

    # AutoReset: thousands of episodes would reset lanes in place; a few hundred decisions here.
    auto = AutoReset(env)
    s = jax.jit(jax.vmap(auto.reset))(jax.random.split(jax.random.key(10), 3))
    run = jax.jit(jax.vmap(rollout, in_axes=(None, 0, None)), static_argnums=0)
    s, (_, _, _, done) = run(auto, s, jnp.zeros((15, 4)))
    assert int(np.sum(done)) == 45 and int(s.info["episode"][0]) == 15
    assert pool.num_lanes == 3  # AutoReset's reset took the finished lanes, then kept them

    # Unfinished episodes abandoned: never more than max_lanes simulators, stale States raise.
    small = envs.make("mw-reach-wall", episode_env_steps=10, max_lanes=4)
    sreset = jax.jit(jax.vmap(small.reset))
    first = sreset(jax.random.split(jax.random.key(11), 3))
    for i in range(3):
        sreset(jax.random.split(jax.random.key(12 + i), 3))
    assert small.unwrapped.pool.num_lanes == 4
    with pytest.raises(Exception, match=r"mw-reach-wall: lane \d is stale in step.*max_lanes=4"):
        jax.block_until_ready(jax.jit(jax.vmap(small.step))(first, zeros).obs)


def test_a_reset_of_more_lanes_than_max_lanes_runs_them_all():
    # 13 vmapped seeds evaluating 10 episodes each reset 130 lanes at once (past the default
    # 128): the run died at its first evaluation. Here 5 lanes at once with max_lanes=2.
    env = envs.make("mw-reach-wall", episode_env_steps=10, max_lanes=2)
    keys = jax.random.split(jax.random.key(21), 5)
    actions = jax.random.uniform(jax.random.key(22), (5, 4), minval=-1.0, maxval=1.0)
    s0 = jax.jit(jax.vmap(env.reset))(keys)
    s1 = jax.jit(jax.vmap(env.step))(s0, actions)
    assert env.unwrapped.pool.num_lanes == 5
    ref = Reference("reach-wall", 10)
    for lane in range(5):
        np.testing.assert_allclose(np.asarray(s0.obs[lane]), ref.reset(keys[lane]), rtol=1e-6)
        obs, reward, _ = ref.decision(actions[lane], env.action_repeat)
        np.testing.assert_allclose(np.asarray(s1.obs[lane]), obs, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(float(s1.reward[lane]), reward, rtol=1e-5)


def test_auto_reset_resets_only_done_lanes():
    env = AutoReset(envs.make("mw-button-press-wall"))
    keys = jax.random.split(jax.random.key(13), 2)
    s0 = jax.jit(jax.vmap(env.reset))(keys)
    act = jnp.array([[jnp.nan, 0.0, 0.0, 0.0], [0.3, -0.2, 0.1, 1.0]])
    s1 = jax.jit(jax.vmap(env.step))(s0, act)
    assert bool(s1.done[0]) and not bool(s1.done[1])
    assert bool(s1.info["invalid_action"][0]) and not bool(s1.truncated[0])

    # Lane 0: new episode seeded by fold_in(reset key, 1); lane 1: its episode goes on.
    ref = Reference("button-press-wall", 200)
    np.testing.assert_array_equal(np.asarray(s1.obs[0]),
                                  ref.reset(jax.random.fold_in(keys[0], 1)).astype(np.float32))
    ref.reset(keys[1])
    o, _, _ = ref.decision(act[1], 2)
    np.testing.assert_array_equal(np.asarray(s1.obs[1]), o.astype(np.float32))
    assert s1.data["t"].tolist() == [0, 2] and s1.info["steps"].tolist() == [0, 1]
    # The NaN never reached the simulator: the zero action was played instead.
    ref.reset(keys[0])
    o, _, _ = ref.decision(np.zeros(4), 2)
    np.testing.assert_array_equal(np.asarray(s1.info["final_obs"][0]), o.astype(np.float32))


def test_invalid_action_flags_only_its_step_and_the_next_episode_truncates():
    # 10 decisions per episode; lane 0 plays NaN at decision 3, lane 1 never does.
    env = AutoReset(envs.make("mw-reach-wall", episode_env_steps=20))
    clean = AutoReset(envs.make("mw-reach-wall", episode_env_steps=20))  # own pool, same keys
    keys = jax.random.split(jax.random.key(23), 2)
    actions = np.asarray(jax.random.uniform(jax.random.key(24), (2, 22, 4), minval=-1.0,
                                            maxval=1.0))
    nan_actions = actions.copy()
    nan_actions[0, 3, 1] = np.nan

    def run(e, acts):
        def body(s, a):
            s = e.step(s, a)
            return s, (s.obs, s.reward, s.done, s.truncated, s.info["invalid_action"],
                       s.info["steps"], s.info["final_obs"], s.info["physics_error"])
        s = jax.jit(jax.vmap(e.reset))(keys)
        return jax.jit(jax.vmap(lambda s, a: jax.lax.scan(body, s, a)))(s, jnp.asarray(acts))[1]

    obs, rew, done, trunc, invalid, steps, final, phys = map(np.asarray, run(env, nan_actions))
    assert not phys.any()
    # Hand-computed schedule: lane 0 ends at decision 3 (terminated by the NaN), its next
    # episode runs decisions 4..13 and ends at the limit, the one after ends at 23 (not reached);
    # lane 1 ends at decisions 9 and 19, truncated both times.
    ends = {0: {3: False, 13: True}, 1: {9: True, 19: True}}  # decision -> truncated
    for lane in (0, 1):
        for t in range(22):
            end = t in ends[lane]
            assert bool(done[lane, t]) == end, (lane, t)
            assert bool(trunc[lane, t]) == (end and ends[lane][t]), (lane, t)
            assert bool(invalid[lane, t]) == (lane == 0 and t == 3), (lane, t)
    assert steps[0, 3] == 0 and steps[0, 4] == 1 and steps[0, 12] == 9 and steps[0, 13] == 0
    # The new episode of lane 0 is the one seeded by fold_in(reset key, 1) ...
    ref = Reference("reach-wall", 20)
    np.testing.assert_array_equal(obs[0, 3], ref.reset(jax.random.fold_in(keys[0], 1))
                                  .astype(np.float32))
    for t in range(4, 14):
        o, r, _ = ref.decision(actions[0, t], 2)
        got = final[0, t] if t == 13 else obs[0, t]
        np.testing.assert_array_equal(got, o.astype(np.float32))
        np.testing.assert_allclose(rew[0, t], r, rtol=1e-6)
    # ... and lane 1 is the same as in a run where lane 0 never played NaN.
    c_obs, c_rew, c_done, c_trunc, c_invalid, _, _, _ = map(np.asarray, run(clean, actions))
    np.testing.assert_array_equal(obs[1], c_obs[1])
    np.testing.assert_array_equal(rew[1], c_rew[1])
    np.testing.assert_array_equal(done[1], c_done[1])
    np.testing.assert_array_equal(trunc[1], c_trunc[1])
    assert not c_invalid.any()


def test_mujoco_divergence_is_a_physics_error_and_the_next_episode_is_healthy(tmp_path,
                                                                             monkeypatch):
    # MuJoCo C resets a simulation whose velocity passes 1e10 (with a warning) and MetaWorld
    # then returns finite, healthy-looking observations: the host must report it.
    monkeypatch.chdir(tmp_path)  # the warning goes to ./MUJOCO_LOG.TXT, not the checkout's
    env = AutoReset(envs.make("mw-reach-wall", episode_env_steps=20))
    pool = env.unwrapped.pool
    keys = jax.random.split(jax.random.key(25), 2)
    act = jnp.array([[0.2, -0.1, 0.3, 0.0], [0.5, 0.5, -0.5, 1.0]])
    step = jax.jit(jax.vmap(env.step))
    s0 = jax.jit(jax.vmap(env.reset))(keys)
    s1 = step(s0, act)
    assert not np.asarray(s1.info["physics_error"]).any()
    pool._start().local.envs[int(s1.data["lane"][0])].data.qvel[:] = 1e11  # blow lane 0 up
    s2 = step(s1, act)
    assert s2.info["physics_error"].tolist() == [True, False]
    assert s2.done.tolist() == [True, False] and s2.truncated.tolist() == [False, False]
    assert not np.asarray(s2.info["invalid_action"]).any()
    assert float(s2.reward[0]) == 0.0 and float(s2.info["success"][0]) == 0.0
    np.testing.assert_array_equal(np.asarray(s2.info["final_obs"][0]), np.asarray(s1.obs[0]))
    ref = Reference("reach-wall", 20)  # lane 0 starts the episode of fold_in(key, 1)
    np.testing.assert_array_equal(np.asarray(s2.obs[0]),
                                  ref.reset(jax.random.fold_in(keys[0], 1)).astype(np.float32))
    ref1 = Reference("reach-wall", 20)  # lane 1 goes on as a plain loop does
    ref1.reset(keys[1])
    for a in (act[1], act[1]):
        o, r, _ = ref1.decision(a, 2)
    np.testing.assert_array_equal(np.asarray(s2.obs[1]), o.astype(np.float32))
    s3 = step(s2, act)
    assert not np.asarray(s3.info["physics_error"]).any() and not np.asarray(s3.done).any()
    o, r, _ = ref.decision(act[0], 2)
    np.testing.assert_array_equal(np.asarray(s3.obs[0]), o.astype(np.float32))
    np.testing.assert_allclose(float(s3.reward[0]), r, rtol=1e-6)


def test_invalid_action_is_flagged_and_out_of_range_actions_are_clipped(monkeypatch):
    env = envs.make("mw-hammer")
    calls = record_steps(monkeypatch, env)
    key = jax.random.key(14)
    step = jax.jit(jax.vmap(env.step))
    s = jax.vmap(env.reset)(jnp.stack([key, key, key]))
    acts = jnp.array([[jnp.inf, 0.0, 0.0, 0.0], [5.0, -7.0, 0.5, 3.0], [1.0, -1.0, 0.5, 1.0]])
    s = step(s, acts)
    assert s.info["invalid_action"].tolist() == [True, False, False]
    assert s.done.tolist() == [True, False, False] and s.truncated.tolist() == [False] * 3
    np.testing.assert_array_equal(np.asarray(s.obs[1]), np.asarray(s.obs[2]))
    # MetaWorld clips xyz itself, so equal observations alone would not show our clip: what
    # reaches the simulator must already lie in [-1, 1] (the invalid lane's action is zeros)
    (_, sent, _), = calls
    np.testing.assert_array_equal(sent[1:], [[1.0, -1.0, 0.5, 1.0]] * 2)


# ---- errors surface with the task and the lane --------------------------------------------------

def test_simulator_and_receipt_errors_name_task_and_lane():
    env = envs.make("mw-hammer", episode_env_steps=4)  # 2 decisions
    pool = env.unwrapped.pool
    step = jax.jit(jax.vmap(env.step))
    keys = jax.random.split(jax.random.key(15), 2)
    zeros = jnp.zeros((2, 4))
    s = jax.jit(jax.vmap(env.reset))(keys)
    s = step(step(s, zeros), zeros)
    assert bool(np.all(s.done))

    # Past MetaWorld's own truncation its step raises ValueError; we report task, lane and cause.
    with pytest.raises(Exception) as info:
        jax.block_until_ready(step(s, zeros).obs)
    msg = str(info.value)
    assert "mw-hammer: MetaWorld hammer-v3 raised in step of lane 0" in msg
    assert "env step 4 of 4" in msg and "You must reset the env manually" in msg
    assert "1 more lanes" in msg
    assert "raised in step of lane 0" in str(pool.last_error)

    # The failed lanes must be reset; a fresh reset works and reuses them.
    with pytest.raises(Exception, match=r"lane 1 cannot step: MetaWorld raised"):
        jax.block_until_ready(jax.jit(env.step)(jax.tree.map(lambda x: x[1], s),
                                                jnp.zeros(4)).obs)
    s = jax.jit(jax.vmap(env.reset))(keys)
    assert pool.num_lanes == 2

    fresh = step(s, zeros)
    with pytest.raises(Exception, match=r"mw-hammer: lane 0 is at env step 2 .* says 0.*cannot "
                                        r"branch or rewind"):
        jax.block_until_ready(step(s, zeros).obs)  # the old State again: a replay
    with pytest.raises(Exception, match=r"mw-hammer: lane 1 appears 2 times in one step batch"):
        one = jax.tree.map(lambda x: x[1], fresh)
        jax.block_until_ready(jax.jit(jax.vmap(env.step, in_axes=(None, 0)))(one, zeros).obs)
    never = jax.tree.map(jnp.zeros_like, fresh)
    with pytest.raises(Exception, match=r"mw-hammer: lane 0 was never reset"):
        jax.block_until_ready(step(never, zeros).obs)


# ---- MetaWorld's scripted policies succeed through our env --------------------------------------

@pytest.mark.parametrize("name", list(POLICIES))
def test_scripted_policy_succeeds(name):
    import metaworld.policies

    policy = getattr(metaworld.policies, POLICIES[name])()
    env = envs.make(name)  # the paper's settings: repeat 2, 200 env steps
    keys = jax.random.split(jax.random.key(16), 2)
    s = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    ever = np.zeros(2, bool)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Constant(s) may be too high": MetaWorld clips
        for _ in range(env.episode_length):
            obs = np.asarray(s.obs)
            assert obs.dtype == np.float32 and obs.shape == (2, 39)
            a = np.stack([policy.get_action(o) for o in obs]).astype(np.float32)
            s = step(s, a)
            ever |= np.asarray(s.info["success"]) > 0
    assert bool(np.all(s.done)) and bool(np.all(s.truncated))
    assert ever.all(), f"{name}: success {ever}"
    if name != "mw-button-press-wall":  # its policy lets go of the button late in some episodes
        assert np.all(np.asarray(s.info["success"]) == 1.0), "success at the episode's last step"


# ---- parallel shards give the serial results ----------------------------------------------------

def test_parallel_shards_match_serial():
    keys = jax.random.split(jax.random.key(17), 4)
    actions = jax.random.uniform(jax.random.key(18), (4, 3, 4), minval=-1.0, maxval=1.0)
    out = {}
    for workers in (1, 2):
        env = envs.make("mw-drawer-open", workers=workers)
        s = jax.jit(jax.vmap(env.reset))(keys)
        _, (obs, rew, _, _) = jax.jit(jax.vmap(rollout, in_axes=(None, 0, 0)),
                                      static_argnums=0)(env, s, actions)
        out[workers] = (np.asarray(obs), np.asarray(rew))
        if workers == 2:
            shards = [lane.shard for lane in env.unwrapped.pool._lanes]
            assert sorted(shards) == [0, 0, 1, 1]
        env.unwrapped.close()
    np.testing.assert_array_equal(out[1][0], out[2][0])
    np.testing.assert_array_equal(out[1][1], out[2][1])


@pytest.mark.slow
def test_thousand_episodes_keep_host_memory_flat():
    import resource

    env = AutoReset(envs.make("mw-drawer-open", episode_env_steps=2))  # 1 decision per episode
    pool = env.unwrapped.pool
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(19), 2))
    run = jax.jit(jax.vmap(rollout, in_axes=(None, 0, None)), static_argnums=0)
    s, _ = run(env, s, jnp.zeros((100, 4)))  # warm up allocator and caches
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for _ in range(5):
        s, (_, _, _, done) = run(env, s, jnp.zeros((100, 4)))
    assert int(s.info["episode"][0]) == 600 and pool.num_lanes == 2
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    assert grown_mb < 50, f"peak RSS grew {grown_mb:.0f} MB over 1000 episodes (2 lanes x 500)"


@pytest.mark.slow
def test_dead_worker_process_is_an_error_not_a_hang():
    import os
    import signal

    env = envs.make("mw-hammer", workers=2)
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(20), 2))
    pool = env.unwrapped.pool
    worker = pool._shards[1].proc
    os.kill(worker.pid, signal.SIGKILL)
    worker.join(timeout=10)
    step = jax.jit(jax.vmap(env.step))
    with pytest.raises(Exception, match=r"mw-hammer: worker process 1 died"):
        jax.block_until_ready(step(s, jnp.zeros((2, 4))).obs)
    with pytest.raises(Exception, match=r"lane 0 cannot step: another part of its batch failed"):
        jax.block_until_ready(step(s, jnp.zeros((2, 4))).obs)
    assert [lane.failure for lane in pool._lanes][1] == "its worker process 1 died"
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(20), 2))  # a new worker
    assert bool(np.all(np.isfinite(np.asarray(step(s, jnp.zeros((2, 4))).obs))))
    env.unwrapped.close()


def test_a_worker_that_cannot_start_is_an_error_and_closes(tmp_path, monkeypatch):
    # spawn reads the working directory; one deleted under the process (as the device tool's
    # re-sync did to a lease's checkout) must give the shard's error, and closing must still work
    from envs.metaworld_shards import ShardError, Shards

    gone = tmp_path / "gone"
    gone.mkdir()
    monkeypatch.chdir(gone)
    gone.rmdir()
    shards = Shards(dict, workers=2, name="t")
    with pytest.raises(ShardError, match=r"worker process 1 could not start: FileNotFoundError"):
        shards.run("copy", [(0, ()), (1, ())])
    monkeypatch.chdir(tmp_path)  # the next call starts the worker
    assert shards.run("copy", [(0, ()), (1, ())]) == [{}, {}]
    shards.close()
