"""What the three DMC ports share: dm_control's models on MJX, its step order, the task skeleton.

Like dm_control's `Physics.step` (`legacy_step=True`, the suite's default), `physics_step` keeps
the data one half-step ahead: a control step ends with `mj_step1`'s stages, so observations and
rewards read the post-step state, and the next begins with `mj_step2`'s (with a stale position
stage after a task edits `qpos`, as cheetah's reset does, exactly as in dm_control). The models
run with MuJoCo's settings unchanged; the only difference is float32 (tests/test_envs_dmc.py).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.core import BaseEnv, State, initial_state, stepped


def load_model(domain_module: Any) -> mujoco.MjModel:
    """The MuJoCo model of a dm_control suite domain (e.g. `dm_control.suite.walker`), unchanged."""
    xml, assets = domain_module.get_model_and_assets()
    return mujoco.MjModel.from_xml_string(xml, assets)


def put_model(mj_model: mujoco.MjModel) -> mjx.Model:
    """The MJX (pure-JAX implementation) copy of `mj_model`, float32 under JAX's defaults.

    The JAX implementation is named explicitly so that CPU and GPU run the same code (MJX could
    otherwise pick its Warp backend on CUDA when that is installed).
    """
    if mj_model.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
        # dm_control's legacy step treats RK4 differently; the three DMC tasks all use Euler.
        raise ValueError(f"unsupported integrator {mujoco.mjtIntegrator(mj_model.opt.integrator)}:"
                         " the DMC ports implement dm_control's step for mjINT_EULER only")
    return mjx.put_model(mj_model, impl="jax")


def step1(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """`mj_step1`: the position and velocity stages and their sensors."""
    d = mjx.fwd_position(m, d)
    d = mjx.sensor_pos(m, d)
    d = mjx.fwd_velocity(m, d)
    return mjx.sensor_vel(m, d)


def step2(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """`mj_step2` for the Euler integrator: actuation, acceleration, constraints, integration.

    Uses whatever position/velocity stage `d` holds (normally from the last `step1`).
    """
    d = mjx.fwd_actuation(m, d)
    d = mjx.fwd_acceleration(m, d)
    if d._impl.efc_J.size == 0:  # no constraint rows at all (as `mjx.forward` does)
        d = d.replace(qacc=d.qacc_smooth)
    else:
        d = mjx.solve(m, d)
        d = mjx.sensor_acc(m, d)
    return mjx.euler(m, d)


def physics_step(m: mjx.Model, d: mjx.Data, ctrl: jax.Array, n_sub_steps: int) -> mjx.Data:
    """One dm_control control step: set `ctrl` [nu], then `n_sub_steps` times step2 + step1."""
    d = d.replace(ctrl=jnp.asarray(ctrl, d.ctrl.dtype))

    def sub(d, _):
        return step1(m, step2(m, d)), None

    if n_sub_steps == 1:
        return sub(d, None)[0]
    d, _ = jax.lax.scan(sub, d, None, length=n_sub_steps)
    return d


def reset_data(m: mjx.Model, qpos: jax.Array) -> mjx.Data:
    """Fresh data (as after `mj_resetData`: zero velocity, time and warm start) at `qpos` [nq],
    brought up to date by `step1`.

    dm_control's reset ends with `mj_forward`; only its position/velocity stages reach the
    observation or the next step (the solver warm-starts from `qacc_warmstart`, zero after a
    reset), so `step1` gives the same next step for less work.
    """
    d = mjx.make_data(m)
    return step1(m, d.replace(qpos=jnp.asarray(qpos, d.qpos.dtype)))


def randomized_joints(mj_model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What dm_control's `randomize_limited_and_rotational_joints` draws, in its order.

    Returns (qpos addresses [K], lows [K], highs [K]): in joint order, a limited hinge or slide
    is drawn U(range), an unlimited hinge U(-pi, pi); an unlimited slide is left alone. (Ball and
    free joints do not occur in the three tasks and are rejected.)
    """
    hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
    adrs, lows, highs = [], [], []
    for j in range(mj_model.njnt):
        kind = int(mj_model.jnt_type[j])
        if kind not in (hinge, slide):
            raise ValueError(f"joint {j} has type {mujoco.mjtJoint(kind)}: only hinge and slide "
                             "joints are supported")
        if mj_model.jnt_limited[j]:
            lo, hi = mj_model.jnt_range[j]
        elif kind == hinge:
            lo, hi = -np.pi, np.pi
        else:
            continue
        adrs.append(int(mj_model.jnt_qposadr[j]))
        lows.append(float(lo))
        highs.append(float(hi))
    return np.array(adrs, np.int32), np.array(lows), np.array(highs)


