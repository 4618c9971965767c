"""The six MetaWorld tasks of the paper (Table 1), the real CPU simulator stepped from jitted code.

Each task is MetaWorld v3's `<task>-v3` (obs 39, action 4), goal observable, with goals and object
placements drawn afresh at every reset. `make_<task>(**overrides)` returns the paper's protocol
(`envs.core.wrap`: action guard, action repeat, episode limit) around `MetaWorldEnv`:

- `action_repeat` (default 2) env steps per decision, rewards summed, `info["success"]` the last
  env step's success as float32 (the paper's metric; the authors report the last step's success);
- `episode_env_steps` (default 200, so 100 decisions); MetaWorld's own `max_path_length` is set to
  it, so the episode fits and a lane stepped past its end raises (reset it: AutoReset does);
- `reward_scale` (default 1.0) multiplies MetaWorld's reward (in [0, 10] per env step); the
  authors' code trains on 0.5 x the reward, so pass `reward_scale=0.5` to match it;
- `max_lanes` (default 128), `workers` (default 1) and `parallel` ("thread" or "process"): the host
  pool (`envs/metaworld_host.py`), see below.
Episodes never terminate, they are truncated by the episode limit.

Host calls. `State.data` is a receipt `{"lane", "gen", "t"}` (int32 each) naming a simulator in the
Env's host pool; see `envs/metaworld_host.py` for how lanes are allocated, seeded (the reset key's
bits seed the lane's goal sampler: same key, same episode), recycled (the pool never exceeds
`max_lanes` simulators; programs sharing one Env get disjoint lanes) and validated (a copied,
replayed or stale State raises a `MetaWorldError` naming the task and the lane, as does any
exception inside MetaWorld). Every host call is an ordered IO callback (io_callback's own
ordered effect, lowered without io_callback's per-argument jax.Array conversion, see "the ordered
host call" below; `io_callback(..., ordered=True)` itself is the fallback), so XLA never drops,
duplicates or reorders it, wrapped in `jax.custom_batching.custom_vmap`: under `jax.vmap` the rule
stacks the lanes and calls the op again on the stacked arrays, so one decision of a whole batch is
ONE host call, also under nested vmaps (seeds x envs), `lax.scan` and `jax.jit`. The ops accept any
leading batch shape and flatten it themselves: an unbatched call is a batch of one lane.

One decision (`step_repeat`, used by `ActionRepeat`) is one host call whatever the repeat;
`masked_reset` (used by `AutoReset`) is one host call for the batch, skipped with `lax.cond` when no
lane of the batch is done. Each call carries one packed int32 array and returns one array (JAX
pays per callback argument). On GPU each host call is a device-host round trip.

Limits that come with a host simulator: a State cannot be branched, replayed or differentiated;
do not step lanes inside a `lax.cond` or `lax.while_loop` whose predicate differs between vmapped
lanes (vmap turns those into "run every lane, select afterwards", which would step lanes that
should not move; the receipts turn that into an error, not silent drift).

Scripted policies (`metaworld.policies.Sawyer<Task>V3Policy`) driven through this env with the
paper's action repeat 2 reach success within 200 env steps on all six tasks (tests check it), so no
task needs action_repeat=1; button-press-wall's policy sometimes lets go of the button before the
episode ends, so its last-step success can drop back to 0 (the paper's metric is that last step).
The authors' wrapper also takes one zero-action step after each reset and returns the pre-step
observation; we do not copy that quirk: the first observation is the reset's own.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap
from jax.extend.core import Primitive
from jax.interpreters import mlir

try:  # the public path if a later JAX promotes it; jax 0.10 has it only here
    from jax import io_callback  # type: ignore[attr-defined]
except ImportError:
    from jax.experimental import io_callback

from envs.core import BaseEnv, Env, State, initial_info, wrap
from envs import metaworld_host as host
from envs.metaworld_host import ACTION_SIZE, OBS_SIZE, PARALLEL_KINDS, LanePool, MetaWorldError

__all__ = [
    "MetaWorldEnv", "MetaWorldError", "TASKS", "make", "make_drawer_open", "make_plate_slide",
    "make_reach_wall", "make_hammer", "make_door_unlock", "make_button_press_wall",
]

# Registry name -> MetaWorld v3 task, in the paper's order.
TASKS = {
    "mw-drawer-open": "drawer-open",
    "mw-plate-slide": "plate-slide",
    "mw-reach-wall": "reach-wall",
    "mw-hammer": "hammer",
    "mw-door-unlock": "door-unlock",
    "mw-button-press-wall": "button-press-wall",
}

# MetaWorld's Sawyer models: timestep 0.0025 s, frame_skip 5 per env step.
_CONTROL_TIMESTEP = 0.0125


# ---- the ordered host call ---------------------------------------------------------------------
# `io_callback` converts every argument into a jax.Array on the CPU device before calling Python
# (about 65 us for one tiny array here, more with cold caches after a MetaWorld step: measured
# +350 us per decision against +70 us without it). `_host_p` is the same ordered host call
# without that conversion: a primitive carrying io_callback's own ordered-IO effect (read off a
# traced io_callback, so scan/cond/jit thread its token exactly as for io_callback), lowered with
# `jax.interpreters.mlir.emit_python_callback`, the function io_callback itself lowers to. The
# callback gets and returns numpy arrays. A self-test at first use falls back to io_callback if
# this JAX version lowers it differently.


def _ordered_io_effect():
    spec = jax.ShapeDtypeStruct((), jnp.int32)
    jaxpr = jax.make_jaxpr(lambda: io_callback(lambda: np.zeros((), np.int32), spec,
                                               ordered=True))()
    (effect,) = jaxpr.effects
    return effect


_EFFECT = _ordered_io_effect()
_host_p = Primitive("metaworld_host_call")


def _host_abstract_eval(aval, *, fn, out_shape, out_dtype):
    del fn
    return aval.update(shape=out_shape, dtype=out_dtype, weak_type=False), {_EFFECT}


def _host_impl(arg, *, fn, out_shape, out_dtype):
    # Outside jit there is nothing to order against: call the host directly.
    del out_shape, out_dtype
    return jnp.asarray(fn(np.asarray(arg)))


def _host_lowering(ctx, arg, *, fn, out_shape, out_dtype):
    del out_shape, out_dtype
    token = ctx.tokens_in.get(_EFFECT)
    results, token, _ = mlir.emit_python_callback(
        ctx, lambda flat: (fn(flat),), token, [arg], ctx.avals_in, ctx.avals_out,
        has_side_effect=True, returns_token=True)
    ctx.set_tokens_out(ctx.tokens_in.update_tokens(mlir.TokenSet({_EFFECT: token})))
    return results


_host_p.def_impl(_host_impl)
_host_p.def_effectful_abstract_eval(_host_abstract_eval)
mlir.register_lowering(_host_p, _host_lowering)
_FAST: list[bool] = []  # [whether _host_p passed its self-test], decided at first use


def _fast_host_call_works() -> bool:
    if not _FAST:
        seen = []

        def echo(x):
            seen.append(int(x[0, 0]))
            return x + 1

        def body(c, x):
            return c, _host_p.bind(x, fn=echo, out_shape=(1, 1), out_dtype=np.dtype(np.int32))

        try:
            # Run now even if called while some function is being traced.
            with jax.ensure_compile_time_eval():
                out = jax.jit(lambda xs: jax.lax.scan(body, 0, xs)[1])(
                    jnp.arange(3, dtype=jnp.int32).reshape(3, 1, 1))
                ok = seen == [0, 1, 2] and np.asarray(out).ravel().tolist() == [1, 2, 3]
        except Exception:  # an API this JAX version changed: io_callback still works
            ok = False
        _FAST.append(ok)
    return _FAST[0]


def host_call_kind() -> str:
    """"primitive" (the fast ordered host call) or "io_callback" (the fallback)."""
    return "primitive" if _fast_host_call_works() else "io_callback"


def _host_call(callback: Callable, spec: jax.ShapeDtypeStruct, arg: jax.Array) -> jax.Array:
    """callback(numpy [B, W]) -> numpy `spec`, called once, in program order, never dropped."""
    if _fast_host_call_works():
        return _host_p.bind(arg, fn=callback, out_shape=spec.shape, out_dtype=np.dtype(spec.dtype))
    return io_callback(callback, spec, arg, ordered=True)


def _host_op(callback: Callable, in_width: int, out_width: int, out_dtype,
             skip: Callable | None = None) -> Callable:
    """A jittable, vmappable, ordered host call over lanes: `op(packed [..., in_width] int32)
    -> [..., out_width] out_dtype`, any leading batch shape.

    `callback(flat [B, in_width])` returns a numpy array [B, out_width]. Under vmap the rule
    broadcasts an unbatched input and calls the op again on the stacked array, so any number of
    vmaps collapse into one callback over all lanes. With `skip(flat) -> (pred, out)`, the callback
    is not made when `pred` (one scalar for the whole batch) is true.
    """

    def flat_call(packed):
        lead = packed.shape[:-1]
        flat = packed.reshape(math.prod(lead), in_width)
        spec = jax.ShapeDtypeStruct((flat.shape[0], out_width), out_dtype)

        def call():
            return _host_call(callback, spec, flat)

        if skip is None:
            out = call()
        else:
            pred, fallback = skip(flat)
            out = jax.lax.cond(pred, lambda: fallback, call)
        return out.reshape(lead + (out_width,))

    @custom_vmap
    def op(packed):
        return flat_call(packed)

    @op.def_vmap
    def _rule(axis_size, in_batched, packed):
        if not in_batched[0]:
            packed = jnp.broadcast_to(packed, (axis_size,) + packed.shape)
        return op(packed), True

    return op


def _bits(x: jax.Array) -> jax.Array:
    return jax.lax.bitcast_convert_type(x, jnp.int32)


def _floats(x: jax.Array) -> jax.Array:
    return jax.lax.bitcast_convert_type(x, jnp.float32)


def _column(x: jax.Array) -> jax.Array:
    return jnp.asarray(x, jnp.int32)[..., None]


class MetaWorldEnv(BaseEnv):
    """One MetaWorld v3 task; `step` is one env step, `step_repeat` a whole decision.

    obs [39] float32 (hand, gripper, objects, the previous frame of those, goal), action [4] in
    [-1, 1] (hand xyz delta, gripper effort). Wrap with `envs.core.wrap` (the factories do).
    """

    observation_size = OBS_SIZE
    action_size = ACTION_SIZE
    control_timestep = _CONTROL_TIMESTEP

    def __init__(self, task: str, *, episode_env_steps: int = 200, reward_scale: float = 1.0,
                 max_lanes: int = 128, workers: int = 1, parallel: str = "thread"):
        self.task = task
        self.name = f"mw-{task}"
        self.episode_env_steps = episode_env_steps
        self.reward_scale = float(reward_scale)
        _fast_host_call_works()  # decide the host-call path here, outside any trace
        self.pool = LanePool(task, max_path_length=episode_env_steps, max_lanes=max_lanes,
                             workers=workers, parallel=parallel)
        self.episode_length = episode_env_steps
        pool = self.pool
        self._reset_op = _host_op(functools.partial(host.packed_reset, pool), host.RESET_IN,
                                  host.RESET_OUT, jnp.int32)
        self._masked_reset_op = _host_op(functools.partial(host.packed_masked_reset, pool),
                                         host.MASKED_IN, host.MASKED_OUT, jnp.int32,
                                         skip=_nothing_done)
        self._step_ops: dict[int, Callable] = {}

    def _step_op(self, repeat: int) -> Callable:
        if repeat not in self._step_ops:
            callback = functools.partial(host.packed_step, self.pool, repeat)
            self._step_ops[repeat] = _host_op(callback, host.STEP_IN, host.STEP_OUT, jnp.float32)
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
        zero = jnp.zeros((), jnp.float32)
        return State(data=data, obs=_floats(out[..., 2:]), reward=zero,
                     done=jnp.zeros((), jnp.bool_), truncated=jnp.zeros((), jnp.bool_),
                     info=initial_info())

    def step(self, state: State, action: jax.Array) -> State:
        return self.step_repeat(state, action, 1)

    def step_repeat(self, state: State, action: jax.Array, repeat: int) -> State:
        """`repeat` env steps with the same action in ONE host call; reward summed, success last."""
        d = state.data
        action = jnp.asarray(action, jnp.float32)
        packed = jnp.concatenate([_column(d["lane"]), _column(d["gen"]), _column(d["t"]),
                                  _bits(action)], axis=-1)
        out = self._step_op(repeat)(packed)
        data = dict(d, t=d["t"] + repeat)
        return state.replace(data=data, obs=out[..., :OBS_SIZE],
                             reward=self._scaled(out[..., OBS_SIZE]),
                             done=jnp.zeros((), jnp.bool_), truncated=jnp.zeros((), jnp.bool_),
                             info=dict(state.info, success=out[..., OBS_SIZE + 1]))

    def _scaled(self, reward: jax.Array) -> jax.Array:
        return reward if self.reward_scale == 1.0 else reward * self.reward_scale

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


_DEFAULTS = dict(action_repeat=2, episode_env_steps=200, reward_scale=1.0, max_lanes=128,
                 workers=1, parallel="thread")


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"invalid {name}={value!r}: accepted values are integers >= 1")
    return value


def make(task: str, **overrides: Any) -> Env:
    """The paper's protocol around MetaWorld `task` (e.g. "hammer"); see the module docstring."""
    if task not in TASKS.values():
        raise ValueError(f"unknown MetaWorld task {task!r}: valid tasks are "
                         f"{', '.join(TASKS.values())}")
    unknown = sorted(set(overrides) - set(_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown override(s) {', '.join(map(repr, unknown))} for mw-{task}: "
                         f"accepted keys are {', '.join(_DEFAULTS)}")
    cfg = dict(_DEFAULTS, **overrides)
    repeat = _positive_int("action_repeat", cfg["action_repeat"])
    env_steps = _positive_int("episode_env_steps", cfg["episode_env_steps"])
    if env_steps % repeat:
        raise ValueError(f"episode_env_steps={env_steps} is not a multiple of action_repeat="
                         f"{repeat}: accepted values make episode_env_steps / action_repeat an "
                         "integer number of decisions")
    scale = cfg["reward_scale"]
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale):
        raise ValueError(f"invalid reward_scale={scale!r}: accepted values are finite numbers")
    _positive_int("max_lanes", cfg["max_lanes"])
    _positive_int("workers", cfg["workers"])
    if cfg["parallel"] not in PARALLEL_KINDS:
        raise ValueError(f"invalid parallel={cfg['parallel']!r}: accepted values are "
                         f"{', '.join(PARALLEL_KINDS)}")
    base = MetaWorldEnv(task, episode_env_steps=env_steps, reward_scale=float(scale),
                        max_lanes=cfg["max_lanes"], workers=cfg["workers"],
                        parallel=cfg["parallel"])
    return wrap(base, repeat, env_steps // repeat)


def make_drawer_open(**overrides: Any) -> Env:
    return make("drawer-open", **overrides)


def make_plate_slide(**overrides: Any) -> Env:
    return make("plate-slide", **overrides)


def make_reach_wall(**overrides: Any) -> Env:
    return make("reach-wall", **overrides)


def make_hammer(**overrides: Any) -> Env:
    return make("hammer", **overrides)


def make_door_unlock(**overrides: Any) -> Env:
    return make("door-unlock", **overrides)


def make_button_press_wall(**overrides: Any) -> Env:
    return make("button-press-wall", **overrides)
