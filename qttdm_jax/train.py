"""The whole experiment as one pure function (paper Algorithm 1), in the purejaxrl style.

`make_train(config, env).train(key)` is a whole run and `jax.jit(jax.vmap(trainer.train))(keys)`
runs many seeds at once; a host loop (progress, checkpoints, logs) calling `trainer.run` on chunks
of iterations and `trainer.evaluate` at the evaluation points computes the same. Randomness is
`fold_in(run key, iteration)`, so a resumed run (same chunks) is exact. Branches on the iteration
index (the seed phase, whether to update) are `lax.cond`s on that index, shared by all seeds, so
under `vmap` they stay conds and the seed phase never pays for planning.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from envs import registry
from envs.core import Env
from qttdm_jax import bins, checks, models, planner, replay
from qttdm_jax.config import ExperimentConfig
from qttdm_jax.update import Learner, iteration_metrics, make_learner, observe


@struct.dataclass
class RunState:
    """Everything that determines the rest of a run (per seed; vmap adds a leading seed axis)."""

    learner: Learner
    buffer: replay.Buffer
    key: jax.Array  # [2] uint32: iteration i draws from fold_in(key, i)
    iteration: jax.Array  # [] int32, iterations done (one episode per env each)


@dataclass(frozen=True)
class Schedule:
    """Sizes of a run, derived once from the config and the env."""

    episode_length: int  # T, decisions per episode
    envs: int  # E, envs per seed
    action_repeat: int
    iterations: int  # episode groups in the whole run
    updates_per_iteration: int
    total_updates: int
    buffer_episodes: int
    eval_iterations: tuple[int, ...]  # evaluate after these iterations (0-based)

    @property
    def env_steps_per_iteration(self) -> int:
        return self.episode_length * self.envs * self.action_repeat

    @property
    def env_steps(self) -> int:
        """The run's env steps per seed: its budget rounded up to whole iterations."""
        return self.iterations * self.env_steps_per_iteration


def make_schedule(config: ExperimentConfig, env: Env | None = None) -> Schedule:
    """The run's iteration plan on `env`; without one, on the task table's sizes under the
    config's env overrides (nothing is built: what the command lines check before a run)."""
    if env is None:
        env = registry.spec(config.task, **config.env.overrides())
    t = config.train
    T, E, repeat = env.episode_length, t.envs_per_seed, env.action_repeat
    per_iteration = T * E * repeat
    iterations = math.ceil(t.env_steps / per_iteration)
    random_iterations = math.ceil(t.seed_steps / (T * E))
    checks.require(iterations > random_iterations, "train.env_steps", t.env_steps,
                   f"> {random_iterations * per_iteration} (train.seed_steps={t.seed_steps} "
                   "decisions: the run would otherwise end inside the random seed phase; a "
                   "short trial may shorten that phase too, e.g. "
                   f"train.seed_steps={(iterations - 1) * T * E} for this budget)")
    if config.agent.uses_tdm:
        checks.require(config.tdm.context_steps <= T, "tdm.context_steps",
                       config.tdm.context_steps, f"integers in [1, {T}] (the TDM trains on "
                       f"segments of one episode, which has {T} decisions: "
                       "env.episode_env_steps / action repeat)")
    updates = max(1, round(t.updates_per_step * T * E))
    update_iterations = iterations - max(random_iterations - 1, 0)
    capacity = t.buffer_episodes or iterations * E
    # after the iteration whose env steps cross a multiple of eval_every, and after the last
    evals = tuple(i for i in range(iterations)
                  if (i + 1) * per_iteration // t.eval_every > i * per_iteration // t.eval_every
                  or i == iterations - 1)
    return Schedule(T, E, repeat, iterations, updates, updates * update_iterations, capacity,
                    evals)


