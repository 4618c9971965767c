"""Learning (issue 5): `qt-tdm --preset tiny` on cheetah-run, through the command line, beats
uniformly random actions on the same environment by a wide margin within a few CPU minutes.

The reference is the simulator alone: uniform random actions in [-1, 1]^N, episodes as the
agent's (same wrappers, action repeat and length). The run is a subprocess with XLA's normal
optimisation (conftest lowers it to make compiles cheap, which makes this run 3x slower): about
10 minutes on 2 cores, so `slow`.
"""

import csv
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs

ROOT = Path(__file__).resolve().parents[1]

TASK, STEPS, SEEDS, EVAL_EPISODES = "cheetah-run", 30_000, 2, 4


def random_returns(task, episodes, seed=0):
    env = envs.make(task)

    def episode(key):
        k_reset, k_act = jax.random.split(key)

        def step(state, k):
            a = jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0)
            state = env.step(state, a)
            return state, state.reward

        keys = jax.random.split(k_act, env.episode_length)
        _, rewards = jax.lax.scan(step, env.reset(k_reset), keys)
        return jnp.sum(rewards)

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    return np.asarray(jax.jit(jax.vmap(episode))(keys))


@pytest.mark.slow
def test_tiny_qt_tdm_beats_random_actions(tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS="")
    subprocess.run([sys.executable, "-m", "experiments.train", "--task", TASK, "--preset", "tiny",
                    "--seeds", str(SEEDS), "--env-steps", str(STEPS),
                    "--set", f"train.eval_episodes={EVAL_EPISODES}", "--out", str(out),
                    "--no-progress", "--no-tensorboard"], env=env, check=True, timeout=1500)
    with open(out / "eval.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["env_step"]) == STEPS]
    assert len(rows) == SEEDS
    learned = np.array([float(r["return_mean"]) for r in rows])
    rand = random_returns(TASK, 16)
    # Random cheetah-run returns are about 16 +- 6; a tiny agent reaches 40-55 at 30K steps.
    bar = rand.mean() + 3 * rand.std()
    assert learned.mean() > bar, (learned, rand.mean(), rand.std())
    assert learned.min() > rand.mean() + rand.std(), (learned, rand.mean(), rand.std())
