"""walker-walk: dm_control's planar walker (suite/walker.py, task `walk`) on MJX.

Ten 0.0025 s physics steps per control step. Observation [24]: orientations [14] (xmat xx, xz of
the 7 bodies after the world), torso height [1], qvel [9]. Reward: (3 standing + upright) / 4 *
(5 move + 1) / 6, dm_control's terms. A reset draws rooty U(-pi, pi) and the leg hinges U(range)
at zero velocity; only a physics error ends an episode; success is 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from dm_control.suite import walker as dm_walker
from mujoco import mjx

from envs import registry
from envs.dmc import common
from envs.dmc.rewards import tolerance

CONTROL_TIMESTEP = 0.025  # dm_control.suite.walker._CONTROL_TIMESTEP
STAND_HEIGHT = 1.2
WALK_SPEED = 1.0


class WalkerWalk(common.DMCEnv):
    observation_size = registry.spec("walker-walk").observation_size

    def __init__(self):
        mj_model = common.load_model(dm_walker)
        self.n_sub_steps = round(CONTROL_TIMESTEP / mj_model.opt.timestep)
        super().__init__(mj_model)
        self._torso = mj_model.body("torso").id
        self._subtreelinvel_x = int(mj_model.sensor("torso_subtreelinvel").adr[0])
        self._random_qpos, self.init_low, self.init_high = common.randomized_joints(mj_model)

    def _initial_data(self, draws: jax.Array) -> mjx.Data:
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32).at[self._random_qpos].set(draws)
        return common.reset_data(self.mjx_model, qpos)

    def _observe(self, data: mjx.Data) -> jax.Array:
        orientations = data.xmat[1:, 0, [0, 2]].reshape(-1)
        height = data.xpos[self._torso, 2:3]
        return jnp.concatenate([orientations, height, data.qvel])

    def _reward(self, data: mjx.Data) -> jax.Array:
        height = data.xpos[self._torso, 2]
        standing = tolerance(height, bounds=(STAND_HEIGHT, float("inf")), margin=STAND_HEIGHT / 2)
        upright = (1.0 + data.xmat[self._torso, 2, 2]) / 2.0
        stand_reward = (3.0 * standing + upright) / 4.0
        move = tolerance(data.sensordata[self._subtreelinvel_x],
                         bounds=(WALK_SPEED, float("inf")), margin=WALK_SPEED / 2,
                         value_at_margin=0.5, sigmoid="linear")
        return stand_reward * (5.0 * move + 1.0) / 6.0
