"""The benchmark command lines refuse bad counts before building anything: a usage error (exit
2) that names the option and the accepted values."""

import pytest

from experiments import bench_envs, bench_metaworld, bench_planning, bench_train


@pytest.mark.parametrize("main, argv", [
    (bench_envs.main, ["--task", "walker-walk", "--batch", "1,0"]),
    (bench_envs.main, ["--task", "walker-walk", "--steps", "x"]),
    (bench_planning.main, ["--batch", "-1"]),
    (bench_planning.main, ["--repeats", "2,3"]),
    (bench_train.main, ["--seeds", "1,x"]),
    (bench_metaworld.main, ["--workers", "0"]),
])
def test_bad_counts_are_usage_errors(main, argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    option = [a for a in argv if a.startswith("--") and a != "--task"][0]
    assert f"argument {option}" in err and "accepted values are integers >= 1" in err, err


@pytest.mark.parametrize("main, argv, words", [
    (bench_envs.main, ["--task", "walker-walk", "--json", "{tmp}"], ["--json", "is a directory"]),
    (bench_planning.main, ["--json", "{tmp}/file/x.json"], ["--json", "cannot write"]),
    (bench_planning.main, ["--plot", "{tmp}/x.bmp"], ["--plot", "accepted file types", ".png"]),
    (bench_train.main, ["--json", "{tmp}"], ["--json", "is a directory"]),
    (bench_metaworld.main, ["--json", "{tmp}"], ["--json", "is a directory"]),
])
def test_an_unwritable_output_is_refused_before_measuring(main, argv, words, tmp_path, capsys):
    """The --json/--plot files were written only after the whole benchmark (a lease's minutes),
    as a traceback when the path was bad."""
    (tmp_path / "file").write_text("a file, not a folder")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    try:
        code = main(argv)
    except SystemExit as e:  # bench_metaworld reports through argparse
        code = e.code
    assert code == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words) and "Traceback" not in err, err


def test_bench_envs_offers_the_dmc_tasks_only(capsys):
    """MetaWorld has its own benchmark; bench_envs passed it a DMC-only override (a traceback)."""
    with pytest.raises(SystemExit) as e:
        bench_envs.main(["--task", "mw-hammer"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "invalid choice: 'mw-hammer'" in err and "walker-walk" in err


def test_bench_metaworld_steps_stay_within_one_episode(capsys):
    """The plain-gymnasium reference steps one MetaWorld episode (500 steps) without a reset: past
    it, MetaWorld raised before the first row."""
    with pytest.raises(SystemExit) as e:
        bench_metaworld.main(["--task", "mw-reach-wall", "--steps", "520"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--steps 520" in err and "up to 500" in err, err


@pytest.mark.parametrize("flags", [["--horizons", "3,9"], ["--kv-cache", "on,off"]])
def test_bench_planning_refuses_planning_options_for_the_model_free_agent(flags, capsys):
    """The QT acts greedily: the rows of other horizons or caches timed one program, and their
    noise read as an effect."""
    assert bench_planning.main(["--task", "reacher-easy", "--agent", "qt", "--preset", "tiny",
                                *flags]) == 2
    err = capsys.readouterr().err
    assert "do not apply to --agent qt" in err, err


@pytest.mark.parametrize("main, argv, flag", [
    (bench_planning.main, ["--set", "agent.compute_dtype=bfloat16"], "--precision"),
    (bench_planning.main, ["--set", "planner.use_kv_cache=false"], "--kv-cache"),
    (bench_train.main, ["--set", "agent.compute_dtype=bfloat16"], "--precision"),
])
def test_a_set_of_a_field_the_tool_sets_from_a_flag_is_refused(main, argv, flag, capsys):
    """The flag's default won over the --set, while the JSON listed the --set as applied."""
    assert main(["--preset", "tiny", *argv]) == 2
    err = capsys.readouterr().err
    assert f"--set {argv[1].split('=')[0]} is given here by {flag}" in err, err


@pytest.mark.skipif(bench_planning.jax.default_backend() == "gpu", reason="cuDNN is there")
@pytest.mark.parametrize("precision, words", [
    ("bfloat16", ["agent.attention='cudnn'", "einsum or xla on this cpu backend"]),
])
def test_bench_planning_refuses_cudnn_attention_off_a_gpu(precision, words, capsys):
    """It built no trainer, so cuDNN on a CPU was a RuntimeError inside the first trace."""
    code = bench_planning.main(["--preset", "tiny", "--set", "agent.attention=cudnn",
                                "--precision", precision, "--batch", "1"])
    err = capsys.readouterr().err
    assert code == 2 and all(w in err for w in words) and "Traceback" not in err, err


def test_cudnn_attention_needs_bfloat16(monkeypatch):
    """jax.nn.dot_product_attention's cuDNN kernels take half precision only; checked before a
    GPU trace fails on it (the backend is taken as a GPU's here)."""
    from qttdm_jax import models
    from qttdm_jax.config import make_config

    monkeypatch.setattr(models.jax, "default_backend", lambda: "gpu")
    c = make_config("reacher-easy", preset="tiny", overrides=["agent.attention=cudnn"])
    with pytest.raises(ValueError, match="agent.compute_dtype='float32'.*bfloat16 with agent"):
        models.make_models(c, *models.make_specs(c, 6, 2))
    c = make_config("reacher-easy", preset="tiny", overrides=["agent.attention=cudnn",
                                                              "agent.compute_dtype=bfloat16"])
    models.make_models(c, *models.make_specs(c, 6, 2))
