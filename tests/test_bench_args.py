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
