"""`python -m experiments.train` as a user runs it: files, resume, ablations, sharding, bad input."""

import json
import os
import signal
import subprocess
import sys
import time

import jax
import mujoco
import numpy as np
import pytest

from experiments import lock_out
from experiments import train as cli
from helpers import ROOT, SMALL, args_for, read_csv, subprocess_env

@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "full"
    assert cli.main(args_for(out, "--seeds", "2")) == 0
    return out


@pytest.fixture(scope="module")
def direct_1280(tmp_path_factory):
    """`full_run`'s command with the larger budget that the resume tests grow it to."""
    out = tmp_path_factory.mktemp("runs") / "direct"
    assert cli.main(args_for(out, "--seeds", "2", steps=1280)) == 0
    return out


def _assert_same_logs(a, b):
    assert read_csv(a / "metrics.csv") == read_csv(b / "metrics.csv")
    assert read_csv(a / "eval.csv") == read_csv(b / "eval.csv")


def test_run_directory_contents(full_run):
    config = json.loads((full_run / "config.json").read_text())
    assert config["config"]["task"] == "reacher-easy" and config["seeds"] == [0, 1]
    # what the numbers depend on beyond the config: the card's kind and the simulator's version
    assert config["devices"] == [f"{d} ({d.device_kind})" for d in jax.devices()[:1]]
    assert config["versions"]["mujoco"] == mujoco.__version__
    assert config["versions"]["jax"] == jax.__version__
    rows = read_csv(full_run / "metrics.csv")
    assert len(rows) == 2 * 6  # 2 seeds x 6 episodes
    assert {r["seed"] for r in rows} == {"0", "1"}
    assert [int(r["env_step"]) for r in rows if r["seed"] == "0"] == [160 * (i + 1) for i in range(6)]
    assert all(r["tdm_loss"] == "" for r in rows if r["iteration"] == "0")  # seed phase: no updates
    assert all(float(r["tdm_loss"]) > 0 for r in rows if r["iteration"] != "0")
    evals = read_csv(full_run / "eval.csv")
    assert sorted((r["seed"], r["env_step"]) for r in evals) == [
        ("0", "480"), ("0", "960"), ("1", "480"), ("1", "960")]
    assert any((full_run / "tb").rglob("events.out.tfevents.*"))
    assert (full_run / "checkpoints").is_dir()


def test_existing_run_is_never_overwritten(full_run, capsys):
    before = (full_run / "metrics.csv").read_text()
    assert cli.main(args_for(full_run)) == 2
    assert "--resume" in capsys.readouterr().err
    assert (full_run / "metrics.csv").read_text() == before


@pytest.mark.slow
def test_resume_of_finished_run_extends_it_exactly(full_run, direct_1280, tmp_path):
    """Resuming a finished run with a larger budget equals running the larger budget at once."""
    import shutil

    grown = tmp_path / "grown"
    shutil.copytree(full_run, grown)
    assert cli.main(["--out", str(grown), "--resume", "--env-steps", "1280", "--no-progress"]) == 0
    _assert_same_logs(grown, direct_1280)


@pytest.mark.slow
def test_extending_a_run_whose_budget_is_off_the_evaluation_grid_equals_the_larger_run(
        full_run, tmp_path, capsys):
    """640 env steps end with an evaluation (the final one) where a 960-step run has none: the
    extension to 960 drops it, so that its logs are `full_run`'s (plot pools the two). Asked as
    900, which rounds up to whole iterations: the note names the budget the run takes."""
    short = tmp_path / "short"
    assert cli.main(args_for(short, "--seeds", "2", steps=640)) == 0
    assert [r["env_step"] for r in read_csv(short / "eval.csv")] == ["480", "480", "640", "640"]
    capsys.readouterr()
    assert cli.main(["--out", str(short), "--resume", "--env-steps", "900", "--no-progress"]) == 0
    _assert_same_logs(short, full_run)
    err = capsys.readouterr().err  # what changes is said, not found missing later
    assert "note: the run's budget grows from 640 to 960 env steps" in err
    assert ("note: eval.csv's evaluation at 640 env steps (the old budget's last, not an "
            "evaluation point of the new one) is dropped") in err


@pytest.mark.slow
def test_a_grown_resume_killed_before_its_first_checkpoint_leaves_the_run_as_it_was(
        full_run, direct_1280, tmp_path, capsys):
    """`--resume --env-steps` killed during its compile changes nothing: config.json keeps the
    old budget (a resume writes it once compiled), so a plain `--resume` finds the run complete,
    and the budget may be given again, or not at all; given again, the run ends equal to the
    larger budget's run at once."""
    import shutil

    grown = tmp_path / "grown"
    shutil.copytree(full_run, grown)
    saved = sorted(p.name for p in (grown / "checkpoints").iterdir())
    before = (grown / "config.json").read_text()
    cmd = [sys.executable, "-m", "experiments.train", "--out", str(grown), "--resume",
           "--env-steps", "1280", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=subprocess_env(), stderr=subprocess.PIPE, text=True)
    for line in proc.stderr:  # the header: the compile starts after it
        if "starting at iteration" in line:
            break
    proc.kill()
    proc.communicate(timeout=60)
    assert (grown / "config.json").read_text() == before
    assert sorted(p.name for p in (grown / "checkpoints").iterdir()) == saved
    capsys.readouterr()
    assert cli.main(["--out", str(grown), "--resume", "--no-progress"]) == 0
    assert "run already complete" in capsys.readouterr().err
    _assert_same_logs(grown, full_run)
    assert cli.main(["--out", str(grown), "--resume", "--env-steps", "1280", "--no-progress"]) == 0
    _assert_same_logs(grown, direct_1280)


@pytest.mark.slow
def test_a_full_disk_while_logging_is_one_error_line_and_the_run_resumes(
        full_run, direct_1280, tmp_path, capsys, monkeypatch):
    """An OSError from a log write (a full disk, simulated at metrics.csv's second write of a
    grown resume) stops the run with one error line; what was saved stays intact, so
    `--resume` afterwards finishes it as if nothing had happened."""
    import errno
    import shutil

    from experiments import runlog

    grown = tmp_path / "grown"
    shutil.copytree(full_run, grown)
    append, calls = runlog.CsvLog.append, []

    def full_disk(self, rows):
        calls.append(self.path.name)
        if calls.count("metrics.csv") == 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(self.path))
        return append(self, rows)

    monkeypatch.setattr(runlog.CsvLog, "append", full_disk)
    code, err = run_cli_error(["--out", str(grown), "--resume", "--env-steps", "1280",
                               "--no-progress"], capsys)
    assert code == 2 and "No space left on device" in err and "--resume" in err
    assert "Traceback" not in err
    monkeypatch.setattr(runlog.CsvLog, "append", append)
    assert cli.main(["--out", str(grown), "--resume", "--no-progress"]) == 0
    _assert_same_logs(grown, direct_1280)


