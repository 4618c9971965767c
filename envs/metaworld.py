"""The six MetaWorld tasks of the paper (Table 1): the real CPU simulator stepped from jitted code.

Each task is MetaWorld v3's `<task>-v3` (obs 39, action 4), goal observable, its goal and object
placement drawn from the reset key (same key, same episode). `State.data` is a receipt naming a
simulator of the host pool (`envs/metaworld_host.py`); a decision or a `masked_reset` is ONE
ordered host call for the batch (`envs/host_call.py`). A host simulator cannot be branched or
replayed: never step lanes in a `lax.cond` or `lax.while_loop` whose predicate differs by lane.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp

from envs import host_call
from envs.core import BaseEnv, State, initial_state, stepped
from envs import metaworld_host as host
from envs.metaworld_host import ACTION_SIZE, OBS_SIZE, LanePool


def _bits(x: jax.Array) -> jax.Array:
    return jax.lax.bitcast_convert_type(x, jnp.int32)


def _floats(x: jax.Array) -> jax.Array:
    return jax.lax.bitcast_convert_type(x, jnp.float32)


def _column(x: jax.Array) -> jax.Array:
    return jnp.asarray(x, jnp.int32)[..., None]


class MetaWorldEnv(BaseEnv):
    """One MetaWorld v3 task; `step` is one env step, `step_repeat` a whole decision.

    obs [39] float32 (hand, gripper, objects, the previous frame of those, goal), action [4] in
    [-1, 1] (hand xyz delta, gripper effort). Wrap with `envs.core.wrap` (`envs.make` does).
    The first observation is the reset's own (the authors' wrapper also takes one zero-action
    step after each reset; that quirk is not copied).
    """

    observation_size = OBS_SIZE
    action_size = ACTION_SIZE
    control_timestep = 0.0125  # MetaWorld's Sawyer models: timestep 0.0025 s, frame_skip 5
    shardable = False  # its host calls are ordered (envs/host_call.py)
    host_callbacks = True

    def __init__(self, task: str, *, episode_env_steps: int, reward_scale: float = 1.0,
                 max_lanes: int = 128, workers: int = 1):
        self.task = task
        self.episode_env_steps = episode_env_steps
        self.reward_scale = reward_scale
        host_call.kind()  # decide the host-call path here, outside any trace
        self.pool = LanePool(task, max_path_length=episode_env_steps, max_lanes=max_lanes,
                             workers=workers)
        self._reset_op = host_call.host_op(functools.partial(host.packed_reset, self.pool),
                                           host.RESET_IN, host.RESET_OUT, jnp.int32)
        self._masked_reset_op = host_call.host_op(
            functools.partial(host.packed_masked_reset, self.pool), host.MASKED_IN,
            host.MASKED_OUT, jnp.int32, skip=_nothing_done)
        self._step_ops: dict[int, Callable] = {}

    def _step_op(self, repeat: int) -> Callable:
        if repeat not in self._step_ops:
            callback = functools.partial(host.packed_step, self.pool, repeat)
            self._step_ops[repeat] = host_call.host_op(callback, host.STEP_IN, host.STEP_OUT,
                                                       jnp.float32)
        return self._step_ops[repeat]

    def close(self) -> None:
        """Frees the simulators and worker processes (States of this Env become stale)."""
        self.pool.close()

    @staticmethod
    def _seeds(key: jax.Array) -> jax.Array:
        return jax.random.bits(key, (2,), jnp.uint32)

    def reset(self, key: jax.Array) -> State:
        out = self._reset_op(_bits(self._seeds(key)))
        data = {"lane": out[..., 0], "gen": out[..., 1], "t": jnp.zeros((), jnp.int32)}
        return initial_state(data, _floats(out[..., 2:]))

    def step(self, state: State, action: jax.Array) -> State:
        return self.step_repeat(state, action, 1)

    def step_repeat(self, state: State, action: jax.Array, repeat: int) -> State:
        """`repeat` env steps with the same action in ONE host call; reward summed, success last."""
        d = state.data
        action = jnp.asarray(action, jnp.float32)
        packed = jnp.concatenate([_column(d["lane"]), _column(d["gen"]), _column(d["t"]),
                                  _bits(action)], axis=-1)
        out = self._step_op(repeat)(packed)
        # MuJoCo resets a diverged simulation itself; the host reports it (obs look healthy).
        return stepped(state, dict(d, t=d["t"] + repeat), out[..., :OBS_SIZE],
                       out[..., OBS_SIZE] * self.reward_scale, out[..., OBS_SIZE + 1],
                       out[..., OBS_SIZE + 2] == 0)

    def masked_reset(self, state: State, done: jax.Array, key: jax.Array) -> State:
        """A new episode (seeded by `key`) in the lanes where `done`; other lanes are untouched.

        Returns a State whose data/obs are the new episode's where done and `state`'s elsewhere
        (reward, done, truncated and info are `state`'s; AutoReset takes data and obs from it).
        """
        d = state.data
        done = jnp.asarray(done, jnp.bool_)
        packed = jnp.concatenate([_column(d["lane"]), _column(d["gen"]), _column(done),
                                  _bits(self._seeds(key))], axis=-1)
        out = self._masked_reset_op(packed)
        data = dict(d, gen=out[..., 0], t=jnp.where(done, 0, d["t"]))
        return state.replace(data=data, obs=jnp.where(done, _floats(out[..., 1:]), state.obs))


def _nothing_done(flat):
    # Most decisions end no episode: no host call (no device-host round trip on GPU) for them.
    fallback = jnp.zeros((flat.shape[0], host.MASKED_OUT), jnp.int32).at[:, 0].set(flat[:, 1])
    return ~jnp.any(flat[:, 2] != 0), fallback

