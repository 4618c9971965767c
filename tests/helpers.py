"""What several test modules share: a run small enough to train in about a minute, the command
line that starts it, CSV reading, the subprocess environment, random parameter trees."""

import csv
import os
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# `--set` overrides of a tiny run: 40-decision episodes (160 env steps at action repeat 4), 2 of
# them random, evaluations every 480 env steps (2 episodes), checkpoints every 2 episodes.
SMALL = [
    "env.episode_env_steps=160", "train.seed_steps=80", "train.eval_every=480",
    "train.eval_episodes=2", "train.checkpoint_every=2", "tdm.context_steps=4",
    "tdm.batch_size=8", "qt.batch_size=8", "planner.num_samples=16", "planner.num_qt_samples=2",
    "planner.iterations=2", "planner.num_elites=4", "agent.num_bins=16",
]


def args_for(out, *extra, steps=960, task="reacher-easy", agent="qt-tdm", seeds=1, sets=SMALL):
    """`python -m experiments.train` arguments of a SMALL run."""
    a = ["--task", task, "--agent", agent, "--seeds", str(seeds), "--env-steps", str(steps),
         "--preset", "tiny", "--out", str(out), "--no-progress"]
    for s in sets:
        a += ["--set", s]
    return a + list(extra)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def subprocess_env(**extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    env.update(extra)
    return env


def random_params(init, spec, seed=0, scale=0.5):
    """Every leaf of `init(spec, key)` drawn N(0, scale^2): zero init would hide wiring."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda k: init(spec, k), jax.random.key(0))
    return jax.tree.map(lambda s: (scale * rng.standard_normal(s.shape)).astype(np.float32),
                        shapes)


def state_from_physics(env, qpos, qvel, *, time=0.0, qacc_warmstart=None, act=None, target=None):
    """The state of DMC env `env` (unwrapped) whose physics is the given MuJoCo state, after
    dm_control's forward pass: what dm_control's `physics.set_state` + `after_reset` give.

    qacc_warmstart [nv] is the solver's starting point (zero as after a reset if None); `target`
    is the reacher's target (x, y). Reward and success are 0, as after a reset."""
    import jax.numpy as jnp
    from mujoco import mjx

    from envs.dmc.common import step1

    m = env.mjx_model
    d = mjx.make_data(m)
    d = d.replace(qpos=jnp.asarray(qpos, d.qpos.dtype), qvel=jnp.asarray(qvel, d.qvel.dtype),
                  time=jnp.asarray(time, d.time.dtype))
    if qacc_warmstart is not None:
        d = d.replace(qacc_warmstart=jnp.asarray(qacc_warmstart, d.qacc_warmstart.dtype))
    if act is not None and m.na:
        d = d.replace(act=jnp.asarray(act, d.act.dtype))
    d = step1(m, d)
    if target is not None:  # the reacher's target lives in the model part of its data
        xy = jnp.asarray(target, jnp.float32)[:2]
        d = env._with_target(d, jnp.concatenate([xy, jnp.full((1,), env._target_z)]))
    zero = jnp.zeros((), jnp.float32)
    return env._state(d, zero, zero)
