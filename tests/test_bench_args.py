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
