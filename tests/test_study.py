"""`experiments.study` and `experiments.reference`: random_reference against a Python loop over the same env and keys; the
command line's checks before anything trains, its reuse of stored records, its Ctrl-C."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import envs
from experiments import reference, study
from experiments.reference import random_reference
from qttdm_jax.config import TASKS
from helpers import ROOT, SMALL, read_csv, subprocess_env

TASK, OVERRIDES = "reacher-easy", {"episode_env_steps": 40}  # 10 decisions of 4 env steps


def loop_returns(episodes, seed, holds):
    """One episode at a time, one decision at a time: the random draws the docstring describes."""
    env = envs.make(TASK, **OVERRIDES)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    returns = {hold: [] for hold in holds}
    for hold in holds:
        for key in jax.random.split(jax.random.PRNGKey(seed), episodes):
            k_reset, k_act = jax.random.split(key)
            state, total = reset(k_reset), 0.0
            for k in jax.random.split(k_act, env.episode_length):
                a = np.array(jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0))
                if hold is not None:
                    a[hold[0]] = hold[1]
                state = step(state, a)
                total += float(state.reward)
            returns[hold].append(total)
    return returns


def test_random_reference_matches_a_python_loop_with_and_without_a_held_dimension():
    holds = (None, (1, -1.0))
    loop = loop_returns(3, 7, holds)
    for hold in holds:
        ref = random_reference(TASK, 3, 7, hold=hold, **OVERRIDES)
        np.testing.assert_allclose(ref["returns"], loop[hold], rtol=1e-5, atol=1e-6)
        assert len(ref["successes"]) == 3
    assert not np.allclose(loop[None], loop[holds[1]])  # the held dimension reached the physics


@pytest.mark.parametrize("hold", [(2, 0.0), (-1, 0.0), (0, 1.5), (0.0, 0.0), (True, 0.0),
                                  (0, "1"), (0, float("nan")), (0,), 3])
def test_bad_hold_names_the_field_and_the_accepted_values(hold):
    with pytest.raises(ValueError, match=r"hold=.*dim in 0\.\.1 and value in \[-1, 1\]"):
        random_reference(TASK, 1, hold=hold, **OVERRIDES)


# ---- the command line: flags checked before anything trains, records reused only as asked ----

ENV_SET = ["--set", "env.episode_env_steps=40"]


def nothing_trains(monkeypatch):
    """Makes the study fail the test if it computes a random reference or starts a run."""
    def trained(*a, **k):
        raise AssertionError("the study started work before refusing")

    # matplotlib's first import on a fresh machine builds its font cache, which runs fc-list
    # through subprocess: done here, before subprocess is patched
    import matplotlib.font_manager  # noqa: F401
    monkeypatch.setattr(study, "random_reference", trained)
    monkeypatch.setattr(study.subprocess, "Popen", trained)
    monkeypatch.setattr(study.subprocess, "run", trained)


def test_an_unknown_set_key_is_an_error_line_before_anything_trains(tmp_path, monkeypatch, capsys):
    nothing_trains(monkeypatch)
    argv = ["--tasks", "reacher-easy", "--out", str(tmp_path / "s"), "--set", "planner.horizn=9"]
    assert study.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "planner.horizn" in err and "Traceback" not in err


def test_a_second_study_of_one_directory_is_refused_before_it_touches_a_file(
        tmp_path, monkeypatch, capsys):
    """A study already training into --out (its lock held here) keeps a second one out: the
    second opened the running run's train.log for writing before the run's own lock refused it,
    and recorded rc 2 in its study.json."""
    from experiments import lock_out

    nothing_trains(monkeypatch)
    out = tmp_path / "s"
    run = out / "reacher-easy" / "qt-tdm"
    run.mkdir(parents=True)
    (run / "train.log").write_text("reacher-easy / qt-tdm: ... starting at iteration 0\n")
    held = lock_out(out)
    try:
        assert study.main(["--tasks", "reacher-easy", "--out", str(out)]) == 2
    finally:
        os.close(held)
    err = capsys.readouterr().err
    assert err.startswith(f"error: --out {out} is in use") and "Traceback" not in err
    assert (run / "train.log").read_text() == "reacher-easy / qt-tdm: ... starting at iteration 0\n"
    assert sorted(p.name for p in run.iterdir()) == ["train.log"]


def test_a_budget_given_as_a_set_entry_is_refused_with_the_flag_to_use(tmp_path, monkeypatch,
                                                                      capsys):
    """train gets the study's --env-steps after the --set entries, so --set train.env_steps was
    recorded in study.json and ignored (50K env steps trained instead of 1500)."""
    nothing_trains(monkeypatch)
    argv = ["--tasks", "reacher-easy", "--out", str(tmp_path / "s"), "--set",
            "train.env_steps=1500"]
    assert study.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --set train.env_steps") and "--env-steps N" in err
    assert not (tmp_path / "s").exists()


def test_a_budget_inside_the_seed_phase_is_an_error_line_before_anything_trains(
        tmp_path, monkeypatch, capsys):
    """train refuses this budget; the study asked it only after computing the reference and
    starting the run, printed "rc 2" and exited 0."""
    nothing_trains(monkeypatch)
    argv = ["--tasks", "reacher-easy", "--out", str(tmp_path / "s"), "--env-steps", "640"]
    assert study.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: invalid --env-steps=640 (train.env_steps)") and "seed_steps" in err


def test_a_failed_run_makes_the_study_fail_with_the_runs_error(tmp_path, capsys):
    """A run that stops with an error (here one only `make_train` sees: cuDNN attention on a
    CPU) is a failed study, with the run's own error line and its log, not exit 0; the figure
    asked for, with no finished run to draw, is said after it."""
    out, fig = tmp_path / "s", tmp_path / "fig.png"
    argv = ["--tasks", "reacher-easy", "--seeds", "1", "--env-steps", "960", "--random-episodes",
            "2", *ENV_SET, "--set", "train.seed_steps=40", "--set", "agent.attention=cudnn",
            "--out", str(out), "--figure", str(fig)]
    assert study.main(argv) == 1
    captured = capsys.readouterr()
    log = out / "reacher-easy" / "qt-tdm" / "train.log"
    assert (f"reacher-easy / qt-tdm: training (budget 960 env steps; progress in {log})"
            in captured.out), captured.out
    assert "reacher-easy / qt-tdm: rc 2" in captured.out
    run_error, figure_error = captured.err.splitlines()[-2:]
    assert run_error.startswith(
        f"error: reacher-easy / qt-tdm failed (rc 2; {log}): invalid agent.attention='cudnn'")
    assert figure_error == f"error: nothing to plot for --figure {fig}: no finished run in {out}"
    assert not fig.exists()


def test_a_name_given_twice_is_one_task():
    """--tasks reacher-easy,reacher-easy listed and 'trained' the same run twice."""
    assert study._names("reacher-easy,walker-walk,reacher-easy", TASKS, "--tasks") == [
        "reacher-easy", "walker-walk"]


def test_ctrl_c_outside_a_run_is_one_line_and_exit_130(tmp_path, monkeypatch, capsys):
    """A Ctrl-C while the study itself works (here: computing the random reference, where
    Python raises KeyboardInterrupt) stops it with one line, as one during a run does."""
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(study, "random_reference", interrupted)
    assert study.main(["--tasks", "reacher-easy", "--out", str(tmp_path / "s")]) == 130
    err = capsys.readouterr().err
    assert err.startswith("stopped by SIGINT") and "Traceback" not in err


@pytest.mark.parametrize("flag, name", [("--report", "file/table.md"), ("--report", "."),
                                        ("--figure", "file/fig.png"), ("--figure", "fig.xyz")])
def test_an_unwritable_report_or_figure_is_an_error_line_before_anything_trains(
        tmp_path, monkeypatch, capsys, flag, name):
    nothing_trains(monkeypatch)
    (tmp_path / "file").write_text("a file, not a folder")
    argv = ["--tasks", "reacher-easy", "--out", str(tmp_path / "s"), flag, str(tmp_path / name)]
    assert study.main(argv) == 2
    err = capsys.readouterr().err
    # matplotlib's first import in a fresh environment says it is building its font cache first
    assert err.splitlines()[-1].startswith("error: ") and flag in err.splitlines()[-1], err
    assert "Traceback" not in err


def test_a_report_into_a_missing_folder_is_written(tmp_path, capsys):
    table = tmp_path / "new" / "table.md"
    _hand_made_run(tmp_path / "s", "reacher-easy", [(2.5, 0.0)], [0.0, 2.0], [0.0, 0.0])
    argv = ["--tasks", "none", "--out", str(tmp_path / "s"), "--report", str(table)]
    assert study.main(argv) == 0
    assert table.read_text().startswith("| task | agent |")
    assert "| reacher-easy | qt-tdm | 800 | 2.5 |" in table.read_text()


@pytest.mark.parametrize("made", [False, True])
def test_reporting_a_directory_without_a_finished_run_is_an_error_line(tmp_path, capsys, made):
    """A mistyped --out, or a study whose runs have not finished: nothing to report."""
    out = tmp_path / "typo"
    if made:
        (out / "reacher-easy").mkdir(parents=True)
        (out / "reacher-easy" / "random.json").write_text("{}")
    for flag, name in (("--report", "t.md"), ("--figure", "f.png")):
        argv = ["--tasks", "none", "--out", str(out), flag, str(tmp_path / name)]
        assert study.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --out") and "typo" in err and "no finished study run" in err
        assert not (tmp_path / name).exists() and out.exists() == made


@pytest.fixture(scope="module")
def reference_only(tmp_path_factory):
    """A study directory holding reacher-easy's random.json only (2 episodes of 40 env steps)."""
    out = tmp_path_factory.mktemp("study") / "s"
    argv = ["--tasks", "reacher-easy", "--agents", "none", "--random-episodes", "2", *ENV_SET]
    assert study.main(argv + ["--out", str(out)]) == 0
    return out, argv


