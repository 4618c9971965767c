"""reacher-easy: dm_control's two-link reacher (suite/reacher.py, task `easy`) on MJX.

One 0.02 s physics step per control step; contacts are off (the model's XML). Observation [6]:
qpos [2], target - finger [2], qvel [2]. Sparse reward: 1 within 0.06 of the target centre, else
0; `info["success"]` is reward > 0. A reset draws shoulder U(-pi, pi), wrist U(+-160 deg) and the
target at angle U(0, 2 pi), radius U(0.05, 0.20); the port keeps the target in the data's
`geom_xpos` row (rewritten after every step), so one compiled model serves a batch of targets.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from dm_control.suite import reacher as dm_reacher
from mujoco import mjx

from envs import registry
from envs.dmc import common
from envs.dmc.rewards import tolerance

BIG_TARGET = 0.05  # dm_control.suite.reacher._BIG_TARGET (the easy task)


class ReacherEasy(common.DMCEnv):
    observation_size = registry.spec("reacher-easy").observation_size
    n_sub_steps = 1

    def __init__(self):
        mj_model = common.load_model(dm_reacher)
        self._target = mj_model.geom("target").id
        self._finger = mj_model.geom("finger").id
        # dm_control sets the size on the model in every initialize_episode; it is a constant
        # of the task, so it is set once here (before the MJX copy is made).
        mj_model.geom_size[self._target, 0] = BIG_TARGET
        super().__init__(mj_model)
        self._radii = float(mj_model.geom_size[self._target, 0]
                            + mj_model.geom_size[self._finger, 0])
        self._target_z = float(mj_model.geom_pos[self._target, 2])
        # dm_control's draws: the joints (randomize_limited_and_rotational_joints), then the
        # target's angle and radius.
        self._random_qpos, low, high = common.randomized_joints(mj_model)
        self.init_low = np.concatenate([low, [0.0, 0.05]])
        self.init_high = np.concatenate([high, [2 * np.pi, 0.20]])

    def _with_target(self, d: mjx.Data, target: jax.Array) -> mjx.Data:
        return d.replace(geom_xpos=d.geom_xpos.at[self._target].set(target))

    def _initial_data(self, draws: jax.Array) -> mjx.Data:
        k = len(self._random_qpos)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32).at[self._random_qpos].set(draws[:k])
        angle, radius = draws[k], draws[k + 1]
        target = jnp.stack([radius * jnp.sin(angle), radius * jnp.cos(angle),
                            jnp.asarray(self._target_z, jnp.float32)])
        return self._with_target(common.reset_data(self.mjx_model, qpos), target)

    def _advance(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        # Kinematics rewrites geom_xpos from the model's geom_pos; the episode's target survives.
        target = data.geom_xpos[self._target]
        return self._with_target(super()._advance(data, action), target)

    def _observe(self, data: mjx.Data) -> jax.Array:
        return jnp.concatenate([data.qpos, self._finger_to_target(data), data.qvel])

    def _finger_to_target(self, data: mjx.Data) -> jax.Array:
        return data.geom_xpos[self._target, :2] - data.geom_xpos[self._finger, :2]

    def _reward(self, data: mjx.Data) -> jax.Array:
        dist = jnp.linalg.norm(self._finger_to_target(data))
        return tolerance(dist, (0.0, self._radii))

    def _success(self, data: mjx.Data, reward: jax.Array) -> jax.Array:
        return (reward > 0).astype(jnp.float32)
