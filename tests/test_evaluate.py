"""`python -m experiments.evaluate`: a trained run's checkpoint evaluated again, and recorded."""

import csv
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import evaluate, lock_out

ROOT = Path(__file__).resolve().parents[1]
# cheetah-run's dense reward makes the returns compared below non-zero.
LINE = re.compile(r"^seed (\d+): return (\S+) \+- (\S+)$", re.M)


def subprocess_env(**extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    env.pop("MUJOCO_GL", None)  # the command must choose EGL itself
    env.update(extra)
    return env


def results(text):
    """{seed: (mean, std)} of the command's output."""
    return {int(s): (float(m), float(sd)) for s, m, sd in LINE.findall(text)}


@pytest.fixture(scope="module")
def run(set_up_run):
    """The README's set-up run (cheetah-run, 2 seeds, 960 env steps; checkpoints 4 and 6)."""
    return set_up_run.run_dir


@pytest.fixture(scope="module")
def evaluated(run):
    """(stdout, stderr) of `evaluate --out <run>` run in-process from the run's parent folder
    (a relative --out: made absolute for orbax)."""
    import contextlib
    import io

    out, err, cwd = io.StringIO(), io.StringIO(), os.getcwd()
    os.chdir(run.parent)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = evaluate.main(["--out", run.name])
    finally:
        os.chdir(cwd)
    assert code == 0, err.getvalue()
    return out.getvalue(), err.getvalue()


# The tests on the README's set-up run are slow (its compile takes minutes); CI runs them.
@pytest.mark.slow
def test_evaluation_repeats_the_runs_own_and_is_deterministic(run, evaluated, monkeypatch,
                                                              capsys):
    import jax
    import jax.numpy as jnp

    import envs
    from experiments.runner import restore_run
    from qttdm_jax.config import ExperimentConfig
    from qttdm_jax.train import make_train

    got = results(evaluated[0])
    assert list(got) == [0, 1] and all(np.isfinite(got[s]).all() and got[s][0] != 0 for s in got)
    assert "checkpoint 6" in evaluated[1]

    # Trainer.evaluate on the same checkpoint, with the run's own key (--seed 0)
    config = ExperimentConfig.from_dict(json.loads((run / "config.json").read_text())["config"])
    trainer = make_train(config, envs.make(config.task, **config.env.overrides()))
    states, iteration = restore_run(trainer, trainer, [0, 1], run / "checkpoints",
                                    say=lambda m: None)
    ev = jax.jit(jax.vmap(trainer.evaluate, in_axes=(0, None)))(states, jnp.int32(iteration - 1))
    # ... which is the run's last evaluation (the final checkpoint is an evaluation point)
    with open(run / "eval.csv", newline="") as f:
        last = [r for r in csv.DictReader(f) if int(r["env_step"]) == 960]
    assert [int(r["seed"]) for r in last] == [0, 1]
    for s in (0, 1):
        assert got[s][0] == pytest.approx(float(ev["eval_return_mean"][s]), abs=1e-3)
        assert got[s][1] == pytest.approx(float(ev["eval_return_std"][s]), abs=1e-3)
        assert got[s][0] == pytest.approx(float(last[s]["return_mean"]), abs=1e-3)

    monkeypatch.chdir(run.parent)
    assert evaluate.main(["--out", run.name]) == 0  # deterministic
    assert results(capsys.readouterr().out) == got
    assert evaluate.main(["--out", run.name, "--seed", "3"]) == 0  # other episodes
    other = results(capsys.readouterr().out)
    assert all(np.isfinite(other[s]).all() and other[s] != got[s] for s in (0, 1))


def _error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) >= 1 and err[-1].startswith("error: "), err
    assert sum(line.startswith("error: ") for line in err) == 1
    return err[-1]


