"""The README's commands, run as a user types them: from a working directory, with its relative
paths, only shrunk (a tiny budget and model) so that they finish in minutes.

The commands are read out of the README's bash blocks, so a README that drifts from the code
fails here. The set-up command and every command of "Using it" take minutes to compile: they
run with `-m slow` (CI runs the set-up command's test).
"""

import re
import shlex

import pytest

from helpers import README, ROOT, readme_commands, run, run_set_up_command, shrunk


def test_readme_has_the_two_set_up_commands():
    setup = README[README.index("## Set-up"):README.index("## Using it")]
    blocks = re.findall(r"```bash\n(.*?)```", setup, re.S)
    assert len(blocks) == 2
    assert 'pip install -e ".[dev]"' in blocks[0] and "python -m experiments.train" in blocks[0]
    assert "python -m pytest -q" in blocks[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'pip install -e ".[dev]"' in ci and "python -m pytest -q\n" in ci


def test_the_model_table_gives_what_describe_counts():
    """The README's table of the `paper` walker-walk agent: parameters, sequential calls and FLOPs
    as `describe` counts them (a table left at an older model's figures fails here)."""
    from experiments.describe import describe

    d, plan = describe("walker-walk"), describe("walker-walk")["planning"]

    def cell(row):
        return re.search(rf"^\| {re.escape(row)} \| ([^|]*) \|", README, re.M).group(1).strip()

    assert cell("TDM parameters") == f"{d['tdm_params']:,}"
    assert cell("QT parameters") == f"{d['qt_params']:,}"
    assert cell("total") == f"{d['total_params']:,}"
    assert cell("sequential transformer calls per decision").startswith(
        f"{plan['tdm_calls']} TDM + {plan['qt_calls']} QT ")
    assert cell("FLOPs per decision").startswith(
        f"{plan['flops'] / 1e12:.2f} TFLOP ({plan['flops_without_cache'] / 1e12:.2f} without")
    assert cell("FLOPs per update (batch 512 x 20 steps)") == f"{d['update_flops'] / 1e12:.2f} TFLOP"


@pytest.mark.slow
def test_set_up_command_runs_as_written(set_up_run):
    """The first set-up command from a fresh working directory, relative --out and all (the
    session's shared run, which test_evaluate evaluates)."""
    assert "compiled afresh" in set_up_run.result.stderr


@pytest.mark.slow
def test_second_start_comes_from_the_compilation_cache(tmp_path):
    argv = run_set_up_command(tmp_path, tmp_path / "xla-cache").argv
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
