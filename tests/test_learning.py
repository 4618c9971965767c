"""Learning (issues 5 and 11): `qt-tdm --preset tiny` on cheetah-run and on MetaWorld's
drawer-open, through the command line, beats uniformly random actions on the same environment
within a few CPU minutes (drawer-open: by its success rate, which random actions never reach).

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

import numpy as np
import pytest

from experiments.reference import random_reference

ROOT = Path(__file__).resolve().parents[1]

TASK, STEPS, SEEDS, EVAL_EPISODES = "cheetah-run", 30_000, 2, 4


def random_returns(task, episodes, seed=0):
    return np.asarray(random_reference(task, episodes, seed)["returns"])


def evaluations(tmp_path, task, steps, seeds, eval_episodes) -> list[dict]:
    """Every eval.csv row of a `tiny` run of the command line."""
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS="")
    subprocess.run([sys.executable, "-m", "experiments.train", "--task", task, "--preset", "tiny",
                    "--seeds", str(seeds), "--env-steps", str(steps),
                    "--set", f"train.eval_episodes={eval_episodes}", "--out", str(out),
                    "--no-progress", "--no-tensorboard"], env=env, check=True, timeout=1500)
    with open(out / "eval.csv", newline="") as f:
        return list(csv.DictReader(f))


def final_evaluations(tmp_path, task, steps, seeds, eval_episodes) -> list[dict]:
    """The last eval.csv rows (one per seed) of a `tiny` run of the command line."""
    rows = [r for r in evaluations(tmp_path, task, steps, seeds, eval_episodes)
            if int(r["env_step"]) == steps]
    assert len(rows) == seeds
    return rows


@pytest.mark.slow
def test_tiny_qt_tdm_beats_random_actions(tmp_path):
    rows = evaluations(tmp_path, TASK, STEPS, SEEDS, EVAL_EPISODES)
    final = np.array([float(r["return_mean"]) for r in rows if int(r["env_step"]) == STEPS])
    best = [max(float(r["return_mean"]) for r in rows if int(r["seed"]) == s) for s in range(SEEDS)]
    rand = random_returns(TASK, 16)
    # Random cheetah-run returns are about 13 +- 5; a tiny agent's seeds reach 30-55 by 30K steps.
    # The claim is on the mean over seeds at the end, and on every seed at its best evaluation:
    # a 4-episode evaluation of one seed swings by 10 from one evaluation to the next (on one
    # install a seed at 27.6 at 25K read 16.9 at 30K), so a per-seed bar on the last one is luck.
    assert final.mean() > rand.mean() + 3 * rand.std(), (final, rand.mean(), rand.std())
    assert min(best) > rand.mean() + 2 * rand.std(), (best, rand.mean(), rand.std())


@pytest.mark.slow
def test_tiny_qt_tdm_opens_the_drawer_where_random_actions_never_do(tmp_path):
    # RESULTS.md: at 50K env steps both seeds succeed in half their evaluation episodes, from 25K
    # on; random actions: 0 successes in 16 episodes, return 133 +- 42.
    task = "mw-drawer-open"
    rows = final_evaluations(tmp_path, task, 30_000, 2, 6)
    from qttdm_jax.config import make_config

    # through the env as the run builds it (the preset's MetaWorld reward scale included)
    ref = random_reference(task, 16, **make_config(task, preset="tiny").env.overrides())
    assert float(np.mean(ref["successes"])) == 0.0
    success = [float(r["success_rate"]) for r in rows]
    returns = np.array([float(r["return_mean"]) for r in rows])
    assert max(success) > 0, (success, returns)
    rand = np.asarray(ref["returns"])
    assert returns.mean() > rand.mean() + 3 * rand.std(), (returns, rand.mean(), rand.std())