class Trainer:
    """A run of `config` on `env`: `init`, `run` (a chunk of iterations) and `train` (all)."""

    def __init__(self, config: ExperimentConfig, env: Env):
        self.config = config
        self.env = env
        for n in ("observation_size", "action_size"):
            v = getattr(env, n)
            checks.require(checks.is_int(v) and v > 0, f"env.{n}", v, "integers > 0")
        _check_env_follows(config, env)
        self.obs_size, self.action_size = env.observation_size, env.action_size
        self.tdm_spec, self.qt_spec = models.make_specs(config, self.obs_size, self.action_size)
        self.models = models.make_models(config, self.tdm_spec, self.qt_spec)  # backend checks
        self.schedule = make_schedule(config, env)
        self.learner_fns = make_learner(config, self.tdm_spec, self.qt_spec,
                                        self.schedule.total_updates)

    # -- state -------------------------------------------------------------------------------
    def init(self, key: jax.Array) -> RunState:
        """A fresh run from a raw [2] uint32 key (`jax.random.PRNGKey(seed)`); a typed key
        (`jax.random.key(seed)`) is taken as its raw data, which a checkpoint can store."""
        if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)
        k_learner, k_run = jax.random.split(key)
        s = self.schedule
        return RunState(
            learner=self.learner_fns.init(k_learner),
            buffer=replay.init(s.buffer_episodes, s.episode_length, self.obs_size, self.action_size,
                               num_bins=self.config.agent.num_bins),
            key=k_run,
            iteration=jnp.zeros((), jnp.int32),
        )

    # -- acting ------------------------------------------------------------------------------
    def _episode(self, params, key: jax.Array, explore: bool, random_phase, decision0, record):
        """One episode of one env: uniform random bins while `random_phase` (the seed phase; a
        traced bool shared by all seeds), else planning with exploration (`explore`, training;
        epsilon-greedy at the rate of the run's decision `decision0 + t`) or without. The cond
        per decision wraps the action only, so the episode holds one copy of the simulator step.
        Returns (obs [T+1, M], action_bins [T, N], reward [T], success [] of the last step,
        physics_error [] bool: the simulator diverged, after which the env holds its last finite
        observation with reward 0 until the episode ends); with `record`, also the env's state
        data after each decision [T, ...], what a video draws.
        """
        cfg, env, K = self.config, self.env, self.config.agent.num_bins
        k_reset, k_steps = _reset_and_steps(key)
        s0 = env.reset(k_reset)
        p0 = planner.init_state(cfg, self.action_size)

        use_eps = explore and (cfg.planner.epsilon_start > 0 or cfg.planner.epsilon_end > 0)
        total = self.schedule.iterations * self.schedule.episode_length

        def plan(ps, obs, kt, t):
            k_act, k_eps = jax.random.split(kt)
            a, ps, _ = planner.act(cfg, self.models, params, ps, obs, k_act if use_eps else kt,
                                   explore)
            if use_eps:
                a = planner.epsilon_greedy(k_eps, a, planner.epsilon(cfg, decision0 + t, total), K)
            return a, ps

        def uniform(ps, obs, kt, t):
            return planner.random_action(kt, self.action_size, K), ps

        def step(carry, t):
            es, ps = carry
            kt = jax.random.fold_in(k_steps, t)
            if random_phase is False:
                a, ps = plan(ps, es.obs, kt, t)
            else:
                a, ps = jax.lax.cond(random_phase, uniform, plan, ps, es.obs, kt, t)
            nxt = env.step(es, bins.from_bins(a, K))
            out = (nxt.obs, a, nxt.reward, nxt.info["success"], nxt.info["physics_error"])
            return (nxt, ps), out + ((nxt.data,) if record else ())

        _, (obs, acts, rew, succ, err, *data) = jax.lax.scan(
            step, (s0, p0), jnp.arange(self.schedule.episode_length))
        return (jnp.concatenate([s0.obs[None], obs]), acts, rew, succ[-1], jnp.any(err), *data)

    def _collect(self, params, key: jax.Array, count: int, explore: bool, random_phase=False,
                 decision0=0, record=False):
        return jax.vmap(lambda k: self._episode(params, k, explore, random_phase, decision0,
                                                record))(_episode_keys(key, count))

    def evaluation_reset_key(self, run_key: jax.Array, i) -> jax.Array:
        """The reset key of the first episode of `evaluate(state, i)` for `state.key == run_key`
        (a video replays that episode's actions from this reset)."""
        episodes = _episode_keys(evaluation_key(run_key, i), self.config.train.eval_episodes)
        return _reset_and_steps(episodes[0])[0]

    # -- one iteration -----------------------------------------------------------------------
    def _iteration(self, state: RunState, i: jax.Array):
        cfg, s = self.config, self.schedule
        k = jax.random.fold_in(state.key, i)
        k_collect, k_update = jax.random.split(k)
        params = state.learner.acting_params
        decisions_before = i * s.episode_length * s.envs

        obs, acts, rew, succ, err = self._collect(params, k_collect, s.envs, True,
                                             decisions_before < cfg.train.seed_steps,
                                             i * s.episode_length)
        buffer = replay.add_batch(state.buffer, obs, acts, rew)
        learner = observe(state.learner, obs)

        def do_updates(learner):
            def one(learner, j):
                return self.learner_fns.update(learner, buffer, jax.random.fold_in(k_update, j))
            learner, m = jax.lax.scan(one, learner, jnp.arange(s.updates_per_iteration))
            return learner, iteration_metrics(m)

        def no_updates(learner):
            return learner, iteration_metrics(None)

        decisions_after = decisions_before + s.episode_length * s.envs
        learner, upd = jax.lax.cond(decisions_after >= cfg.train.seed_steps, do_updates, no_updates,
                                    learner)

        metrics = dict(
            iteration=i,
            env_step=(i + 1) * s.env_steps_per_iteration,
            episode_return=jnp.sum(rew, axis=-1),  # [E]
            success=succ,  # [E]
            physics_errors=err.astype(jnp.int32),  # [E]
            skipped_consecutive=learner.skipped,
            **upd,
        )
        return state.replace(learner=learner, buffer=buffer, iteration=i + 1), metrics

    def evaluate(self, state: RunState, i: jax.Array, record: bool = False
                 ) -> dict[str, jax.Array]:
        """`eval_episodes` deterministic episodes with the current parameters after iteration i:
        eval_return_mean, eval_return_std, eval_success (mean of the last step's success),
        iteration and env_step; each episode's return and success (eval_returns, eval_successes
        [eval_episodes]); the first episode's action bins [T, N] and observations [T+1, M]
        (eval_first_actions, eval_first_obs). With `record` (static), also that episode's env
        state data after each decision (eval_first_data, leaves [T, ...]): a video drawn from
        it shows the evaluated episode itself, where a replay on MJX, another compiled program,
        may part from it. `i` is 0-based: after a run of n iterations, i = n - 1 (as `train`
        does), not `state.iteration` (= n)."""
        self.check_state(state)
        s = self.schedule
        obs, acts, r, sc, _, *data = self._collect(state.learner.acting_params,
                                                   evaluation_key(state.key, i),
                                                   self.config.train.eval_episodes, False,
                                                   record=record)
        ret = jnp.sum(r, axis=-1)
        first = {"eval_first_data": jax.tree.map(lambda x: x[0], data[0])} if record else {}
        return dict(iteration=jnp.asarray(i, jnp.int32),
                    env_step=(jnp.asarray(i, jnp.int32) + 1) * s.env_steps_per_iteration,
                    eval_return_mean=jnp.mean(ret), eval_return_std=jnp.std(ret),
                    eval_success=jnp.mean(sc), eval_returns=ret, eval_successes=sc,
                    eval_first_actions=acts[0], eval_first_obs=obs[0], **first)

    # -- drivers -----------------------------------------------------------------------------
    def check_state(self, state: RunState) -> None:
        """ValueError at trace time unless `state` has the leaves, shapes and dtypes of this
        trainer's `init` (a state of another config, e.g. of other num_bins, would run silently
        wrong)."""
        want = jax.eval_shape(self.init, jax.random.PRNGKey(0))
        got_leaves, got_tree = jax.tree_util.tree_flatten_with_path(state)
        want_leaves, want_tree = jax.tree_util.tree_flatten_with_path(want)
        if got_tree != want_tree:
            raise ValueError("the state's tree is not this trainer's RunState: make it with "
                             "this trainer's init")
        for (path, g), (_, w) in zip(got_leaves, want_leaves):
            if (jnp.shape(g), jnp.result_type(g)) != (w.shape, w.dtype):
                raise ValueError(f"state leaf {jax.tree_util.keystr(path)} is {jnp.result_type(g)}"
                                 f"{list(jnp.shape(g))}, this trainer's config makes it "
                                 f"{w.dtype}{list(w.shape)}: a state of another config?")

    def run(self, state: RunState, start: jax.Array, num: int):
        """Iterations start .. start+num-1 (num static; `start` is the number of iterations
        done, `state.iteration` for a state this trainer made). Returns (state, metrics stacked
        [num])."""
        self.check_state(state)
        idx = jnp.asarray(start, jnp.int32) + jnp.arange(num, dtype=jnp.int32)
        return jax.lax.scan(self._iteration, state, idx)

    def train(self, key: jax.Array):
        """The whole run from a raw key, as one program: (final state, iteration metrics stacked
        [iterations], evaluation metrics stacked [evaluations]). Evaluations sit at static
        iterations (`schedule.eval_iterations`): a scan over equal evaluation periods, each ending
        with the evaluation, not a cond in every iteration (a cond around MetaWorld's host calls
        could not be vmapped over seeds).
        """
        state = self.init(key)
        metrics, evals = [], []
        start = 0
        for length, count in eval_periods(self.schedule.eval_iterations):
            def period(state, p, start=start, length=length):
                first = start + p * length
                state, m = self.run(state, first, length)
                return state, (m, self.evaluate(state, first + length - 1))

            state, (m, ev) = jax.lax.scan(period, state, jnp.arange(count, dtype=jnp.int32))
            metrics.append(jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), m))
            evals.append(ev)
            start += length * count
        cat = lambda *xs: jnp.concatenate(xs)  # noqa: E731
        return state, jax.tree.map(cat, *metrics), jax.tree.map(cat, *evals)


