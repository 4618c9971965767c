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
from qttdm_jax.config import make_config, override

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
    """... and the error names the seed phase that fits the budget: 320 env steps are 2
    iterations of 40 decisions, so at most 1 iteration's 40 decisions of random actions."""
    config = make_config("reacher-easy", "qt-tdm", "tiny", SMALL + ["train.env_steps=320"])
    env = envs.make(config.task, **config.env.overrides())
    with pytest.raises(ValueError, match=r"train.env_steps.*e\.g\. train.seed_steps=40 for this"):
        train_lib.make_schedule(config, env)
    s = train_lib.make_schedule(override(config, ("train.seed_steps", 40)), env)
    assert (s.iterations, s.updates_per_iteration) == (2, 40)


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


def test_a_recording_evaluation_returns_the_states_of_its_own_first_episode(trainer, runs):
    """What a DMC video draws: with record=True the evaluation returns episode 0's MJX states;
    reacher's observation formula (dm_control's, tested against it in test_envs_dmc) applied to
    each of them gives that episode's observations, and recording changes no result."""
    state, _ = runs["01"]
    i = jnp.int32(trainer.schedule.eval_iterations[0])
    plain = jax.device_get(jax.jit(jax.vmap(trainer.evaluate, in_axes=(0, None)))(state, i))
    rec = jax.device_get(jax.jit(jax.vmap(lambda st, j: trainer.evaluate(st, j, True),
                                          in_axes=(0, None)))(state, i))
    assert set(rec) - set(plain) == {"eval_first_data"}
    for k in plain:
        np.testing.assert_array_equal(rec[k], plain[k], err_msg=k)
    base = trainer.env.unwrapped
    for si in range(len(state.key)):
        data = jax.tree.map(lambda x: x[si], rec["eval_first_data"])
        obs = np.asarray(jax.vmap(base._observe)(data))
        assert obs.shape[0] == trainer.schedule.episode_length
        np.testing.assert_allclose(obs, rec["eval_first_obs"][si][1:], atol=1e-6)
    # and the states are those of one episode: the fingertip moves between decisions
    assert np.abs(np.diff(np.asarray(rec["eval_first_data"].qpos[0]), axis=0)).max() > 1e-3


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


def _training_episode_keys(seed, iteration, envs_per_seed=1):
    """[(reset key, step key)] of the training episodes of `iteration` of the run of `seed`,
    derived here as train.py documents it, not by its helpers: Trainer.init splits the seed's key
    into (learner, run); _iteration splits fold_in(run, i) into (collect, update); _collect splits
    collect into one key per env (_episode_keys); _episode splits that into (reset, steps)
    (_reset_and_steps), and decision t draws from fold_in(steps, t)."""
    run_key = jax.random.split(jax.random.PRNGKey(seed))[1]
    collect = jax.random.split(jax.random.fold_in(run_key, iteration))[0]
    return [tuple(jax.random.split(k)) for k in jax.random.split(collect, envs_per_seed)]


@pytest.fixture(scope="module")
def replay_episode():
    """Replays stored action bins through an env built here (not the trainer's), decision by
    decision in a Python loop: (reset key, bins [T, N]) -> (obs [T+1, M], reward [T], success
    and physics_error [T] of each decision)."""
    config = make_config("reacher-easy", "qt-tdm", "tiny", SMALL)
    env = envs.make(config.task, **config.env.overrides())
    k = config.agent.num_bins
    reset, step = jax.jit(env.reset), jax.jit(env.step)

    def replay(reset_key, action_bins):
        es = reset(reset_key)
        obs, rew, succ, err = [np.asarray(es.obs)], [], [], []
        for b in np.asarray(action_bins, np.int64):
            assert np.all((b >= 0) & (b < k))
            # bin b stands for -1 + 2 b / (K - 1) (bins.py), computed here in numpy
            es = step(es, ((2.0 * b - (k - 1)) / (k - 1)).astype(np.float32))
            obs.append(np.asarray(es.obs))
            rew.append(np.asarray(es.reward))
            succ.append(np.asarray(es.info["success"]))
            err.append(np.asarray(es.info["physics_error"]))
        return np.stack(obs), np.stack(rew), np.stack(succ), np.stack(err)

    return replay


def _uniform_draws(step_key, decisions, action_size, num_bins):
    """The seed phase's bins of an episode: uniform over [0, K) from fold_in(steps, t)."""
    return np.stack([np.asarray(jax.random.randint(jax.random.fold_in(step_key, t),
                                                   (action_size,), 0, num_bins, jnp.int32))
                     for t in range(decisions)])


