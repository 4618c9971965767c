"""The DMC tasks on MuJoCo C (`env.simulator=mujoco`): dm_control's own task code, on the host.

For the few environments of a training run the host is the faster simulator (BENCHMARKS.md). The
state lives in JAX as MuJoCo's own state vector (float64, carried bit for bit as int32 pairs)
beside the model values a reset edits (reacher's target), so a step is a pure function of its
inputs: `jax.pure_callback`, safe under vmap, `lax.cond`, replay and resume. Physics, observation
and reward are dm_control's; a reset replays the MJX port's draws (`sample_init`, dm_control's
order) through dm_control's own `initialize_episode`, so a key gives the same episode on both
simulators up to float32.
"""

from __future__ import annotations

import copy
import functools
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from dm_control import suite
from dm_control.rl.control import PhysicsError, flatten_observation

from envs.core import BaseEnv, State, initial_state, stepped

_STATE = int(mujoco.mjtState.mjSTATE_FULLPHYSICS) | int(mujoco.mjtState.mjSTATE_WARMSTART)
# Model values that a task's reset draws and that must travel with each lane's state.
_EPISODE_MODEL = {"reacher": ("geom_pos", "target", slice(0, 2))}


class _Replay:
    """Stands in for a task's RandomState: `uniform` returns the given draws, in order."""

    def __init__(self, draws: np.ndarray):
        self._draws, self._next = draws, 0

    def uniform(self, low=0.0, high=1.0, size=None):
        shape = np.broadcast(np.asarray(low), np.asarray(high)).shape if size is None else size
        n = int(np.prod(shape, dtype=int))
        out = self._draws[self._next:self._next + n]
        if out.size < n:
            raise RuntimeError("the reset drew more numbers than the MJX port's sample_init")
        self._next += n
        return out.reshape(shape) if shape else float(out[0])

    def check_all_used(self) -> None:
        if self._next != len(self._draws):
            raise RuntimeError(f"the reset drew {self._next} numbers, the MJX port's sample_init "
                               f"{len(self._draws)}")


def _rows(x, n: int) -> np.ndarray:
    """`x` [..., W] as n rows (the callback's lanes flattened; W may be 0)."""
    x = np.asarray(x)
    return x.reshape(n, x.shape[-1])


def _serialized(method):
    """One host call at a time per env: XLA may run independent callbacks concurrently, and
    they share one scratch MjData."""

    @functools.wraps(method)
    def call(self, *args):
        with self._lock:
            return method(self, *args)

    return call


def _as_bits(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, np.float64).view(np.int32)


def _from_bits(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, np.int32).view(np.float64)