_EVAL_STREAM = 0x5EED  # separates evaluation randomness from the iteration's own


def _episode_keys(key: jax.Array, count: int) -> jax.Array:
    """The keys [count] of the episodes `_collect` runs from `key`."""
    return jax.random.split(key, count)


def _reset_and_steps(episode_key: jax.Array) -> jax.Array:
    """An episode's key -> [its reset key, the key its decisions fold their index into]."""
    return jax.random.split(episode_key)


def evaluation_key(run_key: jax.Array, iteration) -> jax.Array:
    """The key `Trainer.evaluate` splits into its episodes' keys after `iteration`."""
    return jax.random.fold_in(jax.random.fold_in(run_key, iteration), _EVAL_STREAM)


def eval_periods(eval_iterations: tuple[int, ...]) -> list[tuple[int, int]]:
    """Runs of equal evaluation periods: [(iterations per period, periods), ...]."""
    lengths = [e - p for p, e in zip((-1,) + tuple(eval_iterations), eval_iterations)]
    return [(length, len(list(run))) for length, run in itertools.groupby(lengths)]


def _check_env_follows(config: ExperimentConfig, env: Env) -> None:
    """ValueError if `env` was not built with the config's env section (`envs.make(task)` alone
    keeps the task's defaults: a schedule sized for them would train another setting)."""
    want = registry.spec(config.task, **config.env.overrides())
    scale = getattr(getattr(env, "unwrapped", env), "reward_scale", None)
    for name, got, expected in (
            ("action_repeat", env.action_repeat, want.action_repeat),
            ("episode_length", env.episode_length, want.episode_length),
            ("reward_scale", scale, config.env.reward_scale or 1.0)):
        if got is not None and got != expected:
            raise ValueError(f"the env's {name} is {got}, but config.env makes it {expected} for "
                             f"{config.task}: build the env with envs.make(config.task, "
                             "**config.env.overrides())")


make_train = Trainer  # make_train(config, env), purejaxrl's name for building a run


def seed_keys(seeds) -> jax.Array:
    """[S, 2] raw keys for these integer seeds."""
    return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])