def test_agents_none_prints_each_tasks_random_reference(reference_only, tmp_path, capsys):
    out = tmp_path / "s"
    shutil.copytree(reference_only[0], out)
    assert study.main(reference_only[1] + ["--out", str(out)]) == 0
    ref = json.loads((out / "reacher-easy" / "random.json").read_text())
    returns = np.array(ref["returns"], dtype=np.float64)
    assert capsys.readouterr().out == (
        f"reacher-easy: random return {returns.mean():.1f} +- {returns.std():.1f} over 2 "
        f"episodes ({out / 'reacher-easy' / 'random.json'})\n")


@pytest.mark.parametrize("change, field", [(["--random-episodes", "3"], "episodes"),
                                           (["--set", "env.episode_env_steps=80"], "env")])
def test_random_json_is_reused_only_for_the_same_episodes_and_env(
        reference_only, monkeypatch, capsys, change, field):
    out, argv = reference_only
    before = (out / "reacher-easy" / "random.json").read_text()
    nothing_trains(monkeypatch)
    assert study.main(argv + ["--out", str(out)]) == 0  # the same request: reused
    capsys.readouterr()
    assert study.main(argv + change + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and f"with {field} " in err and "--out" in err
    assert (out / "reacher-easy" / "random.json").read_text() == before


def finished_argv(out):
    """The study command that made `finished_run`'s run (and reference_only's random.json)."""
    return ["--tasks", "reacher-easy", "--seeds", "1", "--env-steps", "960", "--random-episodes",
            "2", *ENV_SET, "--out", str(out)]


def finished_run(out, **record):
    """A finished run's study.json (as an earlier study wrote it) and eval.csv."""
    run = out / "reacher-easy" / "qt-tdm"
    (run / "run").mkdir(parents=True)
    (run / "run" / "eval.csv").write_text(
        "seed,iteration,env_step,return_mean,return_std,success_rate\n0,5,960,3.5,0.0,0.0\n")
    (run / "study.json").write_text(json.dumps({
        "task": "reacher-easy", "agent": "qt-tdm", "preset": "tiny", "seeds": 1, "env_steps": 960,
        "rc": 0, "wall_s": 60.0, "cpu_s": 120.0, **record}))
    return run


@pytest.mark.parametrize("change, field, stored, asked", [
    (["--seeds", "2"], "seeds", "1", "2"), (["--env-steps", "1920"], "env_steps", "960", "1920"),
    (["--preset", "paper"], "preset", "'tiny'", "'paper'"),
    (["--set", "planner.horizon=3"], "set", "['env.episode_env_steps=40']",
     "['env.episode_env_steps=40', 'planner.horizon=3']")])
def test_a_finished_run_is_reused_only_for_the_same_flags(
        reference_only, tmp_path, monkeypatch, capsys, change, field, stored, asked):
    out = tmp_path / "s"
    shutil.copytree(reference_only[0], out)
    finished_run(out, set=["env.episode_env_steps=40"])
    nothing_trains(monkeypatch)
    argv = finished_argv(out)
    assert study.main(argv) == 0  # the same request: reused, and said to be
    out_text = capsys.readouterr().out
    assert "| reacher-easy | qt-tdm | 960 | 3.5 |" in out_text
    assert "reacher-easy / qt-tdm: finished earlier, kept (rc 0, 1.0 min)\n" in out_text
    assert study.main(argv + change) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ")
    assert f"with {field} {stored}, but this study asks for {asked}" in err
    assert "use another --out" in err


def test_a_study_may_continue_with_other_metaworld_workers(tmp_path):
    """env.workers is this machine's cores, which `train --resume` may change: a study made
    with --set env.workers=2 was refused on a machine wanting 1 (random.json and study.json)."""
    ref = tmp_path / "random.json"
    stored = {"episodes": 16, "env": {"reward_scale": 0.5, "workers": 2}}
    study._check_same(ref, stored, {"episodes": 16, "env": {"reward_scale": 0.5}}, ref)
    run = {"preset": "tiny", "seeds": 2, "set": ["env.workers=2", "planner.horizon=3"]}
    study._check_same(ref, run, dict(run, set=["planner.horizon=3", "env.workers = 8"]), ref)
    with pytest.raises(ValueError, match="with env {'reward_scale': 0.5}, but this study asks "
                                         "for {'reward_scale': 1.0}"):
        study._check_same(ref, stored, {"episodes": 16, "env": {"reward_scale": 1.0}}, ref)


@pytest.mark.parametrize("flag", ["--tasks", "--agents"])
def test_an_empty_list_of_names_is_refused(flag, tmp_path, monkeypatch, capsys):
    """`--agents ''` trained nothing, yet computed random.json and exited 0."""
    nothing_trains(monkeypatch)
    assert study.main([flag, "", "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: invalid {flag} ''") and "accepted values are all, none" in err
    assert not (tmp_path / "s").exists()


def test_a_finished_run_of_an_older_study_without_its_set_entries_is_reused(
        reference_only, tmp_path, monkeypatch, capsys):
    out = tmp_path / "s"
    shutil.copytree(reference_only[0], out)
    finished_run(out)
    nothing_trains(monkeypatch)
    argv = finished_argv(out)
    assert study.main(argv) == 0
    assert "| reacher-easy | qt-tdm | 960 | 3.5 |" in capsys.readouterr().out


STUDY = [sys.executable, "-m", "experiments.study", "--tasks", "reacher-easy", "--agents", "qt-tdm",
         "--seeds", "1", "--env-steps", "1920", "--random-episodes", "2",
         *[a for s in SMALL for a in ("--set", s)]]


def _stopped_study(out, signum=signal.SIGINT):
    """(directory, exit status, stderr) of a study sent `signum` once its run has compiled and
    trains. 12 iterations of 160 env steps, checkpoints every 2."""
    log = out / "reacher-easy" / "qt-tdm" / "train.log"
    proc = subprocess.Popen(STUDY + ["--out", str(out)], cwd=ROOT, env=subprocess_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 900
    while not (log.is_file() and "compiled in" in log.read_text()):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.5)
    time.sleep(1.0)
    os.kill(proc.pid, signum)  # the study only: its run is in a session of its own
    _, err = proc.communicate(timeout=600)
    return out, proc.returncode, err


@pytest.fixture(scope="module")
def interrupted_study(tmp_path_factory):
    """A study sent SIGINT, as a terminal's Ctrl-C."""
    return _stopped_study(tmp_path_factory.mktemp("interrupted") / "s")


@pytest.mark.slow
def test_a_closed_terminal_stops_the_studys_run_with_its_checkpoint(tmp_path):
    """SIGHUP (the terminal closed) reaches the study alone; its run, in a session of its own,
    is stopped with SIGTERM after a checkpoint instead of going on unseen."""
    out, rc, err = _stopped_study(tmp_path / "s", signal.SIGHUP)
    assert rc == 128 + signal.SIGHUP, err
    run = out / "reacher-easy" / "qt-tdm"
    assert json.loads((run / "study.json").read_text())["rc"] == 128 + signal.SIGTERM
    assert "received SIGTERM: checkpointing" in (run / "train.log").read_text()
    steps = [int(p.name) for p in (run / "run" / "checkpoints").iterdir() if p.name.isdigit()]
    assert steps and max(steps) < 12


@pytest.mark.slow
def test_an_interrupted_study_lets_its_run_checkpoint_and_exits_with_130(interrupted_study):
    out, rc, err = interrupted_study
    assert rc == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("stopped by SIGINT")
    run = out / "reacher-easy" / "qt-tdm"
    assert json.loads((run / "study.json").read_text())["rc"] == 130
    steps = [int(p.name) for p in (run / "run" / "checkpoints").iterdir() if p.name.isdigit()]
    assert steps and max(steps) < 12  # stopped mid-run, after a checkpoint


@pytest.mark.slow
def test_an_interrupted_study_run_again_resumes_its_run(interrupted_study):
    out, _, _ = interrupted_study
    run = out / "reacher-easy" / "qt-tdm"
    res = subprocess.run(STUDY + ["--out", str(out)], cwd=ROOT, env=subprocess_env(),
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr
    assert "resuming from checkpoint" in (run / "train.log").read_text()
    assert json.loads((run / "study.json").read_text())["rc"] == 0
    # every evaluation once: the interrupted part kept, the rest trained after it
    evals = read_csv(run / "run" / "eval.csv")
    assert [int(r["env_step"]) for r in evals] == [480, 960, 1440, 1920]


def _hand_made_run(out, task, evals, returns, successes):
    """A finished run of `task` with final evaluations `evals` [(return, success)] per seed,
    beside a random.json of the given episodes."""
    (out / task).mkdir(parents=True)
    (out / task / "random.json").write_text(json.dumps({"returns": returns,
                                                        "successes": successes}))
    run = out / task / "qt-tdm"
    (run / "run").mkdir(parents=True)
    rows = "".join(f"{s},2,400,{r - 50},0.0,0.0\n{s},4,800,{r},0.0,{p}\n"
                   for s, (r, p) in enumerate(evals))
    (run / "run" / "eval.csv").write_text(
        "seed,iteration,env_step,return_mean,return_std,success_rate\n" + rows)
    (run / "study.json").write_text(json.dumps({"rc": 0, "wall_s": 90.0, "cpu_s": 60.0}))


def test_the_report_counts_the_seeds_above_random_mean_plus_two_std(tmp_path):
    # random returns 0 and 2: mean 1, std 1, so the bar is 3.0 (strictly above it beats)
    _hand_made_run(tmp_path, "reacher-easy", [(2.5, 0.0), (3.5, 0.0), (3.0, 0.0)], [0.0, 2.0],
                   [0.0, 0.0])
    # MetaWorld: random succeeds in 1 of 4 episodes (25%); a seed's success must exceed it
    _hand_made_run(tmp_path, "mw-hammer", [(10.0, 0.25), (20.0, 0.5)], [4.0, 6.0, 4.0, 6.0],
                   [0.0, 1.0, 0.0, 0.0])
    table = study.report(tmp_path)
    rows = [ln.split(" | ") for ln in table.splitlines()[2:] if ln.startswith("|")]
    assert "above the random return's mean + 2 std" in table.splitlines()[-1]
    assert [r[0] for r in rows] == ["| reacher-easy", "| mw-hammer"]
    reacher, hammer = rows
    assert reacher[2:8] == ["800", "2.5 / 3.5 / 3.0", "-", "1.0 +- 1.0", "-", "1/3 seeds"]
    assert hammer[2:8] == ["800", "10.0 / 20.0", "25% / 50%", "5.0 +- 1.0", "25%",
                           "2/2 seeds; success 1/2"]
    assert reacher[8] == "1.5 min (1 CPU-min) |"


def test_a_run_whose_eval_log_was_damaged_is_left_out_or_named(tmp_path, capsys):
    """A finished run's eval.csv emptied since is left out with a warning (the table showed it
    at 0 env steps); a torn last line is dropped (the report ended in a TypeError traceback)."""
    _hand_made_run(tmp_path, "reacher-easy", [(2.5, 0.0), (3.5, 0.0)], [0.0, 2.0], [0.0, 0.0])
    _hand_made_run(tmp_path, "cheetah-run", [(7.0, 0.0)], [0.0, 2.0], [0.0, 0.0])
    log = tmp_path / "reacher-easy" / "qt-tdm" / "run" / "eval.csv"
    log.write_text(log.read_text() + "1,6,1200,9")  # seed 1's next evaluation, cut short
    (tmp_path / "cheetah-run" / "qt-tdm" / "run" / "eval.csv").write_text("")
    rows = [ln.split(" | ") for ln in study.report(tmp_path).splitlines()[2:]
            if ln.startswith("|")]
    assert [r[:4] for r in rows] == [["| reacher-easy", "qt-tdm", "800", "2.5 / 3.5"]], rows
    err = capsys.readouterr().err
    assert "cheetah-run/qt-tdm/run/eval.csv holds no evaluation; the table leaves the run out" in err


def test_a_broken_random_json_gives_question_marks_and_one_warning(tmp_path, capsys):
    _hand_made_run(tmp_path, "reacher-easy", [(2.5, 0.0)], [0.0, 2.0], [0.0, 0.0])
    ref = tmp_path / "reacher-easy" / "random.json"
    ref.write_text('{"returns": [1.0, "x"], "successes": [0.0, 0.0]}')
    table = study.report(tmp_path)
    row = [ln.split(" | ") for ln in table.splitlines()[2:] if ln.startswith("| reacher")][0]
    assert row[2:8] == ["800", "2.5", "-", "?", "?", "?"]
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and f"{ref} is not a random reference" in err


def test_a_reference_of_another_task_or_env_gives_question_marks(tmp_path, capsys):
    """The report takes a random.json's figures only for its task and the env the run trained
    in (a copied file, or a run of `--set env.action_repeat=4`, would compare with the wrong
    random actions)."""
    from qttdm_jax.config import make_config

    _hand_made_run(tmp_path, "reacher-easy", [(2.5, 0.0)], [0.0, 2.0], [0.0, 0.0])
    ref = tmp_path / "reacher-easy" / "random.json"
    run = tmp_path / "reacher-easy" / "qt-tdm" / "run"
    (run / "config.json").write_text(json.dumps({"config": make_config("reacher-easy").to_dict()}))

    def row():
        table = study.report(tmp_path)
        return [ln.split(" | ") for ln in table.splitlines()[2:] if ln.startswith("| reacher")][0]

    for other, warned in (({"task": "walker-walk"}, "walker-walk's reference, not reacher-easy's"),
                          ({"task": "reacher-easy", "env": {"action_repeat": 4}},
                           "drawn with env {'action_repeat': 4}")):
        ref.write_text(json.dumps({"returns": [0.0, 2.0], "successes": [0.0, 0.0], **other}))
        assert row()[5:8] == ["?", "?", "?"]
        err = capsys.readouterr().err
        assert err.count("warning:") == 1 and warned in err, err
    # the same task and env (workers aside): the figures are used
    ref.write_text(json.dumps({"task": "reacher-easy", "returns": [0.0, 2.0],
                               "successes": [0.0, 0.0], "env": {"workers": 4}}))
    assert row()[5:8] == ["1.0 +- 1.0", "-", "0/1 seeds"]
    assert "warning" not in capsys.readouterr().err


def test_reading_a_random_reference_drops_workers_and_names_a_broken_file(tmp_path):
    path = tmp_path / "random.json"
    path.write_text(json.dumps({"task": "mw-hammer", "episodes": 2, "returns": [1, 3],
                                "successes": [0, 1], "env": {"workers": 8, "reward_scale": 0.5}}))
    ref = reference.read(path)
    assert ref["task"] == "mw-hammer" and ref["episodes"] == 2
    assert ref["env"] == {"reward_scale": 0.5}  # workers do not change the episodes
    assert ref["returns"].tolist() == [1.0, 3.0] and ref["successes"].tolist() == [0.0, 1.0]
    assert reference.summary(ref) == ("2.0 +- 1.0", "50%")
    for broken in ('{"returns": [1.0]}', '{"returns": [], "successes": []}',
                   '{"returns": [NaN], "successes": [0]}', "[1, 2]", "not json"):
        path.write_text(broken)
        with pytest.raises(ValueError, match=f"{path} is not a random reference"):
            reference.read(path)
    path.write_text('{"returns": [1.0, 2.0], "successes": [0.0], "episodes": 2}')
    with pytest.raises(ValueError, match="episodes 2 and returns, successes of 2 and 1 disagree"):
        reference.read(path)
    path.write_text('{"returns": [4.0]}')  # plot reads the metric's column alone
    assert reference.read(path, ("returns",))["returns"].tolist() == [4.0]
    assert reference.read(path, ("returns",))["episodes"] == 1


def test_a_dmc_report_needs_no_random_successes(tmp_path):
    _hand_made_run(tmp_path, "reacher-easy", [(2.5, 0.0)], [0.0, 2.0], [0.0, 0.0])
    (tmp_path / "reacher-easy" / "random.json").write_text('{"returns": [0.0, 2.0]}')
    row = [ln.split(" | ") for ln in study.report(tmp_path).splitlines() if ln.startswith("| r")]
    assert row[0][2:8] == ["800", "2.5", "-", "1.0 +- 1.0", "-", "0/1 seeds"]


def test_a_broken_random_json_is_an_error_line_before_anything_trains(tmp_path, monkeypatch,
                                                                     capsys):
    monkeypatch.setattr(study, "train_one", lambda *a, **k: pytest.fail("trained"))
    (tmp_path / "reacher-easy").mkdir()
    ref = tmp_path / "reacher-easy" / "random.json"
    ref.write_text("[1, 2]")
    assert study.main(["--tasks", "reacher-easy", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"{ref} is not a random reference" in err and "Traceback" not in err


def test_a_figure_of_the_finished_runs_is_drawn(tmp_path, capsys):
    """--figure plots the finished runs under OUT (a hand-made one here, with --tasks none):
    study calls plot with the task's default metric."""
    out = tmp_path / "s"
    _hand_made_run(out, "reacher-easy", [(2.5, 0.0)], [0.0, 2.0], [0.0, 0.0])
    (out / "reacher-easy" / "qt-tdm" / "run" / "config.json").write_text(json.dumps(
        {"config": {"task": "reacher-easy", "agent": {"kind": "qt-tdm"}}}))
    fig = tmp_path / "fig.png"
    assert study.main(["--tasks", "none", "--out", str(out), "--figure", str(fig)]) == 0
    assert f"figure: {fig}" in capsys.readouterr().out
    assert fig.read_bytes().startswith(b"\x89PNG")


def test_agents_none_reports_the_random_references(reference_only, tmp_path, capsys):
    """--agents none --report: the table file holds each task's reference (no run to tabulate)."""
    out, table = tmp_path / "s", tmp_path / "t.md"
    shutil.copytree(reference_only[0], out)
    assert study.main(reference_only[1] + ["--out", str(out), "--report", str(table)]) == 0
    returns = np.array(json.loads((out / "reacher-easy" / "random.json").read_text())["returns"])
    text = table.read_text()
    rows = [ln for ln in text.splitlines() if ln.startswith("| reacher-easy")]
    assert rows == [f"| reacher-easy | {returns.mean():.1f} +- {returns.std():.1f} | - | 2 |"]
    assert "| agent |" not in text  # no empty table of runs above it
    assert "| reacher-easy" not in capsys.readouterr().out  # it printed its line, not the table


def test_a_figure_of_no_run_and_a_train_run_as_out_are_refused_first(reference_only, tmp_path,
                                                                     capsys):
    """--agents none --figure on a folder with no finished run would write its table and then
    fail: refused before any work. A train's run directory as --out would get task folders
    written into it, which its train --force later deletes."""
    out, argv = tmp_path / "s", reference_only[1]
    shutil.copytree(reference_only[0], out)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    table, fig = tmp_path / "t.md", tmp_path / "f.png"
    code = study.main(argv + ["--out", str(out), "--report", str(table), "--figure", str(fig)])
    assert code == 2 and capsys.readouterr().err.strip() == (
        f"error: --figure {fig} draws finished runs, and with --agents none {out} holds none: "
        "leave --figure out (--report tabulates the random references alone)")
    assert not table.exists() and not fig.exists()
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    assert study.main(argv + ["--out", str(run)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: --out {run} is a run of experiments.train (it holds config.json): give a "
        "study's own directory")
    assert sorted(run.iterdir()) == [run / "config.json"]