def test_the_buffer_holds_the_episodes_the_env_produced(runs, trainer, replay_episode):
    """Every stored episode of the module's run (seed phase and planning) is what the env does
    under the stored action bins: replayed from the episode's reset key through an env built
    here, its observations (s_0 .. s_T) and rewards (r_0 .. r_{T-1}) are the stored ones, and
    the logged episode_return and success are the replay's return and last-step success. The
    seed phase's bins are the uniform draws over all K bins; the planner's are not."""
    state, m = runs["01"]
    T, K = trainer.schedule.episode_length, trainer.config.agent.num_bins
    N = trainer.action_size
    buf = jax.tree.map(np.asarray, state.buffer)
    assert np.all(buf.count == ITERATIONS)  # capacity ITERATIONS, 1 env: slot i = iteration i
    seed_bins = []
    for lane, seed in enumerate((0, 1)):
        np.testing.assert_array_equal(
            np.asarray(state.key[lane]), np.asarray(jax.random.split(jax.random.PRNGKey(seed))[1]))
        for i in range(ITERATIONS):
            ((k_reset, k_steps),) = _training_episode_keys(seed, i)
            stored_bins = buf.action_bins[lane, i]
            obs, rew, succ, err = replay_episode(k_reset, stored_bins)
            where = f"seed {seed} iteration {i}"
            assert obs.shape == buf.obs[lane, i].shape == (T + 1, trainer.obs_size)
            assert not err.any(), where
            # one compiled episode (vmapped, scanned) against single jitted steps: rounding only
            np.testing.assert_allclose(buf.obs[lane, i], obs, rtol=1e-5, atol=1e-5,
                                       err_msg=where)
            np.testing.assert_allclose(buf.reward[lane, i], rew, rtol=1e-6, atol=1e-6,
                                       err_msg=where)
            np.testing.assert_allclose(m["episode_return"][lane, i, 0], rew.sum(), rtol=1e-6,
                                       err_msg=where)
            np.testing.assert_allclose(buf.episode_return[lane, i], rew.sum(), rtol=1e-6,
                                       err_msg=where)
            assert m["success"][lane, i, 0] == succ[-1], where
            draws = _uniform_draws(k_steps, T, N, K)
            if i < SEED_PHASE:
                np.testing.assert_array_equal(stored_bins, draws, err_msg=where)
                seed_bins.append(stored_bins)
            else:  # planned: agrees with the uniform draws only by chance (1 in K)
                assert np.mean(stored_bins == draws) < 0.3, where
    # the seed phase's bins cover all K bins about evenly (chi-square, 15 dof: p = 0.001 at 37.7)
    counts = np.bincount(np.concatenate(seed_bins).ravel(), minlength=K)
    assert counts.shape == (K,) and np.all(counts > 0), counts
    expected = counts.sum() / K
    assert np.sum((counts - expected) ** 2 / expected) < 37.7, counts
    # the reward is not all zeros, so the reward comparisons above compare something
    assert buf.reward.sum() > 0


def test_the_qt_agents_epsilon_greedy_follows_the_runs_decision_count():
    """The model-free agent's training actions are whole uniform random actions with probability
    epsilon(d), d the run's decision index (iteration * T + t, not t within the episode), falling
    from 1.0 to 0.01 over the budget's decisions (epsilon_decay=1): each decision's coin and
    random action are recomputed here from its key, as train.py documents the derivation
    (fold_in(steps, t) -> (act, eps); eps -> (coin, action))."""
    config = make_config("reacher-easy", "qt", "tiny", SMALL + ["planner.epsilon_decay=1.0"])
    env = envs.make(config.task, **config.env.overrides())
    t = train_lib.make_train(config, env)
    T, K, N = t.schedule.episode_length, config.agent.num_bins, t.action_size
    state, _ = jax.jit(t.run, static_argnums=2)(t.init(jax.random.PRNGKey(3)), 0, ITERATIONS)
    stored = np.asarray(state.buffer.action_bins)
    total = ITERATIONS * T
    coins = []
    for i in range(SEED_PHASE, ITERATIONS):  # the planner's iterations
        ((_, k_steps),) = _training_episode_keys(3, i)
        for step in range(T):
            k_eps = jax.random.split(jax.random.fold_in(k_steps, step))[1]
            k_coin, k_action = jax.random.split(k_eps)
            eps = 1.0 + min((i * T + step) / total, 1.0) * (0.01 - 1.0)
            coin = float(jax.random.uniform(k_coin)) < eps
            drawn = np.asarray(jax.random.randint(k_action, (N,), 0, K, jnp.int32))
            assert np.array_equal(stored[i, step], drawn) == coin, (i, step, eps)
            coins.append(coin)
    # about sum(eps) = 55 of the 160 decisions: both kinds occur, so both branches are checked
    assert 40 < sum(coins) < 95, sum(coins)


