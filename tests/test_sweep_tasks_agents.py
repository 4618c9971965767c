"""Every one of the nine tasks trains with each of the three agents through the command line.

A short run per pair (one random-phase episode, two planned and updated episodes, one
evaluation) on the tiny preset: MetaWorld is stepped through its host callback inside the same
compiled program as the DMC tasks' MJX physics. About an hour on 2 CPU cores, so it is its own
marker: `python -m pytest -m sweep`.
"""

import math

import pytest

import envs
from experiments import train as cli
from helpers import args_for, read_csv

AGENTS = ("qt-tdm", "tdm", "qt")


@pytest.mark.sweep
@pytest.mark.parametrize("agent", AGENTS)
@pytest.mark.parametrize("task", envs.names())
def test_every_task_trains_with_every_agent(task, agent, tmp_path):
    out = tmp_path / "run"
    assert cli.main(args_for(out, task=task, agent=agent, steps=480)) == 0
    rows = read_csv(out / "metrics.csv")
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2]
    losses = {"qt-tdm": ("tdm_loss", "qt_loss"), "tdm": ("tdm_loss",), "qt": ("qt_loss",)}[agent]
    for r in rows[1:]:  # updates start after the random episode
        assert all(math.isfinite(float(r[k])) for k in losses), r
        assert int(r["skipped_updates"]) == 0
    for r in rows:
        assert math.isfinite(float(r["episode_return"])) and float(r["success"]) in (0.0, 1.0)
    (ev,) = read_csv(out / "eval.csv")
    assert int(ev["env_step"]) == 480 and math.isfinite(float(ev["return_mean"]))
    assert 0.0 <= float(ev["success_rate"]) <= 1.0