@pytest.mark.slow
def test_interrupt_and_resume_equals_uninterrupted(full_run, tmp_path):
    out = tmp_path / "interrupted"
    cmd = [sys.executable, "-m", "experiments.train"] + args_for(out, "--seeds", "2")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=subprocess_env(), stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 600
    while not any((out / "checkpoints").glob("2*")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode in (0, 128 + signal.SIGINT), err
    if proc.returncode != 0:
        assert "--resume" in err
        assert len(read_csv(out / "metrics.csv")) < 12
    assert cli.main(["--out", str(out), "--resume", "--no-progress"]) == 0
    assert read_csv(out / "metrics.csv") == read_csv(full_run / "metrics.csv")
    assert read_csv(out / "eval.csv") == read_csv(full_run / "eval.csv")


@pytest.mark.slow
def test_a_signal_during_the_last_chunk_finishes_the_run(tmp_path):
    """A Ctrl-C heard in the last chunk came too late to stop anything: the run exited 130 with
    "continue with --resume", which then said "run already complete"; a script took the run for
    a failed one. One chunk is the whole run here, so the signal lands in the last."""
    out = tmp_path / "last"
    sets = [s for s in SMALL if not s.startswith("train.eval_every=")] + ["train.eval_every=960"]
    cmd = [sys.executable, "-m", "experiments.train"] + args_for(out, "--chunk", "6", sets=sets)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=subprocess_env(), stderr=subprocess.PIPE, text=True)
    try:
        err = ""
        for line in proc.stderr:
            err += line
            if line.startswith("compiled in"):  # the one chunk (6 iterations) starts now
                proc.send_signal(signal.SIGINT)
                break
        err += proc.stderr.read()
        proc.wait(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "received SIGINT: checkpointing after this chunk" in err, err
    assert "the run ended with iteration 6, its last" in err and "done: 960 env steps" in err, err
    assert "--resume" not in err.split("received SIGINT")[1], err
    assert len(read_csv(out / "metrics.csv")) == 6 and len(read_csv(out / "eval.csv")) == 1
    assert (out / "checkpoints" / "6").is_dir()


@pytest.mark.slow
def test_ctrl_c_to_the_process_group_checkpoints_a_run_with_worker_processes(tmp_path):
    """A terminal's Ctrl-C reaches every process of the group, MetaWorld's workers too: they
    must keep serving until the chunk ends, so that the run checkpoints and can resume."""
    out = tmp_path / "mw-workers"
    cmd = [sys.executable, "-m", "experiments.train"] + args_for(
        out, "--seeds", "2", "--set", "env.workers=2", "--set", "train.checkpoint_every=1000",
        task="mw-reach-wall", steps=32000)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=subprocess_env(), stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    deadline = time.time() + 600
    while (not (out / "metrics.csv").is_file() or len(read_csv(out / "metrics.csv")) < 4) and (
            proc.poll() is None and time.time() < deadline):
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 128 + signal.SIGINT, err
    assert "checkpoint saved: continue with --resume" in err
    assert any((out / "checkpoints").iterdir())


def _on_two_devices(argv, until=None):
    """`train.main(argv)` in a process with 2 CPU devices: its stderr lines, up to the first
    holding `until` (the process is then killed), or all of them and the exit status."""
    code = ("import jax, sys; from experiments import train; assert jax.device_count() == 2; "
            f"sys.exit(train.main({argv!r}))")
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = subprocess_env(XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, text=True,
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
    try:
        lines = []
        for line in proc.stderr:
            lines.append(line)
            if until is not None and until in line:
                break
    finally:
        if until is not None:
            proc.kill()
        code = proc.wait(timeout=1200)
    return lines, code


def test_seeds_that_do_not_divide_the_devices_say_so(tmp_path):
    """3 seeds on 2 devices run on 1 (an even split): the run says so before compiling."""
    # up to the start line, printed before the compile
    lines, _ = _on_two_devices(args_for(tmp_path / "x", "--seeds", "3"), until="seed(s) on")
    assert "3 seed(s) on 1 device(s)" in lines[-1], lines
    assert any(ln.startswith("warning: 1 of 2 devices used") and "a multiple of 2" in ln
               for ln in lines), lines


@pytest.mark.slow
def test_metaworld_seeds_stay_on_one_device_and_train(tmp_path):
    """MetaWorld's ordered host calls cannot be split over devices (the SPMD partitioner refused
    them while compiling): its seeds run on one device, the run says why, and its rows are a
    one-device run's."""
    argv = args_for(tmp_path / "two", "--seeds", "2", task="mw-reach-wall", steps=480)
    lines, code = _on_two_devices(argv)
    assert code == 0, "".join(lines)
    assert any("2 seed(s) on 1 device(s)" in ln for ln in lines), lines
    assert any(ln.startswith("warning: 1 of 2 devices used: mw-reach-wall") and "host calls" in ln
               for ln in lines), lines
    assert len(json.loads((tmp_path / "two" / "config.json").read_text())["devices"]) == 1
    assert cli.main(args_for(tmp_path / "one", "--seeds", "2", task="mw-reach-wall",
                             steps=480)) == 0
    assert read_csv(tmp_path / "two" / "metrics.csv") == read_csv(tmp_path / "one" / "metrics.csv")
    assert read_csv(tmp_path / "two" / "eval.csv") == read_csv(tmp_path / "one" / "eval.csv")


@pytest.mark.slow
def test_sharded_over_two_devices_equals_unsharded(full_run, tmp_path):
    """4 seeds sharded over 2 devices (2 a device) against unsharded 2-seed runs of the same
    seeds: the same rows, exact while actions are random (the seed phase), the first updates'
    losses equal to rounding. Not bitwise beyond that: the SPMD-partitioned program is compiled
    apart from the one-device program and XLA may fuse it differently (a 1-ulp difference seen
    here), which later argmax flips can grow, as with any two differently compiled programs."""
    out = tmp_path / "sharded"
    code = ("import jax, sys; from experiments import train; assert jax.device_count() == 2; "
            f"sys.exit(train.main({args_for(out, '--seeds', '4')!r}))")
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = subprocess_env(XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=1200)
    assert res.returncode == 0, res.stderr
    assert "4 seed(s) on 2 device(s)" in res.stderr
    other = tmp_path / "seeds23"
    assert cli.main(args_for(other, "--seeds", "2", "--seed-offset", "2")) == 0
    key = lambda r: (int(r["seed"]), int(r["iteration"]))  # noqa: E731
    sharded = sorted(read_csv(out / "metrics.csv"), key=key)
    unsharded = sorted(read_csv(full_run / "metrics.csv") + read_csv(other / "metrics.csv"), key=key)
    assert [key(r) for r in sharded] == [key(r) for r in unsharded] == [
        (s, i) for s in range(4) for i in range(6)]
    for a, b in zip(sharded, unsharded):
        assert a["env_step"] == b["env_step"]
        if int(a["iteration"]) <= 1:  # random actions: the collected episodes are identical
            assert a["episode_return"] == b["episode_return"], (a, b)
        if int(a["iteration"]) == 1:  # the first updates (after the seed phase's episodes)
            for k in ("tdm_loss", "state_loss", "reward_loss", "qt_loss"):
                assert float(a[k]) == pytest.approx(float(b[k]), rel=1e-3), (k, a, b)


@pytest.mark.slow  # the sweep (-m sweep) runs every agent on every task
@pytest.mark.parametrize("agent", ["tdm", "qt"])
def test_ablations_run_end_to_end(agent, tmp_path):
    out = tmp_path / agent
    assert cli.main(args_for(out, agent=agent, steps=640)) == 0
    rows = read_csv(out / "metrics.csv")
    assert len(rows) == 4
    trained = [r for r in rows if r["iteration"] != "0"]
    if agent == "tdm":
        assert all(r["qt_loss"] == "" and float(r["tdm_loss"]) > 0 for r in trained)
    else:
        assert all(r["tdm_loss"] == "" and r["qt_loss"] != "" for r in trained)


def run_cli_error(argv, capsys):
    code = cli.main(argv)
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    "sets, words",
    [
        (["planner.hrizon=3"], ["planner.hrizon", "horizon"]),
        (["tdm.n_head=3"], ["tdm.n_head", "divisors"]),
        (["train.replay_sampling=best"], ["train.replay_sampling", "uniform"]),
        (["env.workers=2"], ["'workers'", "accepted keys are", "ls_iterations"]),  # DMC task
        (["env.simulator=gpu"], ["simulator='gpu'", "accepted values are mjx, mujoco"]),
        # values each field accepts alone, refused together or on this machine (they failed
        # inside the first trace, after config.json was written)
        (SMALL + ["planner.horizon=5"], ["planner.horizon=5", "tdm.context_steps=4"]),
        (SMALL + ["env.episode_env_steps=12"], ["tdm.context_steps=4", "[1, 3]"]),
        (["agent.attention=cudnn"], ["agent.attention='cudnn'", "einsum or xla", "GPU"]),
        (["train.updates_per_step=inf"], ["train.updates_per_step=inf", "finite numbers"]),
        # the presets of --task and --agent would not follow (the run trained reacher's presets
        # on another task, and could not be resumed by its own command)
        (["task=cheetah-run"], ["task", "--task", "cheetah-run"]),
        (["agent.kind=qt"], ["agent.kind", "--agent", "qt-tdm"]),
        # --env-steps was applied after the --set entries: a budget given both ways trained
        # the flag's silently
        (["train.env_steps=1500"], ["--env-steps and --set train.env_steps", "give it once"]),
    ],
)
def test_bad_overrides_fail_before_compiling(sets, words, tmp_path, capsys):
    code, err = run_cli_error(args_for(tmp_path / "x", sets=sets), capsys)
    assert code == 2 and all(w in err for w in words)
    assert not (tmp_path / "x").exists()


def test_an_empty_out_is_refused(capsys):
    """Path("") is the working directory: a run would have trained into it."""
    with pytest.raises(SystemExit) as e:
        cli.main(["--task", "reacher-easy", "--out", ""])
    assert e.value.code == 2 and "--out" in capsys.readouterr().err


def test_seeds_beyond_32_bits_are_refused(tmp_path, capsys):
    """A PRNGKey keeps a seed's low 32 bits: seed 2^32 would silently repeat seed 0."""
    code, err = run_cli_error(args_for(tmp_path / "x", "--seed-offset", str(2**32 - 1),
                                       seeds=2), capsys)
    assert code == 2 and "--seed-offset=4294967295" in err and "0 to 4294967295" in err
    assert not (tmp_path / "x").exists()


def test_bad_task_and_agent(tmp_path, capsys):
    for flag, value in (("--task", "walker-run"), ("--agent", "ppo")):
        argv = args_for(tmp_path / "x")
        argv[argv.index(flag) + 1] = value
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert value in err and ("walker-walk" in err or "qt-tdm" in err)
        # one line, as every other refusal: argparse's own printed its usage block first
        assert len(err.splitlines()) == 1 and err.startswith(f"error: argument {flag}: "), err


@pytest.mark.parametrize("module, argv", [
    ("train", ["--task", "walker-walk", "--seeds", "two", "--out", "x"]),
    ("train", ["--task", "walker-walk"]),  # no --out
    ("study", ["--seeds", "x", "--out", "x"]),
    ("plot", ["--out", "f.png"]),  # no run
    ("evaluate", ["--out", "x", "--episodes", "two"]),
    ("describe", ["--task", "walker-walk", "--bogus"]),
    ("bench_planning", ["--batch", "abc"]),
])
def test_every_clis_argparse_refusal_is_one_line(module, argv, capsys):
    import importlib

    with pytest.raises(SystemExit) as e:
        importlib.import_module(f"experiments.{module}").main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.splitlines()) == 1 and err.startswith("error: "), err
    assert f"python -m experiments.{module} --help" in err


