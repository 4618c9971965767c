"""The functional environment protocol and the wrappers that every task shares.

An environment is a plain object with sizes and two pure functions, `reset(key) -> State` and
`step(state, action) -> State`, that work under `jax.jit`, `lax.scan` and `jax.vmap`. A task
implements one control step of its simulator (`BaseEnv`); action clipping, the non-finite guard,
action repeat, the episode limit and auto-reset are wrappers, so no task copies them.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class State:
    """One environment's state after a reset or a step (unbatched shapes; vmap adds axes).

    data:      the simulator state: `mjx.Data` for MJX tasks, host lane handles for MetaWorld.
    obs:       [M] float32 observation of the post-step state.
    reward:    [] float32, summed over the action repeat.
    done:      [] bool, the episode is over (time limit, invalid action or physics error).
    truncated: [] bool, it ended by the time limit, so the value of `obs` may be bootstrapped.
    info:      dict with at least `success` ([] float32), `steps` ([] int32, decisions taken
               in this episode) and the flags `STEP_FLAGS` of the step that returned them
               ([] bool; each ends the episode, not truncated): `invalid_action` (a non-finite
               action component; the simulator got zeros), `physics_error` (the physics became
               non-finite; `reward` is 0 and `obs` the last finite one).
    """

    data: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    truncated: jax.Array
    info: dict[str, Any] = struct.field(default_factory=dict)


# Per-step flags of `State.info`: each step's values describe that step only.
STEP_FLAGS = ("invalid_action", "physics_error")


def positive_int(name: str, value: Any, where: str = "") -> int:
    """`value` if it is an int >= 1 (not a bool); else ValueError naming `name` (and `where`)."""
    if not _is_a(value, int) or value < 1:
        raise ValueError(f"invalid {name}={value!r}{where}: accepted values are integers >= 1")
    return value


def positive_number(name: str, value: Any, where: str = "") -> float:
    """`value` as a float if it is a finite int or float > 0 (not a bool); else ValueError."""
    if not _is_a(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"invalid {name}={value!r}{where}: accepted values are finite numbers > 0")
    return float(value)


def _is_a(value: Any, types) -> bool:
    return isinstance(value, types) and not isinstance(value, bool)  # True is an int in Python


def initial_state(data: Any, obs: jax.Array) -> State:
    """A reset's State: `obs` as float32, reward 0, not done, success 0, no step flag set and
    `steps` 0 (EpisodeLimit counts from there)."""
    no = jnp.zeros((), jnp.bool_)
    info = dict(success=jnp.zeros((), jnp.float32), steps=jnp.zeros((), jnp.int32),
                **{k: no for k in STEP_FLAGS})
    return State(data=data, obs=jnp.asarray(obs, jnp.float32), reward=jnp.zeros((), jnp.float32),
                 done=no, truncated=no, info=info)


def _cleared_flags(info: dict[str, Any]) -> dict[str, Any]:
    return dict(info, **{k: jnp.zeros((), jnp.bool_) for k in STEP_FLAGS})


def stepped(before: State, data: Any, obs: jax.Array, reward: jax.Array, success: jax.Array,
            physics_ok: jax.Array) -> State:
    """The State after one task step from `before`: `data`, `obs`, `reward` and `success` (all
    of this step), made safe if the step went non-finite.

    `before`'s info is kept (the wrappers' counters, so the structure is unchanged through
    lax.scan) with this step's `success` and `STEP_FLAGS` (`before`'s describe an earlier
    step). When `physics_ok` ([] bool, the task's check of its simulator state) is false, or
    `obs` or `reward` is not finite, the episode ends (`done`, not truncated),
    `info["physics_error"]` is set, reward and success are 0 and the observation is the last
    finite one (`before.obs`, zeros where that is not finite either).
    """
    obs, reward = jnp.asarray(obs, jnp.float32), jnp.asarray(reward, jnp.float32)
    bad = ~(jnp.asarray(physics_ok, jnp.bool_) & jnp.all(jnp.isfinite(obs))
            & jnp.isfinite(reward))
    last = jnp.where(jnp.isfinite(before.obs), before.obs, 0.0).astype(jnp.float32)
    zero = jnp.zeros((), jnp.float32)
    info = dict(_cleared_flags(before.info), physics_error=bad,
                success=jnp.where(bad, zero, jnp.asarray(success, jnp.float32)))
    return State(data=data, obs=jnp.where(bad, last, obs), reward=jnp.where(bad, zero, reward),
                 done=bad, truncated=jnp.zeros((), jnp.bool_), info=info)


class Env:
    """The protocol the agent sees: sizes plus `reset` and `step`.

    observation_size: M.  action_size: N (actions live in [-1, 1]^N).
    action_repeat: simulator control steps per decision.
    episode_length: decisions per episode.
    """

    observation_size: int
    action_size: int
    action_repeat: int = 1
    episode_length: int

    def reset(self, key: jax.Array) -> State:
        raise NotImplementedError

    def step(self, state: State, action: jax.Array) -> State:
        raise NotImplementedError

    @property
    def unwrapped(self) -> "Env":
        return self


class BaseEnv(Env):
    """One control step of a simulator; wrap it with `wrap` to get the paper's protocol."""

    control_timestep: float  # seconds of simulated time per control step
    # Whether a program stepping it may be split over devices (seeds sharded): not with ordered
    # host calls, which XLA's SPMD partitioner refuses to replicate (a compile-time error).
    shardable: bool = True
    # Whether it steps through host callbacks, which keep a program out of JAX's persistent
    # compilation cache
    host_callbacks: bool = False


class Wrapper(Env):
    def __init__(self, env: Env):
        self.env = env

    def __getattr__(self, name: str) -> Any:  # sizes, models and the rest pass through
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def unwrapped(self) -> Env:
        return self.env.unwrapped

    @property
    def action_repeat(self) -> int:
        # `Env.action_repeat` is a class attribute, so `__getattr__` would never pass it through.
        return self.env.action_repeat

    def reset(self, key: jax.Array) -> State:
        return self.env.reset(key)

    def step(self, state: State, action: jax.Array) -> State:
        return self.env.step(state, action)


class ActionGuard(Wrapper):
    """Clips actions to [-1, 1]; a non-finite action never reaches the simulator.

    A NaN or infinite component is not silently turned into a number: the physics gets a zero
    action instead, `info["invalid_action"]` is set and the episode ends (`done`, not truncated).
    The per-step flags (`STEP_FLAGS`) of the incoming State are cleared before the task steps, so
    they can only describe this step, whatever the task copies from the State it was given.
    """

    def step(self, state: State, action: jax.Array) -> State:
        return self._guarded(state, action, self.env.step)

    def __getattr__(self, name: str) -> Any:
        # ActionRepeat sits outside the guard: a fused `step_repeat` of the task must be guarded
        # too, or clipping and the non-finite check would be skipped on that path.
        if name == "step_repeat":
            fused = getattr(self.env, "step_repeat")  # AttributeError when the task has none
            return lambda state, action, repeat: self._guarded(
                state, action, lambda s, a: fused(s, a, repeat))
        return super().__getattr__(name)

    def _guarded(self, state: State, action: jax.Array, inner) -> State:
        action = jnp.asarray(action, jnp.float32)
        if action.shape != (self.action_size,):  # else a shape error deep in the physics, or none
            raise ValueError(f"invalid action of shape {action.shape}: accepted shape is "
                             f"({self.action_size},), one env's action (vmap env.step over a "
                             "batch of states and actions)")
        bad = ~jnp.all(jnp.isfinite(action))
        safe = jnp.where(bad, 0.0, jnp.clip(jnp.nan_to_num(action), -1.0, 1.0))
        nxt = inner(state.replace(info=_cleared_flags(state.info)), safe)
        info = dict(nxt.info, invalid_action=nxt.info["invalid_action"] | bad)
        return nxt.replace(done=nxt.done | bad, info=info)


class ActionRepeat(Wrapper):
    """Repeats each action `repeat` control steps, summing rewards; success is the last step's.

    A control step that ends the episode ends the decision's episode (`done` and the per-step
    flags are or-ed over the repeat; the remaining control steps still run). A task may fuse the
    repeat into one simulator call by defining `step_repeat(state, action, repeat)` (MetaWorld
    does, so that one decision is one host call).
    """

    def __init__(self, env: Env, repeat: int):
        super().__init__(env)
        self._repeat = positive_int("action_repeat", repeat)

    @property
    def action_repeat(self) -> int:
        return self._repeat

    def step(self, state: State, action: jax.Array) -> State:
        if self.action_repeat == 1:
            return self.env.step(state, action)
        fused = getattr(self.env, "step_repeat", None)
        if fused is not None:
            return fused(state, action, self.action_repeat)

        def body(carry, _):
            s, total, ended, flags = carry
            s = self.env.step(s, action)
            flags = {k: flags[k] | s.info[k] for k in STEP_FLAGS}
            return (s, total + s.reward, ended | s.done, flags), None

        no = jnp.zeros((), jnp.bool_)
        init = (state, jnp.zeros((), jnp.float32), no, {k: no for k in STEP_FLAGS})
        (state, total, ended, flags), _ = jax.lax.scan(body, init, None,
                                                        length=self.action_repeat)
        return state.replace(reward=total, done=ended, info=dict(state.info, **flags))


class EpisodeLimit(Wrapper):
    """Ends the episode after `episode_length` decisions (truncation, never termination).

    A decision that ends the episode by itself (invalid action, physics error) at the limit
    stays a termination.
    """

    def __init__(self, env: Env, episode_length: int):
        super().__init__(env)
        self.episode_length = positive_int("episode_length", episode_length)

    def step(self, state: State, action: jax.Array) -> State:
        nxt = self.env.step(state, action)
        steps = state.info["steps"] + 1
        limit = steps >= self.episode_length
        return nxt.replace(
            done=nxt.done | limit,
            truncated=nxt.truncated | (limit & ~nxt.done),
            info=dict(nxt.info, steps=steps),
        )


class AutoReset(Wrapper):
    """Starts a new episode after `done`, keeping the last observation for bootstrapping.

    The step that ends an episode returns the *new* episode's first observation in `obs` and the
    final observation of the old one in `info["final_obs"]` (with its `reward`, `done`,
    `truncated` and per-step flags; the next step clears the flags, for any inner env). Reset keys
    are `fold_in(reset key, episode index)`, so runs are reproducible.
    """

    def reset(self, key: jax.Array) -> State:
        state = self.env.reset(key)
        info = dict(state.info, final_obs=state.obs, episode=jnp.zeros((), jnp.int32),
                    reset_key=key)
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        keep = {k: state.info[k] for k in ("final_obs", "episode", "reset_key")}
        inner = state.replace(info=_cleared_flags(
            {k: v for k, v in state.info.items() if k not in keep}))
        nxt = self.env.step(inner, action)
        episode = keep["episode"] + nxt.done.astype(jnp.int32)
        key = jax.random.fold_in(keep["reset_key"], episode)
        masked = getattr(self.env.unwrapped, "masked_reset", None)
        if masked is not None:
            # Host simulators reset only the lanes that are done (a select would reset them all).
            fresh = masked(nxt, nxt.done, key)
        else:
            fresh = jax.lax.cond(nxt.done, lambda: self.env.reset(key), lambda: nxt)
        data = jax.tree.map(lambda new, old: jnp.where(nxt.done, new, old), fresh.data, nxt.data)
        info = dict(nxt.info, steps=jnp.where(nxt.done, 0, nxt.info["steps"]),
                    final_obs=nxt.obs, episode=episode, reset_key=keep["reset_key"])
        return nxt.replace(data=data, obs=jnp.where(nxt.done, fresh.obs, nxt.obs), info=info)


def wrap(env: BaseEnv, action_repeat: int, episode_length: int) -> Env:
    """The paper's protocol around one control step: guard, repeat, episode limit."""
    return EpisodeLimit(ActionRepeat(ActionGuard(env), action_repeat), episode_length)