class HostDMCEnv(BaseEnv):
    """One dm_control control step of `port`'s task on MuJoCo C; `step_repeat` a whole decision.

    `State.data` is {"state": int32 [2 S] (MuJoCo's FULLPHYSICS + WARMSTART, float64 bits),
    "model": int32 [2 E] (the episode's model values, float64 bits)}. A physics error (dm_control's
    PhysicsError) ends the episode as on MJX: the state is left non-finite, so it is flagged again
    until a reset, and the decision keeps the reward and last observation of its earlier steps.
    """

    host_callbacks = True

    def __init__(self, port, domain: str, task: str):
        self.port = port
        self.observation_size, self.action_size = port.observation_size, port.action_size
        self.control_timestep, self.mj_model = port.control_timestep, port.mj_model
        dm = suite.load(domain, task, task_kwargs={"random": 0})
        self._physics, self._task, self._n_sub = dm.physics, dm.task, dm._n_sub_steps
        # the same XML as the port's model: only an `ls_iterations` override can differ
        self._physics.model.opt.ls_iterations = port.mj_model.opt.ls_iterations
        self._m, self._d = self._physics.model.ptr, self._physics.data.ptr
        self._lock = threading.Lock()
        self._state_size = mujoco.mj_stateSize(self._m, _STATE)
        self._episode_model = _EPISODE_MODEL.get(domain)
        self._model_size = self._model_values().size

    # -- host side (numpy, lanes flattened) -------------------------------------------------
    def _model_values(self, values: np.ndarray | None = None) -> np.ndarray:
        if not self._episode_model:
            return np.zeros(0)
        field, name, index = self._episode_model
        view = getattr(self._physics.named.model, field)
        if values is not None:
            view[name, index] = values
        return np.array(view[name, index], np.float64)

    def _read(self) -> tuple[np.ndarray, np.ndarray]:
        state = np.empty(self._state_size)
        mujoco.mj_getState(self._m, self._d, state, _STATE)
        return state, np.asarray(flatten_observation(self._task.get_observation(self._physics))
                                 ["observations"], np.float32)

    @_serialized
    def _host_reset(self, draws, mask):
        lanes = draws.shape[:-1]
        draws, mask = _rows(draws, int(np.prod(lanes))), np.asarray(mask).reshape(-1)
        state = np.zeros((len(mask), self._state_size))
        model = np.zeros((len(mask), self._model_size))
        obs = np.zeros((len(mask), self.observation_size), np.float32)
        for i in np.flatnonzero(mask):
            self._task._random = replay = _Replay(np.asarray(draws[i], np.float64))
            with self._physics.reset_context():
                self._task.initialize_episode(self._physics)
            replay.check_all_used()
            state[i], obs[i] = self._read()
            model[i] = self._model_values()
        return (_as_bits(state).reshape(*lanes, -1), _as_bits(model).reshape(*lanes, -1),
                obs.reshape(*lanes, -1))

    @_serialized
    def _host_step(self, repeat, state, model, action):
        lanes = action.shape[:-1]
        n = int(np.prod(lanes))
        state, model = _from_bits(_rows(state, n)), _from_bits(_rows(model, n))
        action = _rows(action, n)
        obs = np.zeros((n, self.observation_size), np.float32)
        reward, last = np.zeros((2, n), np.float32)
        error, partial = np.zeros((2, n), np.bool_)
        out, kept = np.empty_like(state), np.empty(self._state_size)
        for i in range(n):
            mujoco.mj_setState(self._m, self._d, state[i], _STATE)
            self._model_values(model[i])
            # dm_control flags an error when a warning count rises; MuJoCo's reset after an
            # error leaves the count raised, which would hide the next one
            self._physics.data.warning.number[:] = 0
            total, done_steps = 0.0, 0
            try:
                # dm_control's legacy step expects the position/velocity stage of the state
                with self._physics.check_invalid_state():
                    mujoco.mj_step1(self._m, self._d)
                for _ in range(repeat):
                    self._task.before_step(action[i], self._physics)
                    self._physics.step(self._n_sub)
                    self._task.after_step(self._physics)
                    last[i] = self._task.get_reward(self._physics)
                    total += last[i]
                    done_steps += 1
                    if done_steps < repeat:  # what an error in the next step falls back to
                        mujoco.mj_getState(self._m, self._d, kept, _STATE)
                out[i], obs[i] = self._read()
            except PhysicsError:  # as on MJX (see the class docstring)
                error[i], partial[i] = True, done_steps > 0
                if partial[i]:
                    mujoco.mj_setState(self._m, self._d, kept, _STATE)
                    mujoco.mj_step1(self._m, self._d)
                    obs[i] = self._read()[1]
                out[i] = np.nan
            reward[i] = total
        return (_as_bits(out).reshape(*lanes, -1), obs.reshape(*lanes, -1),
                reward.reshape(lanes), last.reshape(lanes), error.reshape(lanes),
                partial.reshape(lanes))

    @_serialized
    def replayed(self, data: dict) -> tuple[mujoco.MjModel, list[mujoco.MjData]]:
        """For drawing: a model holding the episode's model values and one MjData per state of
        `data` (leading axis: steps of one episode), each brought up to date by `mj_forward`."""
        states, values = _from_bits(data["state"]), _from_bits(data["model"])
        self._model_values(values[0])
        model = copy.copy(self._m)
        frames = []
        for state in states:
            d = mujoco.MjData(model)
            mujoco.mj_setState(model, d, state, _STATE)
            mujoco.mj_forward(model, d)
            frames.append(d)
        return model, frames

    # -- JAX side ---------------------------------------------------------------------------
    def _reset_call(self, draws: jax.Array, mask: jax.Array):
        shapes = (jax.ShapeDtypeStruct((2 * self._state_size,), jnp.int32),
                  jax.ShapeDtypeStruct((2 * self._model_size,), jnp.int32),
                  jax.ShapeDtypeStruct((self.observation_size,), jnp.float32))
        return jax.pure_callback(self._host_reset, shapes, draws, mask,
                                 vmap_method="broadcast_all")

    def reset(self, key: jax.Array) -> State:
        """A new episode from the MJX port's draws of `key`, on dm_control's reset; reward 0."""
        return self.masked_reset(None, jnp.ones((), jnp.bool_), key)

    def masked_reset(self, state: State | None, done: jax.Array, key: jax.Array) -> State:
        """`reset(key)` where `done` ([] bool); elsewhere zeros (the caller selects by `done`),
        so that only the episodes that ended pay for a reset."""
        s, model, obs = self._reset_call(self.port.sample_init(key), done)
        return initial_state({"state": s, "model": model}, obs)

    def step(self, state: State, action: jax.Array) -> State:
        return self.step_repeat(state, action, 1)

    def step_repeat(self, state: State, action: jax.Array, repeat: int) -> State:
        """`repeat` control steps with `action` [N] in one host call; reward summed over them."""
        shapes = (jax.ShapeDtypeStruct(state.data["state"].shape[-1:], jnp.int32),
                  jax.ShapeDtypeStruct((self.observation_size,), jnp.float32),
                  jax.ShapeDtypeStruct((), jnp.float32), jax.ShapeDtypeStruct((), jnp.float32),
                  jax.ShapeDtypeStruct((), jnp.bool_), jax.ShapeDtypeStruct((), jnp.bool_))
        s, obs, reward, last, error, partial = jax.pure_callback(
            lambda *a: self._host_step(repeat, *a), shapes, state.data["state"],
            state.data["model"], jnp.asarray(action, jnp.float32), vmap_method="broadcast_all")
        # success is the last control step's, as ActionRepeat defines it
        guarded = stepped(state, dict(state.data, state=s), obs, reward,
                          self.port._success(None, last), ~error)
        # an error after some control steps keeps their reward and observation (stepped
        # alone would give the decision 0 and the previous decision's observation)
        return guarded.replace(reward=jnp.where(error, reward, guarded.reward),
                               obs=jnp.where(partial, obs, guarded.obs))