def test_budget_below_seed_phase(tmp_path, capsys):
    code, err = run_cli_error(args_for(tmp_path / "x", steps=160), capsys)
    assert code == 2 and "train.env_steps" in err and "seed" in err


def test_unwritable_out(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    code, err = run_cli_error(args_for(blocker / "run"), capsys)
    assert code == 2 and "cannot write" in err


@pytest.mark.slow  # the README's set-up test, in the default run, also checkpoints a relative --out
def test_relative_out_checkpoints(tmp_path, monkeypatch):
    """orbax refuses relative paths: the run directory is made absolute where it enters."""
    monkeypatch.chdir(tmp_path)
    assert cli.main(args_for("runs/rel", steps=640, sets=SMALL + ["train.eval_every=640"])) == 0
    assert sorted(p.name for p in (tmp_path / "runs/rel/checkpoints").iterdir()
                  if p.name.isdigit()) == ["2", "4"]


def test_resume_accepts_the_same_command_line(full_run, capsys):
    argv = args_for(full_run, "--seeds", "2", "--resume")
    assert cli.main(argv) == 0
    assert "already complete" in capsys.readouterr().err


@pytest.mark.slow  # two MetaWorld compiles
def test_resume_may_set_metaworld_workers_for_this_machine(tmp_path):
    out = tmp_path / "mw"
    assert cli.main(args_for(out, task="mw-reach-wall", steps=640)) == 0
    # worker processes change no result (test_envs_metaworld), so a resume may choose them
    assert cli.main(args_for(out, "--resume", "--set", "env.workers=2", task="mw-reach-wall",
                             steps=960)) == 0
    rows = read_csv(out / "metrics.csv")
    assert sorted({int(r["iteration"]) for r in rows}) == list(range(6))
    assert json.loads((out / "config.json").read_text())["config"]["env"]["workers"] == 2


@pytest.mark.slow
def test_a_dead_worker_process_is_an_error_line_that_says_how_to_continue(tmp_path, capsys,
                                                                          monkeypatch):
    """A MetaWorld worker killed mid-run (the OOM killer, a stray kill) ended the run in about 60
    lines of JaxRuntimeError traceback, without a word on --resume."""
    import multiprocessing

    from experiments import runlog

    append, killed = runlog.CsvLog.append, []

    def kill_a_worker_after_the_first_rows(self, rows):
        append(self, rows)
        if not killed:
            killed.append(multiprocessing.active_children()[0])
            os.kill(killed[0].pid, signal.SIGKILL)
            killed[0].join(timeout=10)

    monkeypatch.setattr(runlog.CsvLog, "append", kill_a_worker_after_the_first_rows)
    out = tmp_path / "mw"
    code, err = run_cli_error(args_for(out, "--seeds", "2", "--set", "env.workers=2",
                                       task="mw-reach-wall", steps=640), capsys)
    assert killed and code == 2 and "Traceback" not in err
    (line,) = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert "mw-reach-wall: worker process" in line and "died" in line
    saved = (out / "checkpoints").is_dir() and any(
        p.name.isdigit() for p in (out / "checkpoints").iterdir())
    assert ("continue with --resume" if saved else "start the run again with --force") in line


@pytest.mark.parametrize("change, words", [
    (["--set", "planner.horizon=2"], ["planner.horizon", "3", "2"]),
    (["--preset", "paper", "--set", "planner.num_elites=4"], ["--preset=paper", "(tiny)"]),
    (["--set", "agent.obs_norm=false"], ["agent.obs_norm", "True", "False"]),
    (["--envs-per-seed", "2"], ["train.envs_per_seed", "1", "2"]),
    (["--seeds", "3"], ["--seeds=3", "(2)"]),
    (["--seed-offset", "1"], ["--seed-offset=1", "(0)"]),
    (["--task", "cheetah-run"], ["--task=cheetah-run", "reacher-easy"]),
    (["--env-steps", "640"], ["--env-steps=640", "960"]),
])
def test_resume_refuses_a_real_change(full_run, capsys, change, words):
    before = (full_run / "metrics.csv").read_text()
    code, err = run_cli_error(args_for(full_run, "--seeds", "2", "--resume") + change, capsys)
    assert code == 2 and err.startswith("error:") and "Traceback" not in err
    assert all(w in err for w in words), err
    assert (full_run / "metrics.csv").read_text() == before


def test_integer_flags_read_what_the_config_reads(tmp_path):
    base = ["--task", "reacher-easy", "--out", str(tmp_path / "r")]
    flag = cli.resolve(cli.parse_args(base + ["--env-steps", "1e5", "--seeds", "2E0"]))
    via_set = cli.resolve(cli.parse_args(base + ["--set", "train.env_steps=1e5", "--seeds", "2"]))
    assert flag.config.train.env_steps == via_set.config.train.env_steps == 100_000
    assert flag.seeds == via_set.seeds == [0, 1]
    with pytest.raises(SystemExit):
        cli.parse_args(base + ["--env-steps", "1.5e0"])


def test_clean_errors_touch_nothing(tmp_path, capsys):
    # a run that stopped before its first checkpoint
    started = tmp_path / "started"
    started.mkdir()
    (started / "config.json").write_text(json.dumps(
        {"config": cli.make_config("reacher-easy", preset="tiny").to_dict(), "seeds": [0]}))
    code, err = run_cli_error(["--out", str(started), "--resume"], capsys)
    assert code == 2 and "no checkpoint" in err and "Traceback" not in err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, err = run_cli_error(args_for(blocker), capsys)
    assert code == 2 and "is a file" in err and blocker.read_text() == "x"
    code, err = run_cli_error(args_for(tmp_path / "neg", "--seed-offset", "-3"), capsys)
    assert code == 2 and "--seed-offset" in err and not (tmp_path / "neg").exists()


def test_a_set_entry_the_agent_never_reads_is_noted(tmp_path, capsys):
    # --out names a file: the run stops after the notes, before anything trains
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, err = run_cli_error(args_for(blocker, "--set", "qt.lr=3e-4", agent="tdm"), capsys)
    assert code == 2 and "is a file" in err and "not a whole number" not in err
    assert "note: --set qt.lr has no effect: agent tdm has no Q-Transformer" in err
    assert "note: --set planner.num_qt_samples has no effect" in err
    assert "tdm.batch_size" not in err and "planner.num_samples " not in err


@pytest.mark.slow
def test_resume_falls_back_past_a_truncated_checkpoint(full_run, tmp_path):
    import shutil

    broken = tmp_path / "truncated"
    shutil.copytree(full_run, broken)
    newest = max(int(p.name) for p in (broken / "checkpoints").iterdir() if p.name.isdigit())
    data = max((f for f in (broken / "checkpoints" / str(newest)).rglob("*") if f.is_file()),
               key=lambda f: f.stat().st_size)
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 3])
    res = subprocess.run([sys.executable, "-m", "experiments.train", "--out", str(broken),
                          "--resume", "--no-progress"], cwd=ROOT, env=subprocess_env(),
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"skipped checkpoint {newest}" in res.stderr and "resuming from checkpoint 4" in res.stderr
    assert "Traceback" not in res.stderr and "Task exception" not in res.stderr, res.stderr[-3000:]
    assert read_csv(broken / "metrics.csv") == read_csv(full_run / "metrics.csv")


def tensorboard_scalars(run):
    """(seed dir, tag, step, value) of every scalar in the run's event files (a TFRecord
    reader)."""
    import struct

    from tensorboardX.proto import event_pb2

    points = []
    for f in sorted((run / "tb").rglob("events.out.tfevents.*")):
        data, pos = f.read_bytes(), 0
        while pos < len(data):
            (n,) = struct.unpack("<Q", data[pos:pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12:pos + 12 + n])
            pos += 12 + n + 4
            for v in event.summary.value:
                points.append((f.parent.name, v.tag, event.step, v.simple_value))
    return points


def tensorboard_points(run):
    """(seed dir, tag, step) of every scalar in the run's event files."""
    return [p[:3] for p in tensorboard_scalars(run)]


def test_tensorboard_writes_one_point_per_iteration_with_several_envs(tmp_path):
    """Two envs of one iteration are two metrics.csv rows at one env step: TensorBoard gets
    their mean return once (it plotted one env's of two clashing points) and the shared losses
    once."""
    from experiments.runlog import METRICS_COLUMNS, TensorBoard

    row = dict.fromkeys(METRICS_COLUMNS, float("nan"))
    rows = [dict(row, seed=0, iteration=1, env=e, env_step=320, episode_return=ret, success=0,
                 physics_errors=0, tdm_loss=2.5) for e, ret in ((0, 38.0), (1, 0.0))]
    tb = TensorBoard(tmp_path, [0])
    tb.write(rows, [])
    tb.close()
    got = {(tag, step): v for _, tag, step, v in tensorboard_scalars(tmp_path)}
    assert len(tensorboard_points(tmp_path)) == len(got)  # no (tag, step) twice
    assert got[("train/episode_return", 320)] == 19.0
    assert got[("train/tdm_loss", 320)] == 2.5
    assert ("train/qt_loss", 320) not in got  # NaN: no update of that model


@pytest.mark.slow
def test_tensorboard_holds_each_point_once_after_resume(full_run, tmp_path):
    """A run killed after logging an iteration but before its checkpoint re-runs that iteration
    on resume; its TensorBoard points must not be doubled."""
    import shutil

    run = tmp_path / "killed"
    shutil.copytree(full_run, run)
    shutil.rmtree(run / "checkpoints" / "6")  # as if SIGKILLed between the logs and the save
    assert cli.main(["--out", str(run), "--resume", "--no-progress"]) == 0
    points = tensorboard_points(run)
    assert len(points) == len(set(points)) and points
    assert sorted(points) == sorted(tensorboard_points(full_run))
    assert read_csv(run / "metrics.csv") == read_csv(full_run / "metrics.csv")


@pytest.mark.slow
def test_a_resume_without_tensorboard_cuts_its_events_back_with_the_csvs(full_run, tmp_path,
                                                                         capsys):
    """--no-tensorboard on the resume of a killed run: tb/ kept the killed process's points past
    the checkpoint, which the CSVs drop and retrain."""
    import shutil

    run = tmp_path / "killed"
    shutil.copytree(full_run, run)
    shutil.rmtree(run / "checkpoints" / "6")  # as if SIGKILLed between the logs and the save
    resumed_at = max(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    assert cli.main(["--out", str(run), "--resume", "--no-progress", "--no-tensorboard"]) == 0
    assert f"is cut back to iteration {resumed_at}" in capsys.readouterr().err
    kept = [p for p in tensorboard_points(full_run) if p[2] <= 160 * resumed_at]
    assert sorted(tensorboard_points(run)) == sorted(kept) and len(kept) < len(
        tensorboard_points(full_run))


def test_resume_without_run_and_corrupt_checkpoint(full_run, tmp_path, capsys):
    code, err = run_cli_error(["--out", str(tmp_path / "none"), "--resume"], capsys)
    assert code == 2 and "nothing to resume" in err
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(full_run, broken)
    for f in (broken / "checkpoints").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "metadata" not in f.name:
            f.write_bytes(b"garbage")
    code, err = run_cli_error(["--out", str(broken), "--resume", "--env-steps", "1280",
                               "--no-progress"], capsys)
    assert code == 2 and "checkpoint" in err.lower()


def test_force_deletes_only_a_run(tmp_path, capsys):
    """--out given a folder of other files: refused with or without --force, nothing deleted.
    A run reached through a symbolic link (runs kept on another disk): --force empties the
    target and keeps the link."""
    notes = tmp_path / "thesis" / "notes.txt"
    notes.parent.mkdir()
    notes.write_text("keep me")
    for extra in ([], ["--force"]):
        code, err = run_cli_error(args_for(tmp_path, *extra), capsys)
        assert code == 2 and "holds no run (no config.json)" in err and notes.is_file()
    target, link = tmp_path / "disk" / "run", tmp_path / "run-link"
    (target / "checkpoints").mkdir(parents=True)
    (target / "config.json").write_text("{}")
    link.symlink_to(target)
    args = cli.parse_args(args_for(link, "--force"))
    assert cli.prepare_out(args) == link
    assert link.is_symlink() and target.is_dir() and not any(target.iterdir())


def test_a_run_without_a_checkpoint_is_told_to_use_force_not_resume(full_run, tmp_path, capsys):
    """A run stopped before its first checkpoint: "use --resume" sent the user to a second
    refusal (nothing to resume) before --force. One stopped before it logged an iteration (in
    its compile: a typo seen, a scheduler's SIGTERM) holds nothing to lose: the same command
    starts it again in its place, without --force."""
    stopped = tmp_path / "stopped"
    stopped.mkdir()
    (stopped / "config.json").write_text("{}")
    (stopped / "metrics.csv").write_text((full_run / "metrics.csv").read_text().split("\n")[0]
                                         + "\n")  # the header alone
    assert cli.prepare_out(cli.parse_args(args_for(stopped))) == stopped
    assert not any(stopped.iterdir())
    assert capsys.readouterr().err.strip() == (
        f"note: {stopped} holds a run stopped before it logged an iteration (no checkpoint, no "
        "metrics): starting afresh in its place")
    # a finished run whose checkpoints were moved away: its logs are what --force would lose
    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "config.json").write_text("{}")
    (moved / "metrics.csv").write_text((full_run / "metrics.csv").read_text())
    for out, words in ((moved, "metrics.csv logs iterations .*moved or deleted.*--force would "
                               "delete those logs"),
                       (full_run, "use --resume to continue it or --force")):
        with pytest.raises(ValueError, match=words):
            cli.prepare_out(cli.parse_args(args_for(out)))
    assert (moved / "metrics.csv").is_file()
    # --resume on one that logged nothing sends the user to its first command
    import shutil

    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(full_run / "config.json", bare / "config.json")
    code, err = run_cli_error(["--out", str(bare), "--resume"], capsys)
    assert code == 2 and err.strip().endswith(
        "(the run stopped before it logged an iteration: its first command, without --resume, "
        "starts it again)")


def test_out_alone_on_a_run_is_sent_to_resume_not_asked_for_a_task(full_run, tmp_path, capsys):
    """`train --out DIR` on an existing run: the README's resume needs no --task, so the
    refusal names --resume first; without a run there, --task's values are listed."""
    before = (full_run / "config.json").read_text()
    code, err = run_cli_error(["--out", str(full_run)], capsys)
    assert code == 2 and err.strip() == (
        f"error: --task is required for a new run, and {full_run} already holds one: add "
        "--resume to continue it (its task and settings come from its config.json)")
    assert (full_run / "config.json").read_text() == before
    code, err = run_cli_error(["--out", str(tmp_path / "new")], capsys)
    assert code == 2 and "--task is required: accepted values are walker-walk" in err


def test_resume_refuses_a_budget_given_as_set(full_run, capsys):
    before = (full_run / "config.json").read_text()
    code, err = run_cli_error(["--out", str(full_run), "--resume", "--set",
                               "train.env_steps=1280"], capsys)
    assert code == 2 and "--env-steps" in err and "960" in err
    assert (full_run / "config.json").read_text() == before
    # the saved budget, restated, changes nothing and is accepted as before
    assert cli.resolve(cli.parse_args(["--out", str(full_run), "--resume", "--set",
                                       "train.env_steps=960"])).config.train.env_steps == 960


@pytest.mark.slow
def test_a_diverged_run_stops_with_a_clean_error(tmp_path, capsys):
    """Learning rates of 1e30 make every update non-finite: the run stops at
    train.max_skipped_updates with one error line, not a traceback."""
    code, err = run_cli_error(args_for(tmp_path / "diverged", "--set", "tdm.lr=1e30", "--set",
                                       "qt.lr=1e30", "--set", "train.max_skipped_updates=3"),
                              capsys)
    assert code == 2 and "Traceback" not in err
    assert "error: stopped: seed 0 had" in err and "no checkpoint was saved" in err


def test_list_tasks_prints_the_task_table(capsys):
    assert cli.main(["--list-tasks"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    rows = {ln.split()[0]: [int(x) for x in ln.split()[1:]] for ln in lines[1:]}
    assert list(rows) == list(cli.TASKS)
    # paper Table 1: sizes, action repeat and decisions per episode
    assert rows["walker-walk"] == [24, 6, 2, 500] and rows["cheetah-run"] == [17, 6, 4, 250]
    assert rows["reacher-easy"] == [6, 2, 4, 250] and rows["mw-hammer"] == [39, 4, 2, 100]


def test_a_budget_rounded_up_to_whole_episodes_is_noted(tmp_path, capsys):
    blocker = tmp_path / "file"  # stops the run after the note, before anything trains
    blocker.write_text("x")
    code, err = run_cli_error(args_for(blocker, steps=1000), capsys)  # 160-step episodes
    assert code == 2 and "is a file" in err
    assert "train.env_steps=1000 is not a whole number" in err and "takes 1120 env steps" in err


def test_the_simulator_hint_is_given_only_where_mujoco_c_is_measured_faster():
    """On a GPU, walker and cheetah on MJX with fewer than 256 lanes (seeds x envs) are told of
    MuJoCo C; not on a CPU, not on MuJoCo C already, not reacher or MetaWorld, not 256 lanes."""
    from qttdm_jax.config import make_config

    walker = make_config("walker-walk", "qt-tdm", "paper")
    hint = cli.simulator_hint(walker, 3, "gpu")
    assert hint and "3 lane(s)" in hint and "--set env.simulator=mujoco" in hint
    assert cli.simulator_hint(make_config("cheetah-run", "qt", "tiny"), 255, "gpu")
    assert cli.simulator_hint(walker, 256, "gpu") is None
    assert cli.simulator_hint(walker, 3, "cpu") is None
    c = make_config("walker-walk", "qt-tdm", "paper", ["env.simulator=mujoco"])
    assert cli.simulator_hint(c, 3, "gpu") is None
    assert cli.simulator_hint(make_config("walker-walk", "qt-tdm", "paper",
                                          ["train.envs_per_seed=64"]), 4, "gpu") is None
    for task in ("reacher-easy", "mw-hammer"):
        assert cli.simulator_hint(make_config(task, "qt-tdm", "paper"), 1, "gpu") is None


def test_a_chunk_past_the_longest_call_and_idle_workers_are_noted():
    """Evaluations after iterations 3, 7 and 9 (10K env steps of 1000-step iterations, one every
    4000) end the device calls: 4 iterations at most, so --chunk 5 acts as 4. 2 seeds of the tiny
    preset have at most 2 x 2 lanes (its 2 evaluation episodes a seed): env.workers=4 is fine,
    9 leaves 5 idle."""
    from qttdm_jax.config import make_config
    from qttdm_jax.train import make_schedule

    walker = make_config("walker-walk", "qt-tdm", "tiny",
                         ["train.env_steps=10000", "train.eval_every=4000"])
    evals = make_schedule(walker).eval_iterations
    assert evals == (3, 7, 9)
    assert cli.shape_notes(walker, 1, 4, evals) == []
    (note,) = cli.shape_notes(walker, 1, 5, evals)
    assert "--chunk 5 acts as 4" in note and "at most 4 iteration(s) apart" in note
    mw = make_config("mw-hammer", "qt-tdm", "tiny", ["env.workers=4"])
    assert cli.shape_notes(mw, 2, 1, (9,)) == []
    idle = make_config("mw-hammer", "qt-tdm", "tiny", ["env.workers=9"])
    (note,) = cli.shape_notes(idle, 2, 1, (9,))
    assert "the 4 lane(s)" in note and "5 of them stay idle" in note


def test_the_paper_preset_on_a_cpu_is_told_of_tiny(tmp_path):
    """The README's commands run the default `paper` preset; on a CPU a user's walker run of it
    was killed for lack of memory after a 6-minute compile, with nothing said beforehand. The
    note comes before the compile; --preset tiny and a GPU are not told."""
    cmd = [sys.executable, "-m", "experiments.train", "--task", "reacher-easy", "--out",
           str(tmp_path / "paper"), "--no-progress", "--no-compile-cache"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=subprocess_env(), stderr=subprocess.PIPE, text=True)
    try:
        err = ""
        for line in proc.stderr:
            err += line
            if "seed(s) on" in line:  # the start line: the notes are above it
                break
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    finally:
        proc.kill()
    assert "note: the paper preset (the default) is sized for a GPU" in err, err
    assert "--preset tiny is the size for a CPU" in err
    assert cli.size_hint("tiny", "cpu") is None and cli.size_hint("paper", "gpu") is None


def _files(run):
    return {p.relative_to(run): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("name", ["metrics.csv", "eval.csv"])
def test_resume_refuses_logs_with_other_columns_and_changes_nothing(full_run, tmp_path, capsys,
                                                                    name):
    import shutil

    run = tmp_path / "old"
    shutil.copytree(full_run, run)
    lines = (run / name).read_text().split("\n")
    lines[0] = ",".join(lines[0].split(",")[:-1])  # a version that wrote one column fewer
    (run / name).write_text("\n".join(lines))
    before = _files(run)
    code, err = run_cli_error(["--out", str(run), "--resume", "--env-steps", "1280"], capsys)
    assert code == 2 and "Traceback" not in err
    assert f"cannot resume: {run / name} has columns" in err and "this version" in err
    assert _files(run) == before


@pytest.mark.parametrize("edit, words", [
    (lambda c: c["config"]["qt"].update(lr=0.5), "qt.lr is 0.5 in"),
    (lambda c: c.update(seeds=[0, 5]), "lists seeds [0, 5], checkpoint 6 holds seeds [0, 1]"),
    (lambda c: c["config"]["train"].update(env_steps=640), "past the 4 iterations"),
])
def test_resume_refuses_a_config_json_that_its_checkpoint_contradicts(full_run, tmp_path,
                                                                      capsys, edit, words):
    import shutil

    run = tmp_path / "edited"
    shutil.copytree(full_run, run)
    config = json.loads((run / "config.json").read_text())
    edit(config)
    (run / "config.json").write_text(json.dumps(config))
    before = _files(run)
    code, err = run_cli_error(["--out", str(run), "--resume"], capsys)
    assert code == 2 and "Traceback" not in err and words in err, err
    assert f"restore {run / 'config.json'} as the run saved it" in err
    assert _files(run) == before


def test_a_run_directory_in_use_is_refused_and_left_alone(full_run, tmp_path, capsys):
    """Another process holding the run (as a running train does) keeps a second one out, with
    --resume or --force alike; once it lets go, the directory is free."""
    import shutil

    run = tmp_path / "busy"
    shutil.copytree(full_run, run)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDONLY); "
         "fcntl.flock(fd, fcntl.LOCK_EX); print('held', flush=True); sys.stdin.read()", str(run)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = _files(run)
        # a resume whose flags differ is told the run is in use, not how its flags differ
        for extra in (["--resume", "--env-steps", "1280"], ["--force"],
                      ["--resume", "--seeds", "3"]):
            argv = ["--out", str(run), *extra] if extra[0] == "--resume" else args_for(run, *extra)
            code, err = run_cli_error(argv, capsys)
            assert code == 2 and "is in use" in err, err
            assert _files(run) == before
    finally:
        holder.communicate("", timeout=30)
    os.close(lock_out(run))  # free again


def test_ctrl_c_outside_a_run_ends_a_command_with_one_line(capsys):
    from experiments import run_main

    def interrupted():
        raise KeyboardInterrupt

    with pytest.raises(SystemExit) as e:
        run_main(interrupted)
    assert e.value.code == 130 and capsys.readouterr().err == "interrupted\n"


@pytest.mark.slow
def test_a_resume_names_log_rows_lost_outside_a_run(full_run, tmp_path, capsys):
    """A row the checkpoint covers, cut from metrics.csv by hand (an interrupted copy), cannot
    come back: the resume says how many are missing instead of dropping them without a word."""
    import shutil

    run = tmp_path / "cut"
    shutil.copytree(full_run, run)
    lines = (run / "metrics.csv").read_text().split("\n")  # header, 2 seeds x 6 iterations, ""
    assert len(lines) == 14
    (run / "metrics.csv").write_text("\n".join(lines[:5] + lines[7:]))
    assert cli.main(["--out", str(run), "--resume", "--env-steps", "1280", "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert f"warning: {run / 'metrics.csv'} lacks 2 of the 12 rows" in err
    assert "eval.csv lacks" not in err
    assert len(read_csv(run / "metrics.csv")) == 10 + 2 * 2


def test_a_run_without_its_checkpoints_folder_is_not_called_unstarted(full_run, tmp_path, capsys):
    import shutil

    run = tmp_path / "moved"
    shutil.copytree(full_run, run)
    shutil.rmtree(run / "checkpoints")
    code, err = run_cli_error(["--out", str(run), "--resume"], capsys)
    assert code == 2 and "although metrics.csv logs iterations" in err
    assert "stopped before it logged" not in err


def test_a_checkpoint_restores_for_an_evaluation_of_other_episodes(full_run):
    """evaluate builds its trainer with its own --episodes: the checkpoint is checked against
    config.json (the run as saved), not against that trainer."""
    import envs
    from experiments.runner import restore_run
    from qttdm_jax.config import override
    from qttdm_jax.train import make_train

    from experiments.runlog import read_run_config

    _, config, seeds = read_run_config(full_run)
    env = envs.make(config.task, **config.env.overrides())
    saved = make_train(config, env)
    other = make_train(override(config, ("train.eval_episodes", config.train.eval_episodes + 1)),
                       env)
    state, iteration = restore_run(other, saved, seeds, full_run / "checkpoints",
                                   say=lambda m: None)
    assert iteration == 6
    _assert_holds_the_logged_episodes(state, full_run, seeds)


def _assert_holds_the_logged_episodes(state, run, seeds):
    """A restored state is the run's, not a fresh one: its buffer holds each seed's episodes
    (slot i: iteration i), whose rewards sum to the returns metrics.csv logged as they trained."""
    rewards = np.asarray(state.buffer.reward)  # [seeds, capacity, T]
    rows = read_csv(run / "metrics.csv")
    assert len(rows) == len(seeds) * 6
    for r in rows:
        lane, i = seeds.index(int(r["seed"])), int(r["iteration"])
        assert rewards[lane, i].sum() == pytest.approx(float(r["episode_return"]), rel=1e-5,
                                                       abs=1e-4), r
    assert rewards.sum() > 0  # the comparison compares something


_STOP_SCRIPT = """
import os, signal, sys, threading
import jax, jax.numpy as jnp
from experiments.runner import _Stop
f = jax.jit(lambda x, n: jax.lax.fori_loop(0, n, lambda i, y: y * 1.0000001 + 1e-9, x))
f(jnp.float32(0), 1).block_until_ready()  # compiled: the next call is one long native call
with _Stop(lambda m: print(m.strip(), file=sys.stderr, flush=True)) as stop:
    stop.compiling = sys.argv[1] == "compile"  # else as the run loop says once its chunks start
    stop.logged = sys.argv[1] == "chunk"  # as after a first chunk's rows, before a checkpoint
    for t in map(float, sys.argv[2:]):
        threading.Timer(t, os.kill, (os.getpid(), signal.SIGINT)).start()
    f(jnp.float32(0), 2_000_000_000).block_until_ready()  # seconds, in XLA alone
    print("the long call ended", file=sys.stderr)
"""


def test_signals_are_heard_during_a_chunk_and_a_second_one_stops_at_once():
    """Python runs signal handlers only between bytecodes: during a compiled chunk (minutes at
    the paper's sizes) the first SIGINT went unanswered until the chunk returned, and a second
    one was folded into it, so "send again to stop at once" did nothing."""
    res = subprocess.run([sys.executable, "-c", _STOP_SCRIPT, "chunk", "0.3", "1.6"], cwd=ROOT,
                         env=subprocess_env(), capture_output=True, text=True, timeout=300)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 128 + signal.SIGINT, res.stderr
    assert "the long call ended" not in res.stderr
    assert lines[-2].startswith("received SIGINT: checkpointing after this chunk")
    assert "losing the iterations since the last checkpoint" in lines[-2]
    assert lines[-1].startswith("received SIGINT, a second signal: stopping without a checkpoint")
    assert lines[-1].endswith("none was saved yet: start the run again with --force (it "
                              "deletes the iterations logged)")


def test_a_signal_during_the_compile_stops_at_once():
    """A compile takes minutes at the paper's sizes, with nothing to checkpoint at its end: a
    SIGTERM from a scheduler waited for it all (544 s seen), then stopped."""
    res = subprocess.run([sys.executable, "-c", _STOP_SCRIPT, "compile", "0.3"], cwd=ROOT,
                         env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 128 + signal.SIGINT, res.stderr
    assert "the long call ended" not in res.stderr
    assert res.stderr.strip().splitlines()[-1] == (
        "received SIGINT during the compile: stopping now, nothing new to checkpoint; none was "
        "saved yet: the same command starts it again")


def test_sigterm_while_a_train_compiles_stops_it_at_once(tmp_path):
    """The command as a scheduler stops it: SIGTERM a few seconds after the start line, while
    its program compiles (a minute here), ends it within seconds, with nothing checkpointed and
    the next step named; the run loop (`stop.compiling`) is what tells the compile apart."""
    out = tmp_path / "compiling"
    cmd = [sys.executable, "-m", "experiments.train"] + args_for(out, "--no-compile-cache")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=subprocess_env(), stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:
            if "seed(s) on" in line:  # the line before the signal handlers and the compile
                break
        time.sleep(3.0)
        assert proc.poll() is None, "the run ended before its compile was signalled"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        err = proc.stderr.read()
        proc.wait(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert time.monotonic() - t0 < 20, "it waited for the compile"
    assert "received SIGTERM during the compile: stopping now" in err, err
    assert "none was saved yet: the same command starts it again" in err
    assert "compiled in" not in err
    assert not any((out / "checkpoints").glob("*")) and (out / "config.json").is_file()
    # ... and it does, without --force: the run left nothing but its config.json
    assert cli.prepare_out(cli.parse_args(args_for(out))) == out and not any(out.iterdir())


def test_one_signal_delivered_twice_at_once_is_one_request():
    """timeout(1) signals its child, then its whole process group: the run heard a "second
    signal" and exited without the checkpoint that the first asked for."""
    res = subprocess.run([sys.executable, "-c", _STOP_SCRIPT, "chunk", "0.3", "0.35"], cwd=ROOT,
                         env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stderr.count("received SIGINT") == 1 and "the long call ended" in res.stderr


def _as_run_format_1(run):
    """Rewrite `run`'s checkpoints as run format 1 (before 2026-12-18) saved them: the learner
    of every agent held both models and their Adam states."""
    import dataclasses

    import envs
    import jax
    from experiments.runlog import read_run_config
    from qttdm_jax import checkpoint
    from qttdm_jax.train import make_train, seed_keys
    from qttdm_jax.update import make_learner
    from qttdm_jax.models import make_specs

    _, config, seeds = read_run_config(run)
    env = envs.make(config.task, **config.env.overrides())
    trainer = make_train(config, env)
    ckpts = run / "checkpoints"
    template = jax.eval_shape(jax.vmap(trainer.init), seed_keys(seeds))
    both = dataclasses.replace(config, agent=dataclasses.replace(config.agent, kind="qt-tdm"))
    fns = make_learner(both, *make_specs(both, env.observation_size, env.action_size), 10)
    full = jax.vmap(fns.init)(seed_keys(seeds))
    saved = {s: checkpoint.restore(ckpts, template, s) for s in checkpoint.all_steps(ckpts)}
    for step, (states, meta) in sorted(saved.items()):  # a save deletes the later steps
        learner = states.learner.replace(
            params={**full.params, **states.learner.params},
            opt_state={**full.opt_state, **states.learner.opt_state},
            target_qt=states.learner.target_qt if config.agent.uses_qt else full.target_qt)
        checkpoint.save(ckpts, step, states.replace(learner=learner), dict(meta, format=1))
    assert checkpoint.all_steps(ckpts) == sorted(saved)
    return trainer, seeds, max(saved)


def test_a_run_format_1_checkpoint_of_an_ablation_is_refused_naming_the_way_on(tmp_path, capsys):
    """Once, before any older checkpoint is tried (the format is the run's), and by evaluate
    without calling the checkpoints damaged."""
    from experiments import evaluate

    run = tmp_path / "qt"
    assert cli.main(args_for(run, agent="qt", steps=480)) == 0
    _as_run_format_1(run)
    before = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert len(before) == 2
    code, err = run_cli_error(["--out", str(run), "--resume", "--env-steps", "640"], capsys)
    assert code == 2
    assert "run format 1" in err and "'qt' agent" in err and "--force" in err, err
    assert err.count("run format 1") == 1 and "restores:" not in err, err
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == before
    assert evaluate.main(["--out", str(run), "--episodes", "1"]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert "run format 1" in err and "intact" not in err, err


def test_a_run_format_1_checkpoint_of_qt_tdm_restores(full_run, tmp_path):
    """qt-tdm's state is the same in both formats."""
    import shutil

    from experiments.runner import restore_run

    run = tmp_path / "copy"
    shutil.copytree(full_run, run)
    trainer, seeds, step = _as_run_format_1(run)
    state, iteration = restore_run(trainer, trainer, seeds, run / "checkpoints",
                                   say=lambda m: None)
    assert iteration == step == 6
    _assert_holds_the_logged_episodes(state, run, seeds)


def test_a_restored_run_lowers_to_the_fresh_runs_program(full_run):
    """The compilation cache keys on the lowered program, so a run's first --resume reuses the
    programs its fresh start compiled (on one device a placed array changes the text)."""
    import envs
    import jax
    import jax.numpy as jnp
    from experiments.runlog import read_run_config
    from experiments.runner import restore_run
    from qttdm_jax.train import make_train, seed_keys

    _, config, seeds = read_run_config(full_run)
    trainer = make_train(config, envs.make(config.task, **config.env.overrides()))
    restored, it = restore_run(trainer, trainer, seeds, full_run / "checkpoints", say=lambda m: 0)
    fresh = jax.jit(jax.vmap(trainer.init))(seed_keys(seeds))
    run = jax.jit(jax.vmap(trainer.run, in_axes=(0, None, None)), static_argnums=2)
    assert jax.device_count() == 1
    assert run.lower(restored, jnp.int32(it - 1), 1).as_text() == run.lower(
        fresh, jnp.int32(0), 1).as_text()


@pytest.mark.parametrize("metaworld", [False, True])
@pytest.mark.parametrize("bar", [False, True])
def test_the_log_line_of_an_evaluation_gives_metaworlds_success_rate(metaworld, bar, capsys):
    """MetaWorld's metric is the success rate: its evaluation lines give it per seed beside the
    return; DMC's give the return alone. Under a bar the evaluation is a line of its own (the
    bar's suffix is overwritten), at the bar's new count, and the done line repeats it."""
    from types import SimpleNamespace

    from experiments.runner import _Progress

    lines = []
    progress = _Progress(SimpleNamespace(iterations=10, env_steps_per_iteration=200,
                                         env_steps=2000), 0, bar,
                         lines.append, metaworld)
    metrics = {"episode_return": np.array([[1.0, 3.0], [2.0, 5.0]])}
    evals = [{"seed": 3, "return_mean": 12.5, "success_rate": 0.5},
             {"seed": 4, "return_mean": 40.0, "success_rate": 1 / 3}]
    progress.update(2, 2, metrics, evals, 2.5)
    progress.close()
    success = ", success 50% 33%" if metaworld else ""
    evaluation = f"evaluation at 400 env steps (seeds 3..4, 2.5 s): return 12.5 40.0{success}"
    if bar:
        assert lines == [evaluation]
        drawn = capsys.readouterr().err.strip().split("\r")[-1]
        assert " 400/2.00k " in drawn and "training return 4.0, " in drawn, drawn
        assert "eval" not in drawn and "step/s" not in drawn, drawn  # tqdm's own rate is off
    else:  # the same evaluation line, after the iteration's
        iteration, line = lines
        assert iteration.startswith("iteration 2/10: 400 env steps, ")
        assert iteration.endswith(", training return 4.0"), iteration
        assert line == evaluation
    assert progress.final == f"; last evaluation (seeds 3..4): return 12.5 40.0{success}"


def test_help_gives_the_presets_budgets(capsys):
    """The paper's budgets (500K env steps on DMC, 1M on MetaWorld) and tiny's 20K."""
    with pytest.raises(SystemExit):
        cli.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: the preset's: paper DMC 500K and MetaWorld 1M, tiny 20K)" in text


@pytest.mark.parametrize("bar", [False, True])
def test_a_log_lines_rate_counts_the_training_steps_since_the_last_line(bar, monkeypatch):
    """Iterations of 1000 env steps: the first in 1 s (a seed phase), the next two in 100 s
    each, of which the second spent 60 s evaluating. Each line gives 1000 env steps/s, then 10,
    then 25 (1000 in 40 s of training), not the whole run's 14.9 or the 10 that counting the
    evaluation would give; under a bar, the suffix gives the same rates."""
    from types import SimpleNamespace

    from experiments import runner

    clock = iter([0.0, 1.0, 101.0, 201.0])
    monkeypatch.setattr(runner.time, "perf_counter", lambda: next(clock))
    lines = []
    progress = runner._Progress(SimpleNamespace(iterations=10, env_steps_per_iteration=1000,
                                                env_steps=10000), 0,
                                bar, lines.append, False)
    metrics = {"episode_return": np.array([[1.0]])}
    evals = [{"seed": 0, "return_mean": 5.0, "success_rate": 0.0}]
    rates = []
    for it, (ev, ev_s) in enumerate([(evals, 0.0), ([], 0.0), (evals, 60.0)], 1):
        progress.update(it, 1, metrics, ev, ev_s)
        if bar:
            rates.append(progress.bar.postfix.split(", ")[1])  # after "training return"
    if bar:
        assert rates == ["1000 steps/s", "10 steps/s", "25 steps/s"]
    else:
        iterations = [ln for ln in lines if ln.startswith("iteration")]
        assert [ln.split(", ")[1] for ln in iterations] == [
            "1000 env steps/s (per seed", "10 env steps/s (per seed", "25 env steps/s (per seed"]
    assert lines[-1] == "evaluation at 3000 env steps (seed 0, 60.0 s): return 5.0"


def test_the_progress_rate_counts_training_since_the_last_line_only():
    """1000 env steps over 10 s of which 6 s were an evaluation: 250 steps/s; after a restart
    the window holds only what came since."""
    from experiments.runner import _Rate

    r = _Rate(100.0)
    r.add(600, 0.0)
    r.add(400, 6.0)
    assert r.per_s(110.0) == pytest.approx(250.0)
    r.restart(110.0)
    r.add(1000, 0.0)
    assert r.per_s(112.0) == pytest.approx(500.0)