@pytest.mark.parametrize("seed", ["-1", str(2**32), "x"])
def test_a_seed_out_of_range_is_refused_before_anything_loads(seed, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        evaluate.main(["--out", str(tmp_path), "--seed", seed])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--seed" in err and "accepted values are integers 0 to 4294967295" in err


@pytest.mark.parametrize("text", ['{"config": 5, "seeds": [0]}', '{"config": {"agent": 1}}',
                                  '[1]', '{"config": {}, "seeds": 3}'])
def test_a_config_json_that_is_not_a_runs_is_named(text, tmp_path, capsys):
    (tmp_path / "config.json").write_text(text)
    assert evaluate.main(["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'config.json'} is not a run's config" in err and "Traceback" not in err


def test_a_video_seed_must_be_one_of_the_runs_and_come_with_a_video(tmp_path, capsys):
    from qttdm_jax.config import make_config

    (tmp_path / "config.json").write_text(json.dumps(
        {"config": make_config("reacher-easy", preset="tiny").to_dict(), "seeds": [3, 4]}))
    video = str(tmp_path / "v.gif")
    assert evaluate.main(["--out", str(tmp_path), "--video", video, "--video-seed", "0"]) == 2
    assert _error(capsys) == ("error: invalid --video-seed=0: accepted values are the run's "
                              "seeds 3, 4")
    assert evaluate.main(["--out", str(tmp_path), "--video-seed", "4"]) == 2
    assert _error(capsys) == ("error: --video-seed chooses the episode of --video: give --video "
                              "too")
    assert not (tmp_path / "v.gif").exists()


def test_a_folder_of_runs_names_them(tmp_path, capsys):
    for name in ("a", "b"):
        (tmp_path / "runs" / name).mkdir(parents=True)
        (tmp_path / "runs" / name / "config.json").write_text("{}")
    assert evaluate.main(["--out", str(tmp_path / "runs")]) == 2
    assert _error(capsys).endswith(f"; give one of the runs below it (2: {tmp_path}/runs/a, "
                                   f"{tmp_path}/runs/b)")
    (tmp_path / "runs" / "b" / "config.json").unlink()
    assert evaluate.main(["--out", str(tmp_path / "runs")]) == 2
    assert _error(capsys).endswith(f"; give the run below it: {tmp_path}/runs/a")


def test_a_video_path_that_is_a_folder_is_named_as_one(tmp_path):
    for folder in (tmp_path, tmp_path / "clips.gif"):  # with and without a video's suffix
        folder.mkdir(exist_ok=True)
        with pytest.raises(ValueError, match="it is a directory; give a file path"):
            evaluate.check_video_path(folder)


@pytest.mark.slow
def test_clean_errors(run, tmp_path, capsys):
    assert evaluate.main(["--out", str(tmp_path)]) == 2
    assert "is not a run directory" in _error(capsys)
    assert evaluate.main(["--out", str(tmp_path / "missing")]) == 2
    assert _error(capsys) == (f"error: {tmp_path / 'missing'} does not exist: give a run "
                              "directory (from experiments.train)")
    assert evaluate.main(["--out", str(run), "--episodes", "0"]) == 2
    assert "invalid --episodes=0" in _error(capsys)
    # the episodes run as one batch: a billion ended in XLA's allocator traceback
    assert evaluate.main(["--out", str(run), "--episodes", "1000000000"]) == 2
    err = _error(capsys)
    assert err.startswith("error: --episodes 1000000000: the episodes of every seed run at "
                          "once") and "Out of memory" in err and err.endswith("give fewer"), err
    (tmp_path / "a-file").write_text("x")
    assert evaluate.main(["--out", str(run), "--video", str(tmp_path / "a-file" / "v.mp4")]) == 2
    assert "cannot write --video" in _error(capsys)
    assert evaluate.main(["--out", str(run), "--video", str(tmp_path / "v.avi")]) == 2
    assert "accepted file types are .mp4, .gif" in _error(capsys)

    bare = tmp_path / "bare"  # a run that stopped before its first checkpoint
    bare.mkdir()
    shutil.copy(run / "config.json", bare / "config.json")
    assert evaluate.main(["--out", str(bare)]) == 2
    err = _error(capsys)
    assert "no checkpoint" in err and "the run stopped before its first one" in err
    held = lock_out(bare)  # as a train still compiling holds it
    try:
        assert evaluate.main(["--out", str(bare)]) == 2
        assert "still before its first one (a train holds --out)" in _error(capsys)
    finally:
        os.close(held)

    damaged = tmp_path / "damaged"  # every checkpoint's array data (orbax's ocdbt "d/" files) zeroed
    shutil.copytree(run, damaged)
    hit = 0
    for f in (damaged / "checkpoints").rglob("*"):
        if f.is_file() and f.parent.name == "d" and f.stat().st_size > 0:
            f.write_bytes(b"\0" * f.stat().st_size)
            hit += 1
    assert hit > 0
    assert evaluate.main(["--out", str(damaged)]) == 2
    assert "no intact checkpoint" in _error(capsys)


def _has_pyav() -> bool:
    try:
        import av  # noqa: F401
    except ImportError:
        return False
    return True


def read_frames(path: Path) -> np.ndarray:
    """[F, H, W, 3] uint8 frames of an .mp4 (PyAV) or .gif (Pillow)."""
    if path.suffix == ".gif":
        from PIL import Image, ImageSequence

        with Image.open(path) as im:
            return np.stack([np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)])
    import av

    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_write_video_round_trip(tmp_path, suffix):
    if suffix == ".mp4" and not _has_pyav():
        pytest.skip("PyAV (the [video] extra) writes .mp4; it is not installed")
    frames = [np.full((48, 64, 3), 20 * i, np.uint8) for i in range(7)]
    path = tmp_path / f"v{suffix}"
    evaluate.write_video(path, frames, 25.0)
    back = read_frames(path)
    assert back.shape == (7, 48, 64, 3)
    assert [int(np.round(b.mean() / 20)) for b in back] == list(range(7))
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left


def _egl_unavailable() -> str | None:
    probe = ("import mujoco\nm = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom "
             "size=\"1\"/></worldbody></mujoco>')\nr = mujoco.Renderer(m, 16, 16)\n"
             "r.update_scene(mujoco.MjData(m)); r.render(); r.close()\n")
    p = subprocess.run([sys.executable, "-c", probe], env=subprocess_env(MUJOCO_GL="egl"),
                       capture_output=True, text=True, timeout=300)
    return None if p.returncode == 0 else (p.stderr.strip().splitlines() or ["?"])[-1]


def _run_with_egl(code: str, cwd) -> None:
    """Runs `code` in a fresh Python with EGL rendering; it must print "ok" last."""
    why = _egl_unavailable()
    if why is not None:
        pytest.skip(f"EGL rendering is unavailable here: {why}")
    p = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=subprocess_env(MUJOCO_GL="egl"),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0 and p.stdout.strip().endswith("ok"), p.stderr


@pytest.mark.slow  # rendering 40 frames on a CPU; the MetaWorld replay test checks the recording
def test_video_of_the_first_episode(run, evaluated):
    why = _egl_unavailable()
    if why is not None:
        pytest.skip(f"EGL rendering is unavailable here: {why}")
    # .mp4 needs the [video] extra (PyAV); without it the same episode is checked as a .gif
    name = "videos/episode.mp4" if _has_pyav() else "videos/episode.gif"
    # as a user runs it: MUJOCO_GL unset (the command picks EGL before MuJoCo is imported)
    # seed 1's episode (the run has seeds 0 and 1): --video-seed picks it out of the batch
    p = subprocess.run([sys.executable, "-m", "experiments.evaluate", "--out", run.name,
                        "--video", name, "--video-seed", "1"], cwd=run.parent,
                       env=subprocess_env(), capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr
    decisions = json.loads((run / "config.json").read_text())["env"]["episode_length"]
    assert decisions == 40
    assert f"{decisions} frames (one per decision)" in p.stdout

    frames = read_frames(run.parent / name)
    assert frames.shape == (decisions, evaluate.FRAME_HEIGHT, evaluate.FRAME_WIDTH, 3)
    assert frames.mean() > 10  # not black
    assert np.abs(frames.astype(np.int16) - frames[:1]).max() > 50  # the cheetah moves

    # the numbers printed alongside are the in-process ones (same program, same checkpoint)
    assert results(p.stdout) == results(evaluated[0])
    # ... and the video's episode is one of seed 1's two: their returns are its mean +- std
    mean, std = results(p.stdout)[1]
    video_return = float(re.search(r"^video: seed 1, episode 0, return (\S+),", p.stdout,
                                   re.M).group(1))
    assert min(abs(video_return - (mean + std)), abs(video_return - (mean - std))) < 2e-3
    assert "drifted" not in p.stderr, p.stderr  # the evaluated states drawn, not a replay


def test_a_backend_that_cannot_render_is_named_before_the_evaluation():
    """MUJOCO_GL=glfw without a display: the renderer's failure came after the evaluation's
    compile and run; `check_rendering` (what main calls first) names the backend at once."""
    script = ("from experiments.evaluate import check_rendering\n"
              "try:\n    check_rendering()\nexcept ValueError as e:\n    print(e)\n")
    env = subprocess_env(MUJOCO_GL="glfw")
    env.pop("DISPLAY", None)
    p = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("cannot render the episode (") and p.stdout.strip().endswith(
        "rendering needs a working MUJOCO_GL backend (egl or osmesa; now 'glfw')"), p.stdout


def test_a_drawn_episode_that_parted_from_the_evaluated_one_is_named():
    """A DMC video's states come from a second compile: where its episode 0 returned other than
    the evaluated episode 0 (the printed numbers' program) by more than the printed 3 decimals,
    the warning gives both returns; within them, or equal, nothing is said."""
    said = []
    evaluate.parted_warning(15.5651, 15.5653, said.append)
    evaluate.parted_warning(17.0, 17.0, said.append)
    assert said == []
    evaluate.parted_warning(14.2, 17.168, said.append)
    evaluate.parted_warning(float("nan"), 3.0, said.append)  # the drawn physics blew up
    assert len(said) == 2 and said[0].startswith(
        "warning: the video's episode returned 14.200 where the evaluated episode 0 returned "
        "17.168: "), said
    assert "returned nan where" in said[1]


def test_a_replay_that_drifts_says_from_which_decision_on():
    """A MetaWorld video replays the episode on another simulator: where its observations part
    from the evaluated ones by more than REPLAY_TOLERANCE (or turn NaN), the frames from there
    are another episode, and the warning names the decision."""
    said = []
    evaluate._drift_warning([0.0, 5e-5, 2e-3, 0.8], said.append)
    assert said == ["warning: the replayed episode drifted from the evaluated one from decision 3 "
                    "of 4 on (observations differ by up to 0.8): the frames from there are not "
                    "the episode whose return is printed"]
    evaluate._drift_warning([0.0, 9e-5], said.append)  # within float32 rounding
    assert len(said) == 1
    evaluate._drift_warning([0.0, float("nan"), 0.5], said.append)  # physics blown up
    assert said[1].startswith("warning: the replayed episode drifted from the evaluated one "
                              "from decision 2 of 3 on (observations differ by up to 0.5, and "
                              "are NaN at some): "), said[1]


def test_metaworld_video_replays_the_episode_exactly(tmp_path):
    """MetaWorld's frames come from a separate host simulator replaying the episode's actions
    from the same reset seed: the replay gives the episode's own observations (within the
    1e-4 that `render_metaworld` says beyond; an observation 1e-3 off is said)."""
    code = "\n".join([
        "import jax, jax.numpy as jnp, numpy as np, envs",
        "from experiments import evaluate",
        "env = envs.make('mw-reach-wall', episode_env_steps=20)",
        "key = jax.random.PRNGKey(3)",
        "@jax.jit",
        "def episode(key):",
        "    k_reset, k_act = jax.random.split(key)",
        "    acts = jax.random.uniform(k_act, (env.episode_length, env.action_size), minval=-1, maxval=1)",
        "    def step(s, a):",
        "        s = env.step(s, a)",
        "        return s, s.obs",
        "    _, obs = jax.lax.scan(step, env.reset(k_reset), acts)",
        "    return k_reset, acts, obs",
        "k_reset, acts, obs = episode(key)",
        "said = []",
        "frames = evaluate.render_metaworld(env, k_reset, np.asarray(acts), np.asarray(obs), said.append)",
        "assert said == [], said",
        "off = np.asarray(obs).copy()",  # the replay is compared with the episode given:
        "off[-1, 0] += 1e-3",  # one observation off by 1e-3 is said
        "evaluate.render_metaworld(env, k_reset, np.asarray(acts), off, said.append)",
        "assert len(said) == 1 and 'drifted' in said[0] and '0.001' in said[0], said",
        "assert 'from decision 10 of 10 on' in said[0] and 'mujoco' not in said[0], said",
        "assert len(frames) == env.episode_length == 10, len(frames)",
        "f = np.stack(frames)",
        "assert f.shape[1:] == (evaluate.FRAME_HEIGHT, evaluate.FRAME_WIDTH, 3) and f.mean() > 10",
        "assert np.abs(f.astype(np.int16) - f[:1]).max() > 20  # the arm moves",
        "print('ok')",
    ])
    _run_with_egl(code, tmp_path)


@pytest.mark.slow  # about 20 s; in CI's slow subset with the other video tests
def test_mujoco_simulator_video_draws_what_the_mjx_port_draws(tmp_path):
    """With env.simulator=mujoco the frames come from MuJoCo's own state: the bodies drawn (the
    geoms' positions, reacher's target included) are where the MJX port puts them for the same
    key and actions, and the frames show the arm moving."""
    code = "\n".join([
        "import jax, numpy as np, envs",
        "from mujoco import mjx",
        "from experiments import evaluate",
        "key = jax.random.key(4)",
        "acts = np.asarray(jax.random.uniform(jax.random.key(5), (6, 2), minval=-1, maxval=1))",
        "def episode(env):",
        "    step = lambda s, a: (env.step(s, a),) * 2",
        "    return jax.lax.scan(step, env.reset(key), acts)[1].data",
        "host = envs.make('reacher-easy', simulator='mujoco', episode_env_steps=24)",
        "port = envs.make('reacher-easy', episode_env_steps=24)",
        "_, ours = host.unwrapped.replayed(episode(host))",
        "ref = mjx.get_data(port.unwrapped.mj_model, jax.jit(episode, static_argnums=0)(port))",
        "for a, b in zip(ours, ref):",
        "    np.testing.assert_allclose(a.geom_xpos, b.geom_xpos, atol=1e-4)",
        "f = np.stack(evaluate.render_dmc(host, episode(host))).astype(np.int16)",
        "assert f.shape == (6, evaluate.FRAME_HEIGHT, evaluate.FRAME_WIDTH, 3)",
        "assert f.mean() > 10 and np.abs(f - f[:1]).max() > 50  # drawn, and the arm moves",
        "print('ok')",
    ])
    _run_with_egl(code, tmp_path)


@pytest.mark.parametrize("fps, first, total_ms", [(40, [20, 30, 30, 20], 1000),  # MetaWorld
                                                  (20, [50, 50, 50, 50], 2000),  # walker
                                                  (12.5, [80, 80, 80, 80], 3200),  # reacher
                                                  (100, [20, 20, 20, 20], 800)])  # capped at 50
def test_gif_frames_keep_the_episodes_time(fps, first, total_ms):
    """GIF durations are whole centiseconds: 25 ms frames stored as 2 cs played MetaWorld at 50
    fps. Hand-computed: frame i ends at round((i + 1) * 100 / fps) cs."""
    d = evaluate.gif_durations(40, fps)
    assert d[:4] == first and sum(d) == total_ms and all(x % 10 == 0 and x >= 20 for x in d)