class DMCEnv(BaseEnv):
    """One dm_control control step of a suite task on MJX (subclasses define the task).

    A reset is a function of K uniform numbers in dm_control's order, in ranges `init_low` and
    `init_high` [K]: `sample_init(key)` draws them, `reset_with(draws)` builds the first state,
    so a reset can be replayed from dm_control's own draws.

    Subclasses set `n_sub_steps`, `observation_size`, `init_low`, `init_high`, and
    implement `_initial_data(draws [K]) -> mjx.Data` (brought up to date), `_observe(data) ->
    [M]` and `_reward(data) -> []`; `_success(data, reward)` defaults to 0.
    """

    n_sub_steps: int
    init_low: np.ndarray
    init_high: np.ndarray

    def __init__(self, mj_model: mujoco.MjModel):
        self.mj_model = mj_model
        self.mjx_model = put_model(mj_model)
        self.action_size = int(mj_model.nu)
        self.control_timestep = float(mj_model.opt.timestep) * self.n_sub_steps

    # -- task hooks (the others are the subclass's: see the class docstring) ----------------
    def _success(self, data: mjx.Data, reward: jax.Array) -> jax.Array:
        return jnp.zeros((), jnp.float32)

    # -- protocol --------------------------------------------------------------------------
    def sample_init(self, key: jax.Array) -> jax.Array:
        """The random numbers of one reset [K], U(init_low, init_high)."""
        return jax.random.uniform(key, self.init_low.shape, jnp.float32,
                                  jnp.asarray(self.init_low, jnp.float32),
                                  jnp.asarray(self.init_high, jnp.float32))

    def reset_with(self, draws: jax.Array) -> State:
        """The first state of the episode that `draws` [K] (dm_control's order) define."""
        data = self._initial_data(jnp.asarray(draws, jnp.float32))
        return initial_state(data, self._observe(data))

    def reset(self, key: jax.Array) -> State:
        """A new episode from dm_control's initial-state distribution; reward 0."""
        return self.reset_with(self.sample_init(key))

    def _advance(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        return physics_step(self.mjx_model, data, action, self.n_sub_steps)

    def step(self, state: State, action: jax.Array) -> State:
        """One control step (`n_sub_steps` physics steps) with `action` [N] as the controls.

        Reads the physics only from `state.data`. Ends the episode only when the physics goes
        non-finite (`envs.core.stepped`: `info["physics_error"]`, reward 0, the last
        finite observation; `data` keeps the non-finite state, so stepping it again is flagged
        again until a reset). `info["steps"]` is left to the episode-limit wrapper.
        """
        data = self._advance(state.data, action)
        reward = self._reward(data)
        state_finite = jnp.all(jnp.isfinite(jnp.concatenate([data.qpos, data.qvel, data.act])))
        return stepped(state, data, self._observe(data), reward, self._success(data, reward),
                       state_finite)

    def replayed(self, data: mjx.Data) -> tuple[mujoco.MjModel, list[mujoco.MjData]]:
        """For drawing: the model and one MjData per state of `data` (leading axis: steps), as
        the env holds them (MJX's position stage is current after every step, and a port may
        keep episode state there, e.g. reacher's target in geom_xpos). MJX leaves the lights'
        and cameras' poses at zero, which the scene would light from the origin: they are
        computed here from the bodies' poses, as MuJoCo's own forward pass does."""
        frames = mjx.get_data(self.mj_model, data)
        frames = frames if isinstance(frames, list) else [frames]
        for d in frames:
            mujoco.mj_camlight(self.mj_model, d)
        return self.mj_model, frames


def make_task(name: str, base_factory: Callable[[], DMCEnv], overrides: dict[str, Any]) -> BaseEnv:
    """Task `name`'s base env with `overrides` (checked by `envs.registry.settings`), which
    `envs.make` wraps in the paper's protocol."""
    base = base_factory()
    if "ls_iterations" in overrides:
        base.mj_model.opt.ls_iterations = overrides["ls_iterations"]
        base.mjx_model = put_model(base.mj_model)
    if overrides.get("simulator", "mjx") == "mujoco":
        from envs.dmc.host import HostDMCEnv

        base = HostDMCEnv(base, *name.split("-"))
    return base