def test_diverged_physics_is_counted_and_never_stored(runs, replay_episode):
    """A lane whose MJX physics goes non-finite mid-episode: the iteration's metrics count it,
    the replay buffer holds only finite numbers, and the next episode is healthy.

    Only the run's first episode diverges (at its decision 5): its reset key arms the wrapper.
    From that decision on the episode holds its last finite observation with reward 0 (the
    contract of envs.core.stepped and Trainer._episode); the decisions before it, and the next
    two episodes (random, then planned after updates on the diverged data), are what a healthy
    env does under the stored actions."""
    from envs.core import Wrapper

    ((first_reset, _),) = _training_episode_keys(0, 0)

    class DivergeOnce(Wrapper):  # the physics of decision 5 of the episode of one reset blows up
        def reset(self, key):
            s = self.env.reset(key)
            return s.replace(info=dict(s.info, diverge=jnp.all(key == first_reset)))

        def step(self, state, action):
            bad = state.info["diverge"] & (state.info["steps"] == 5)
            d = state.data
            return self.env.step(state.replace(data=d.replace(
                qvel=jnp.where(bad, jnp.nan, d.qvel))), action)

    config = make_config("reacher-easy", "qt-tdm", "tiny", SMALL)
    env = envs.make(config.task, **config.env.overrides())
    t = train_lib.make_train(config, DivergeOnce(env))
    state = t.init(jax.random.PRNGKey(0))
    iterations = SEED_PHASE + 1
    state, m = jax.jit(t.run, static_argnums=2)(state, 0, iterations)
    assert int(m["physics_errors"][0, 0]) == 1
    assert np.isfinite(np.asarray(state.buffer.obs)).all()
    assert np.isfinite(np.asarray(state.buffer.reward)).all()
    rewards = np.asarray(state.buffer.reward[0])
    assert np.all(rewards[5:] == 0)  # after the divergence: the last finite obs, reward 0
    # the same run on the healthy env (the module's runs) counts none
    assert np.all(runs["01"][1]["physics_errors"] == 0)

    # one diverged episode, then healthy ones (each episode resets the physics)
    np.testing.assert_array_equal(np.asarray(m["physics_errors"])[:, 0], [1] + [0] * SEED_PHASE)
    obs = np.asarray(state.buffer.obs)  # [capacity, T+1, M]
    bins_ = np.asarray(state.buffer.action_bins)
    # obs[t + 1] follows decision t: decision 5 diverged, so s_6 .. s_T hold s_5
    np.testing.assert_array_equal(obs[0, 6:], np.broadcast_to(obs[0, 5], obs[0, 6:].shape))
    assert not np.allclose(obs[0, 5], obs[0, 4])  # s_5 is a real step, not a held one
    clean_obs, clean_rew, _, _ = replay_episode(first_reset, bins_[0])
    np.testing.assert_allclose(obs[0, :6], clean_obs[:6], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(rewards[:5], clean_rew[:5], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(m["episode_return"])[0, 0], rewards[:5].sum())
    for i in range(1, iterations):
        ((k_reset, _),) = _training_episode_keys(0, i)
        o, r, _, err = replay_episode(k_reset, bins_[i])
        assert not err.any()
        np.testing.assert_allclose(obs[i], o, rtol=1e-5, atol=1e-5, err_msg=f"episode {i}")
        np.testing.assert_allclose(np.asarray(state.buffer.reward[i]), r, rtol=1e-6, atol=1e-6)
        assert not np.allclose(obs[i, -1], obs[i, -2])  # still moving at the end
    # learning on the diverged episode stayed finite
    assert np.all(np.isfinite(np.asarray(m["tdm_loss"])[SEED_PHASE - 1:]))
    assert np.all(np.isfinite(np.asarray(m["qt_loss"])[SEED_PHASE - 1:]))
    assert all(np.isfinite(np.asarray(x)).all()
               for x in jax.tree.leaves(state.learner.obs_stats))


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
