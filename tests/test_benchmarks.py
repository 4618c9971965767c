"""The benchmark command lines in their CPU smoke form: they run and write what the issues ask
for (the figures themselves belong in BENCHMARKS.md, never in an assertion)."""

import json

import pytest

from experiments import bench_envs, bench_planning, bench_train

pytestmark = pytest.mark.slow  # each compiles the walker-size programs: minutes on 2 cores


def test_bench_planning_writes_its_json_and_plot(tmp_path):
    out, fig = tmp_path / "p.json", tmp_path / "p.png"
    assert bench_planning.main(["--task", "reacher-easy", "--preset", "tiny", "--batch", "1,2",
                                "--decisions", "1", "--repeats", "1", "--json", str(out),
                                "--plot", str(fig)]) == 0
    report = json.loads(out.read_text())
    assert {"device", "precision", "config", "results"} <= set(report)
    assert [r["batch"] for r in report["results"]] == [1, 2]
    for r in report["results"]:
        assert r["ms_per_decision"] > 0 and r["compile_s"] > 0
        # decisions/s counts every agent of the batch
        assert abs(r["decisions_per_s"] * r["ms_per_decision"] / 1e3 - r["batch"]) < 1e-6 * r["batch"]
        assert r["tflops"] > 0
    assert fig.stat().st_size > 0


def test_bench_train_reports_updates_and_decisions(tmp_path):
    out = tmp_path / "t.json"
    assert bench_train.main(["--task", "reacher-easy", "--preset", "tiny", "--seeds", "1",
                             "--precision", "float32", "--updates", "1", "--decisions", "1",
                             "--repeats", "1", "--profile", "--json", str(out)]) == 0
    (r,) = json.loads(out.read_text())["results"]
    assert r["seeds"] == 1 and r["ms_per_update"] > 0 and r["ms_per_decision"] > 0


def test_bench_train_times_only_the_parts_asked_for(tmp_path):
    """--updates 0 and --decisions 0 leave those parts out (a lease times each part in a process
    of its own); nothing at all to time is refused; each JSON names the package it ran."""
    out = tmp_path / "t.json"
    assert bench_train.main(["--task", "reacher-easy", "--preset", "tiny", "--seeds", "1",
                             "--precision", "float32", "--updates", "1", "--decisions", "0",
                             "--repeats", "1", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    (r,) = report["results"]
    assert r["ms_per_update"] > 0 and "ms_per_decision" not in r
    assert report["package"].endswith("qttdm_jax")
    assert bench_train.main(["--task", "reacher-easy", "--preset", "tiny", "--seeds", "1",
                             "--updates", "0", "--decisions", "0"]) == 2


def test_bench_envs_compares_line_search_caps(tmp_path):
    out = tmp_path / "e.json"
    assert bench_envs.main(["--task", "reacher-easy", "--batch", "2", "--steps", "2",
                            "--repeats", "1", "--ls-iterations", "50,8", "--json", str(out)]) == 0
    reports = json.loads(out.read_text())
    assert [r["ls_iterations"] for r in reports] == [50, 8]
    assert all(r["results"][0]["finite"] and r["results"][0]["env_steps_per_s"] > 0 for r in reports)


def test_bench_envs_writes_its_json_after_every_row(tmp_path, monkeypatch):
    """A lease's time limit cut the envs step after its first batches: the file was written only
    once a whole simulator's batches were done, so nothing came back."""
    out, written = tmp_path / "e.json", []
    real = bench_envs.write_json_atomic
    monkeypatch.setattr(bench_envs, "write_json_atomic",
                        lambda path, data: (written.append(json.loads(json.dumps(data))),
                                            real(path, data)))
    assert bench_envs.main(["--task", "reacher-easy", "--batch", "1,2", "--steps", "2",
                            "--repeats", "1", "--json", str(out)]) == 0
    assert [[r["batch"] for r in w["results"]] for w in written] == [[1], [1, 2]]
    assert json.loads(out.read_text()) == written[-1]
