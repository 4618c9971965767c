"""`python -m experiments.*` starts without the libraries' harmless messages that read as errors."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOISE = ("Failed to import warp", "Failed to import mujoco_warp", "settotalmass",
         "DISPLAY environment variable is missing", "GLFWError")


def _run(args, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    for name in ("MUJOCO_GL", "DISPLAY", "PYTHONWARNINGS"):  # a headless user's defaults
        env.pop(name, None)
    return subprocess.run([sys.executable, *args], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)


def test_train_starts_quietly(tmp_path):
    # What the libraries print without the filters (so that the test checks something real).
    bare = _run(["-c", "import envs; envs.make('cheetah-run')"], tmp_path)
    assert bare.returncode == 0, bare.stderr
    seen = [m for m in NOISE if m in bare.stdout + bare.stderr]
    if not seen:
        pytest.skip("the installed libraries print none of the start-up messages any more")

    p = _run(["-m", "experiments.train", "--task", "cheetah-run", "--out", str(tmp_path / "x"),
              "--env-steps", "1"], tmp_path)  # builds the env, then fails the budget check
    assert p.returncode == 2
    assert p.stdout == ""
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: invalid --env-steps=1 (train.env_steps)"), p.stderr
    for m in seen:
        assert m not in p.stdout + p.stderr


def test_filters_are_exact(tmp_path):
    """Only those messages go: other absl warnings, other prints and other warnings stay."""
    code = "\n".join([
        "import experiments, warnings",
        "from absl import logging",
        "logging.warning(\"compiler attribute 'settotalmass' is deprecated and will be removed\")",
        "logging.warning('another MuJoCo warning')",
        "print(\"Failed to import warp: No module named 'warp'\")",  # not from mujoco.mjx.warp
        "warnings.warn(\"(65550) b'X11: The DISPLAY environment variable is missing'\")",
        "import mujoco.mjx.warp",
        "print('after warp')",
    ])
    p = _run(["-c", code], tmp_path)
    assert p.returncode == 0, p.stderr
    assert "settotalmass" not in p.stderr
    assert "another MuJoCo warning" in p.stderr
    # our own print and warning (not from mujoco.mjx.warp / glfw) are kept
    assert p.stdout.splitlines() == ["Failed to import warp: No module named 'warp'",
                                     "after warp"]
    assert "DISPLAY environment variable is missing" in p.stderr


@pytest.mark.parametrize("args", [["experiments.describe", "--task", "walker-walk"],
                                  ["experiments.train", "--list-tasks"]])
def test_a_reader_that_stops_early_ends_the_command_quietly(args, tmp_path):
    # `python -m experiments.describe ... | head -1`: the reader is gone before the first write
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", *args], cwd=tmp_path, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    p.stdout.close()
    err = p.stderr.read()
    assert p.wait(timeout=300) == 141, err  # a shell's status for a command ended by SIGPIPE
    assert err == ""
