"""The README's commands, run as a user types them: from a working directory, with its relative
paths, only shrunk (a tiny budget and model) so that they finish in minutes.

The commands are read out of the README's bash blocks, so a README that drifts from the code
fails here. The set-up command runs in the default test session; every command of "Using it" in
order (`-m slow`).
"""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import SMALL

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()

# Appended to every training command: a budget and model that train in about a minute. The
# README's own --set entries come after these, so they still win.
SHRINK = ["--preset", "tiny", "--no-progress", "--no-tensorboard"] + [
    a for s in SMALL for a in ("--set", s)]


def readme_commands(section: str | None = None) -> list[str]:
    """Every `python -m experiments.X ...` of the README's bash blocks (of one section)."""
    text = README
    if section is not None:
        start = text.index(section)
        end = text.find("\n## ", start + len(section))
        text = text[start:end if end > 0 else None]
    cmds = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #")[0].strip()
            for part in line.split("&&"):
                part = part.strip()
                if part.startswith("python -m experiments."):
                    cmds.append(part)
    return cmds


def shrunk(cmd: str) -> list[str]:
    argv = shlex.split(cmd)
    module = argv[2]
    if module == "experiments.train" and "--list-tasks" not in argv:
        steps = 1280 if "--resume" in argv else 960
        extra = [] if "--resume" in argv else SHRINK
        horizon = [a.split("=")[1] for a in argv if a.startswith("planner.horizon=")]
        if horizon:  # the TDM's context must hold the planning horizon
            extra = extra + ["--set", f"tdm.context_steps={int(horizon[0])}"]
        # the README's own --set entries stay last, so they win; the budget is ours
        return [sys.executable] + argv[1:3] + extra + argv[3:] + ["--env-steps", str(steps)]
    return [sys.executable] + argv[1:]


def run(argv, cwd, **env):
    full = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", **env)
    res = subprocess.run(argv, cwd=cwd, env=full, capture_output=True, text=True, timeout=1800)
    assert res.returncode == 0, (argv, res.stderr[-3000:])
    return res


def test_readme_has_the_two_set_up_commands():
    setup = README[README.index("## Set-up"):README.index("## Using it")]
    blocks = re.findall(r"```bash\n(.*?)```", setup, re.S)
    assert len(blocks) == 2
    assert 'pip install -e ".[dev]"' in blocks[0] and "python -m experiments.train" in blocks[0]
    assert "python -m pytest -q" in blocks[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'pip install -e ".[dev]"' in ci and "python -m pytest -q\n" in ci


def run_set_up_command(tmp_path, cache):
    (cmd,) = readme_commands("## Set-up")
    argv = shrunk(cmd)
    out = Path(argv[argv.index("--out") + 1])
    assert not out.is_absolute()  # the README's form, which once crashed at its first checkpoint
    res = run(argv, tmp_path, QTTDM_COMPILE_CACHE=str(cache))
    run_dir = tmp_path / out
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit()) == ["4", "6"]
    assert (run_dir / "eval.csv").read_text().count("\n") == 1 + 2 * 2
    return argv, res


def test_set_up_command_runs_as_written(tmp_path):
    """The first set-up command from a fresh working directory, relative --out and all."""
    _, first = run_set_up_command(tmp_path, tmp_path / "xla-cache")
    assert "compiled afresh" in first.stderr


@pytest.mark.slow
def test_second_start_comes_from_the_compilation_cache(tmp_path):
    argv, _ = run_set_up_command(tmp_path, tmp_path / "xla-cache")
    second = run(argv + ["--force"], tmp_path, QTTDM_COMPILE_CACHE=str(tmp_path / "xla-cache"))
    assert "from the compilation cache" in second.stderr, second.stderr[-2000:]


@pytest.mark.slow
def test_every_command_of_using_it_runs(tmp_path):
    cmds = readme_commands("## Using it")
    assert any("--resume" in c for c in cmds) and any("experiments.plot" in c for c in cmds)
    for cmd in cmds:
        run(shrunk(cmd), tmp_path)
    figures = [a for c in cmds if "experiments.plot" in c for a in shlex.split(c)
               if a.endswith(".png")]
    assert figures and all((tmp_path / f).stat().st_size > 1000 for f in figures)
