"""cheetah-run: dm_control's planar cheetah (suite/cheetah.py, task `run`) on MJX.

One 0.01 s physics step per control step. Observation [17]: qpos[1:] [8], qvel [9]. Reward:
tolerance(torso subtree velocity x, (10, inf), margin 10, linear, value_at_margin 0). A reset
draws the six leg hinges U(range), then settles for 200 zero-control physics steps; only a
physics error ends an episode; success is 0. Under `jax.vmap`, `envs.core.AutoReset` would run
this costly reset at every decision (a batched `lax.cond` runs both branches): reset the whole
batch at episode boundaries instead (DMC episodes all have the same length).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from dm_control.suite import cheetah as dm_cheetah
from mujoco import mjx

from envs import registry
from envs.dmc import common
from envs.dmc.rewards import tolerance

RUN_SPEED = 10.0
SETTLE_STEPS = 200


class CheetahRun(common.DMCEnv):
    observation_size = registry.spec("cheetah-run").observation_size
    n_sub_steps = 1

    def __init__(self):
        super().__init__(common.load_model(dm_cheetah))
        m = self.mj_model
        if m.nq != m.njnt:  # dm_control's own indexing assumption
            raise ValueError(f"cheetah model has nq={m.nq} != njnt={m.njnt}")
        limited = np.flatnonzero(m.jnt_limited == 1)
        self._limited_qpos = m.jnt_qposadr[limited]
        self.init_low, self.init_high = m.jnt_range[limited, 0], m.jnt_range[limited, 1]
        self._subtreelinvel_x = int(m.sensor("torso_subtreelinvel").adr[0])

    def _initial_data(self, draws: jax.Array) -> mjx.Data:
        m = self.mjx_model
        # As dm_control: qpos is written after the reset's forward pass at qpos0, so the first
        # settling step's step2 sees the stale qpos0 position stage (see common.py).
        d = common.reset_data(m, jnp.asarray(self.mj_model.qpos0, jnp.float32))
        d = d.replace(qpos=d.qpos.at[self._limited_qpos].set(draws))
        d = common.physics_step(m, d, jnp.zeros((m.nu,), jnp.float32), SETTLE_STEPS)
        return d.replace(time=jnp.zeros_like(d.time))

    def _observe(self, data: mjx.Data) -> jax.Array:
        return jnp.concatenate([data.qpos[1:], data.qvel])

    def _reward(self, data: mjx.Data) -> jax.Array:
        return tolerance(data.sensordata[self._subtreelinvel_x], bounds=(RUN_SPEED, float("inf")),
                         margin=RUN_SPEED, value_at_margin=0.0, sigmoid="linear")
