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

import numpy as np
import pytest

from experiments.study import random_reference

ROOT = Path(__file__).resolve().parents[1]

TASK, STEPS, SEEDS, EVAL_EPISODES = "cheetah-run", 30_000, 2, 4


def random_returns(task, episodes, seed=0):
    return np.asarray(random_reference(task, episodes, seed)["returns"])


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
