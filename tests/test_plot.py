"""`python -m experiments.plot`: what is drawn, from hand-made run directories (no training)."""

import csv
import json
import os

import numpy as np
import pytest

from experiments import plot

EVAL_HEADER = ["seed", "iteration", "env_step", "return_mean", "return_std", "success_rate"]
METRICS_HEADER = ["seed", "iteration", "env", "env_step", "episode_return", "success", "tdm_loss",
                  "state_loss", "reward_loss", "qt_loss", "tdm_grad_norm", "qt_grad_norm",
                  "skipped_updates"]


def make_run(root, name, task="cheetah-run", agent="qt-tdm", evals=(), metrics=(), sections=None):
    """A run directory: evals are (seed, env_step, return_mean, success_rate), metrics are
    (seed, env, env_step, episode_return); `sections` adds config sections."""
    d = root / name
    d.mkdir(parents=True)
    config = {"task": task, "agent": {"kind": agent}, **(sections or {})}
    (d / "config.json").write_text(json.dumps({"config": config}))
    with open(d / "eval.csv", "w", newline="") as f:
        w = csv.DictWriter(f, EVAL_HEADER)
        w.writeheader()
        for seed, step, ret, succ in evals:
            w.writerow(dict(seed=seed, iteration=step // 100 - 1, env_step=step, return_mean=ret,
                            return_std=1.0, success_rate=succ))
    with open(d / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, METRICS_HEADER, restval="")
        w.writeheader()
        for seed, env, step, ret in metrics:
            w.writerow(dict(seed=seed, iteration=step // 100 - 1, env=env, env_step=step,
                            episode_return=ret, success=0.0, skipped_updates=0))
    return d


def curves(ax):
    """The drawn curves of an axes: {label: (x, y)}, lines and error-bar markers alike."""
    handles, labels = ax.get_legend_handles_labels()
    out = {}
    for h, label in zip(handles, labels):
        line = h.lines[0] if hasattr(h, "lines") else h  # an ErrorbarContainer's data line
        out[label] = (np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float),
                      line)
    return out


@pytest.fixture
def close_figures():
    yield
    import matplotlib.pyplot as plt

    plt.close("all")


@pytest.fixture
def saved(monkeypatch):
    """The Figures that the command line saves (each still written), in order."""
    from matplotlib.figure import Figure

    figures, original = [], Figure.savefig

    def savefig(self, *args, **kwargs):
        figures.append(self)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return figures


def test_single_evaluation_point_is_a_visible_marker(tmp_path, saved):
    d = make_run(tmp_path, "one", evals=[(0, 1000, 10.0, 0.0), (1, 1000, 14.0, 0.0)])
    assert plot.main([str(d), "--out", str(tmp_path / "f.png")]) == 0
    ((label, (x, y, line)),) = curves(saved[-1].axes[0]).items()
    assert list(x) == [1000] and y == pytest.approx([12.0])
    assert line.get_marker() not in (None, "", " ", "None")  # a lone point drawn as a marker
    assert "2 seeds" in label


def test_runs_with_different_steps_are_each_drawn_on_their_own_steps(tmp_path, saved):
    a = make_run(tmp_path, "a", evals=[(0, 500, 1.0, 0), (0, 1000, 2.0, 0)])
    b = make_run(tmp_path, "b", evals=[(0, 600, 3.0, 0), (0, 1200, 5.0, 0)])
    assert plot.main([str(a), str(b), "--out", str(tmp_path / "f.png")]) == 0
    drawn = curves(saved[-1].axes[0])
    assert len(drawn) == 2
    by_run = {("a" if str(a) in label else "b"): (list(x), list(y)) for label, (x, y, _) in drawn.items()}
    assert by_run == {"a": ([500, 1000], [1.0, 2.0]), "b": ([600, 1200], [3.0, 5.0])}


def test_runs_with_the_same_steps_are_pooled(tmp_path, close_figures):
    a = make_run(tmp_path, "a", evals=[(0, 500, 1.0, 0), (0, 1000, 2.0, 0)])
    b = make_run(tmp_path, "b", evals=[(1, 500, 3.0, 0), (1, 1000, 6.0, 0)])  # --seed-offset 1
    ((label, (x, y, _)),) = curves(plot.figure([a, b]).axes[0]).items()
    assert "2 seeds" in label and list(x) == [500, 1000] and list(y) == [2.0, 4.0]


def test_a_run_saved_before_an_option_was_removed_pools_with_a_new_one(tmp_path, close_figures):
    """planner.unroll_iterations=false (config.json before 2026-12-25) is every run's setting
    now: the old run and a new one of the same setting are one curve of 2 seeds."""
    old = make_run(tmp_path, "old", evals=[(0, 500, 1.0, 0), (0, 1000, 2.0, 0)],
                   sections={"planner": {"horizon": 3, "unroll_iterations": False}})
    new = make_run(tmp_path, "new", evals=[(1, 500, 3.0, 0), (1, 1000, 6.0, 0)],
                   sections={"planner": {"horizon": 3}})
    ((label, (x, y, _)),) = curves(plot.figure([old, new]).axes[0]).items()
    assert label == "qt-tdm (2 seeds)" and list(y) == [2.0, 4.0]


def test_the_band_is_one_std_over_the_seeds_either_side_of_the_mean(tmp_path, close_figures):
    a = make_run(tmp_path, "a", evals=[(0, 500, 1.0, 0), (0, 1000, 2.0, 0)])
    b = make_run(tmp_path, "b", evals=[(0, 500, 3.0, 0), (0, 1000, 6.0, 0)])
    c = make_run(tmp_path, "c", evals=[(0, 500, 5.0, 0), (0, 1000, 7.0, 0)])
    (band,) = plot.figure([a, b, c]).axes[0].collections
    vertices = np.concatenate([p.vertices for p in band.get_paths()])
    for step, values in ((500, [1.0, 3.0, 5.0]), (1000, [2.0, 6.0, 7.0])):
        sd = np.sqrt(np.mean((np.array(values) - np.mean(values)) ** 2))  # population std
        ys = vertices[vertices[:, 0] == step, 1]
        assert min(ys) == pytest.approx(np.mean(values) - sd)
        assert max(ys) == pytest.approx(np.mean(values) + sd)


def test_a_run_named_twice_counts_once(tmp_path, monkeypatch, close_figures):
    a = make_run(tmp_path, "a", evals=[(0, 500, 1.0, 0), (0, 1000, 2.0, 0)])
    monkeypatch.chdir(tmp_path)
    ((label, (x, y, _)),) = curves(plot.figure([a, plot.Path("a"), a]).axes[0]).items()
    assert "(1 seed)" in label and list(y) == [1.0, 2.0]


def test_a_seed_two_runs_hold_counts_once_if_its_logs_are_equal(tmp_path, capsys, close_figures):
    """A resumed run and its uninterrupted twin (same setting, seeds 0 and 1, equal logs): 2
    seeds, not 4; the same seed with other values stays, and either case is said. Other values
    anywhere in a seed's logs make another seed even where the plotted curve is the same (an
    all-0% success curve)."""
    evals = [(0, 500, 1.0, 0), (0, 1000, 2.0, 0), (1, 500, 3.0, 0), (1, 1000, 8.0, 0)]
    train = [(0, 0, 500, 4.0), (1, 0, 500, 6.0)]
    a = make_run(tmp_path, "a", evals=evals, metrics=train)
    twin = make_run(tmp_path, "twin", evals=evals, metrics=train)
    ((label, (x, y, _)),) = curves(plot.figure([a, twin]).axes[0]).items()
    assert label == "qt-tdm (2 seeds)" and list(y) == [2.0, 5.0]
    err = capsys.readouterr().err
    assert f"warning: {twin} repeats the logs of seed(s) 0, 1" in err
    trained_apart = make_run(tmp_path, "apart", evals=evals, metrics=[(0, 0, 500, 4.0),
                                                                       (1, 0, 500, 7.0)])
    ((label, (x, y, _)),) = curves(plot.figure([a, trained_apart]).axes[0]).items()
    assert label == "qt-tdm (3 seeds)" and np.allclose(y, [7 / 3, 6.0])
    assert f"warning: {trained_apart} and another run of its setting both hold seed(s) 1" in (
        capsys.readouterr().err)
    other = make_run(tmp_path, "other", evals=[(1, 500, 5.0, 0), (1, 1000, 2.0, 0)])
    ((label, (x, y, _)),) = curves(plot.figure([a, other]).axes[0]).items()
    assert label == "qt-tdm (3 seeds)" and list(y) == [3.0, 4.0]
    assert f"warning: {other} and another run of its setting both hold seed(s) 1" in (
        capsys.readouterr().err)


def test_runs_of_different_settings_are_not_pooled(tmp_path, close_figures):
    """The README's horizon-9 run beside a default one: two curves, each named by its run, not
    one mean labelled "qt-tdm (2 seeds)"; a larger budget alone is the same setting."""
    evals = [(0, 500, 1.0, 0), (0, 1000, 2.0, 0)]
    a = make_run(tmp_path, "a", evals=evals, sections={"planner": {"horizon": 3}})
    h9 = make_run(tmp_path, "h9", evals=[(0, 500, 3.0, 0), (0, 1000, 6.0, 0)],
                  sections={"planner": {"horizon": 9}})
    drawn = curves(plot.figure([a, h9]).axes[0])
    assert sorted(drawn) == [f"qt-tdm: {a} (1 seed)", f"qt-tdm: {h9} (1 seed)"]
    assert list(drawn[f"qt-tdm: {h9} (1 seed)"][1]) == [3.0, 6.0]
    longer = make_run(tmp_path, "longer", evals=[(1, 500, 3.0, 0), (1, 1000, 4.0, 0)],
                      sections={"planner": {"horizon": 3}, "train": {"env_steps": 2000}})
    shorter = make_run(tmp_path, "shorter", evals=[(0, 500, 1.0, 0), (0, 1000, 2.0, 0)],
                       sections={"planner": {"horizon": 3}, "train": {"env_steps": 1000}})
    ((label, (x, y, _)),) = curves(plot.figure([shorter, longer]).axes[0]).items()
    assert label == "qt-tdm (2 seeds)" and list(y) == [2.0, 3.0]


def test_an_agent_split_into_several_curves_keeps_its_colour_and_no_other_takes_it(
        tmp_path, close_figures):
    """Two qt-tdm runs of other settings beside a qt run: the qt-tdm curves share qt-tdm's colour
    and differ by line style; the qt curve's colour is neither's (matplotlib's default cycle
    gave the first split curve qt's colour)."""
    evals = [(0, 500, 1.0, 0), (0, 1000, 2.0, 0)]
    a = make_run(tmp_path, "a", evals=evals, sections={"planner": {"horizon": 3}})
    h9 = make_run(tmp_path, "h9", evals=evals, sections={"planner": {"horizon": 9}})
    q = make_run(tmp_path, "q", agent="qt", evals=evals)
    drawn = curves(plot.figure([a, h9, q]).axes[0])
    import matplotlib.colors as mc

    colour = {label: mc.to_hex(line.get_color()) for label, (_, _, line) in drawn.items()}
    split = [label for label in drawn if label.startswith("qt-tdm:")]
    assert len(split) == 2 and colour[split[0]] == colour[split[1]]
    assert colour["qt (1 seed)"] != colour[split[0]]
    assert len({drawn[label][2].get_linestyle() for label in split}) == 2


def test_metric_episode_return_plots_training_returns(tmp_path, saved, close_figures):
    d = make_run(tmp_path, "r", evals=[(0, 400, 99.0, 0)],
                 metrics=[(0, 0, 200, 1.0), (0, 1, 200, 3.0), (0, 0, 400, 5.0), (0, 1, 400, 7.0),
                          (1, 0, 200, 4.0), (1, 1, 200, 4.0), (1, 0, 400, 9.0), (1, 1, 400, 9.0)])
    out = str(tmp_path / "f.png")
    assert plot.main([str(d), "--out", out, "--metric", "episode_return"]) == 0
    ax = saved[-1].axes[0]
    ((_, (x, y, _)),) = curves(ax).items()
    # per seed the mean over its envs, then the mean over seeds
    assert list(x) == [200, 400] and list(y) == [3.0, 7.5]
    assert "training" in ax.get_ylabel()
    # the default stays the evaluation metric
    ((_, (x, y, _)),) = curves(plot.figure([d]).axes[0]).items()
    assert list(x) == [400] and list(y) == [99.0]


def test_metaworld_default_is_success_rate_in_percent(tmp_path, close_figures):
    d = make_run(tmp_path, "mw", task="mw-hammer",
                 evals=[(0, 400, 50.0, 0.5), (0, 800, 60.0, 1.0)])
    ax = plot.figure([d]).axes[0]
    ((_, (x, y, _)),) = curves(ax).items()
    assert list(y) == [50.0, 100.0] and "success" in ax.get_ylabel()
    flat = plot.figure([make_run(tmp_path, "mw0", task="mw-hammer", evals=[(0, 400, 5.0, 0.0)])])
    assert flat.axes[0].get_ylim() == (-3, 103)  # a lone 0% on the 0-100 scale, not 0 +- 0.04


def test_unknown_metric_is_a_clear_error(tmp_path, capsys):
    d = make_run(tmp_path, "r", evals=[(0, 400, 1.0, 0)])
    assert plot.main([str(d), "--out", str(tmp_path / "f.png"), "--metric", "reward"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: invalid --metric 'reward'")
    assert "episode_return" in err[0] and "return_mean" in err[0]
    assert not (tmp_path / "f.png").exists()


def test_nothing_to_plot_is_an_error(tmp_path, capsys):
    d = make_run(tmp_path, "empty")  # eval.csv with its header only: no evaluation yet
    out = tmp_path / "f.png"
    assert plot.main([str(d), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: nothing to plot")
    assert not out.exists()


def test_a_run_without_values_is_left_out_with_a_warning(tmp_path, capsys):
    a = make_run(tmp_path, "a", evals=[(0, 400, 1.0, 0), (0, 800, 2.0, 0)])
    b = make_run(tmp_path, "b")
    assert plot.main([str(a), str(b), "--out", str(tmp_path / "f.png")]) == 0
    assert f"warning: {b} has no return_mean values yet" in capsys.readouterr().err
    assert (tmp_path / "f.png").stat().st_size > 0


def test_a_run_still_compiling_is_left_out_with_a_warning(tmp_path, capsys):
    """train writes config.json before it compiles and its CSVs after: such a run has no
    eval.csv yet, which must not keep the other runs from being drawn."""
    a = make_run(tmp_path, "a", evals=[(0, 400, 1.0, 0), (0, 800, 2.0, 0)])
    b = make_run(tmp_path, "b")
    (b / "eval.csv").unlink()
    (b / "metrics.csv").unlink()
    assert plot.main([str(a), str(b), "--out", str(tmp_path / "f.png")]) == 0
    assert f"warning: {b} has no return_mean values yet" in capsys.readouterr().err
    assert (tmp_path / "f.png").stat().st_size > 0


def test_unwritable_out_is_a_clean_error(tmp_path, capsys):
    d = make_run(tmp_path, "r", evals=[(0, 400, 1.0, 0), (0, 800, 2.0, 0)])
    (tmp_path / "a-file").write_text("x")
    # a parent that cannot be created (a file is in the way): fails for root as well
    assert plot.main([str(d), "--out", str(tmp_path / "a-file" / "fig.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: cannot write --out {tmp_path / 'a-file' / 'fig.png'}: "
                   f"{tmp_path / 'a-file'} is a file, not a folder"]
    # ... and deeper below it (mkdir says "Not a directory" there)
    assert plot.main([str(d), "--out", str(tmp_path / "a-file" / "sub" / "fig.png")]) == 2
    assert capsys.readouterr().err.strip().endswith(f"{tmp_path / 'a-file'} is a file, not a folder")
    if os.geteuid() != 0:  # root writes into read-only folders
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        try:
            assert plot.main([str(d), "--out", str(ro / "fig.png")]) == 2
            assert "error: cannot write --out" in capsys.readouterr().err
        finally:
            ro.chmod(0o755)
    assert plot.main([str(d), "--out", str(tmp_path / "fig.nope")]) == 2
    assert "accepted file types are" in capsys.readouterr().err


def test_relative_paths(tmp_path, monkeypatch, capsys):
    make_run(tmp_path, "runs/r", evals=[(0, 400, 1.0, 0), (0, 800, 2.0, 0)])
    monkeypatch.chdir(tmp_path)
    assert plot.main(["runs/r", "--out", "figs/fig.png"]) == 0
    assert (tmp_path / "figs" / "fig.png").stat().st_size > 0
    assert not list((tmp_path / "figs").glob(".*"))  # no temporary file left behind


def test_home_relative_run_paths(tmp_path, monkeypatch):
    """A quoted "~/runs/r" reaches plot unexpanded by the shell, as --out and train's paths do."""
    make_run(tmp_path, "runs/r", evals=[(0, 400, 1.0, 0), (0, 800, 2.0, 0)])
    monkeypatch.setenv("HOME", str(tmp_path))
    assert plot.main(["~/runs/r", "--out", "~/fig.png"]) == 0
    assert (tmp_path / "fig.png").stat().st_size > 0


def test_a_model_metric_of_an_agent_without_that_model_says_so(tmp_path, capsys):
    rows = [(0, 0, 100, 1.0), (0, 0, 200, 2.0)]  # tdm_loss and qt_loss left empty
    qt_run = make_run(tmp_path, "qt", agent="qt", metrics=rows)
    young = make_run(tmp_path, "young", metrics=rows)
    assert plot.main([str(qt_run), str(young), "--out", str(tmp_path / "f.png"),
                      "--metric", "tdm_loss"]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert f"{qt_run} has no tdm_loss values (its 'qt' agent trains no TDM)" in err
    assert f"{young} has no tdm_loss values yet" in err


def test_a_folder_of_runs_names_where_they_are(tmp_path, capsys):
    """`plot runs/study` (a study's OUT) is not a run: the error names the runs three levels
    down and the pattern that names them all."""
    study = tmp_path / "study"
    for task in ("walker-walk", "cheetah-run"):
        make_run(study, f"{task}/qt-tdm/run", task=task, evals=[(0, 400, 1.0, 0)])
    assert plot.main([str(study), "--out", str(tmp_path / "f.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {study} is not a run directory"), err
    assert f"{study}/cheetah-run/qt-tdm/run, {study}/walker-walk/qt-tdm/run" in err[0]
    assert err[0].endswith(f", e.g. as {study}/*/*/run"), err[0]
    assert not (tmp_path / "f.png").exists()


def test_runs_of_a_study_draw_their_tasks_random_reference(tmp_path, saved):
    """A run at OUT/<task>/<agent>/run draws OUT/<task>/random.json's mean in the panel's metric
    (returns as they are; MetaWorld successes in percent); a run outside a study draws none."""
    study = tmp_path / "study"
    cheetah = make_run(study, "cheetah-run/qt-tdm/run", evals=[(0, 400, 30.0, 0), (0, 800, 40, 0)])
    hammer = make_run(study, "mw-hammer/qt-tdm/run", task="mw-hammer",
                      evals=[(0, 400, 0.0, 0.5), (0, 800, 1.0, 1.0)])
    (study / "cheetah-run" / "random.json").write_text(json.dumps(
        {"returns": [10.0, 20.0, 36.0], "successes": [0, 0, 0], "episodes": 3}))
    (study / "mw-hammer" / "random.json").write_text(json.dumps(
        {"returns": [5.0] * 4, "successes": [0, 1, 0, 0], "episodes": 4}))
    alone = make_run(tmp_path, "reacher", task="reacher-easy", evals=[(0, 400, 1.0, 0)])
    assert plot.main([str(cheetah), str(hammer), str(alone), "--out",
                      str(tmp_path / "f.png")]) == 0
    panels = {ax.get_title(): curves(ax) for ax in saved[-1].axes if ax.get_title()}
    assert np.allclose(panels["cheetah-run"]["random actions (3 episodes)"][1], 22.0)
    assert np.allclose(panels["mw-hammer"]["random actions (4 episodes)"][1], 25.0)
    assert not any(k.startswith("random") for k in panels["reacher-easy"])


def test_an_empty_or_ragged_log_is_named_or_plotted_not_a_traceback(tmp_path, capsys, saved):
    """A 0-byte eval.csv (a run stopped between creating its log and writing the header) has no
    values yet, as a missing one: the other runs are drawn (it stopped the whole figure with "no
    return_mean column"); a 0-byte metrics.csv, or one with a row longer than its header, does
    not stop the return_mean figure."""
    empty = make_run(tmp_path, "empty")
    (empty / "eval.csv").write_text("")
    other = make_run(tmp_path, "other", evals=[(0, 400, 1.0, 0)])
    assert plot.main([str(other), str(empty), "--out", str(tmp_path / "f.png")]) == 0
    assert f"warning: {empty} has no return_mean values yet" in capsys.readouterr().err
    for name, text in (("no-metrics", ""), ("ragged", None)):
        d = make_run(tmp_path, name, evals=[(0, 400, 1.0, 0), (0, 800, 2.0, 0)],
                     metrics=[(0, 0, 400, 3.0)])
        metrics = d / "metrics.csv"
        metrics.write_text(text if text is not None else
                           metrics.read_text() + "0,3,0,800,4.0,0.0,0,extra,fields\n")
        assert plot.main([str(d), "--out", str(tmp_path / f"{name}.png")]) == 0, name
        assert np.allclose(curves(saved[-1].axes[0])["qt-tdm (1 seed)"][1], [1.0, 2.0])


def test_a_random_reference_of_another_env_or_task_or_a_broken_one_is_not_drawn(
        tmp_path, monkeypatch, capsys, saved):
    study = tmp_path / "study"
    runs = {agent: make_run(study, f"cheetah-run/{agent}/run", agent=agent,
                            evals=[(0, 400, 30.0, 0), (0, 800, 40, 0)])
            for agent in ("qt-tdm", "tdm")}
    ref = study / "cheetah-run" / "random.json"

    def lines(*run_dirs):
        assert plot.main([*map(str, run_dirs), "--out", str(tmp_path / "f.png")]) == 0
        return {k: v[1][0] for k, v in curves(saved[-1].axes[0]).items() if "random" in k}

    good = {"task": "cheetah-run", "returns": [10.0, 20.0], "env": {"workers": 4}}
    ref.write_text(json.dumps(good))  # workers do not change the episodes
    assert lines(*runs.values()) == {"random actions (2 episodes)": 15.0}
    monkeypatch.chdir(runs["tdm"].parent)  # a relative path from inside the study
    assert lines("run") == {"random actions (2 episodes)": 15.0}
    ref.write_text(json.dumps(dict(good, task="walker-walk")))
    assert lines(*runs.values()) == {}
    ref.write_text(json.dumps(dict(good, env={"reward_scale": 2.0})))
    assert lines(*runs.values()) == {}
    capsys.readouterr()
    for broken in ({"returns": 5.0}, {"returns": []}, {"returns": ["a"]}, [1, 2]):
        ref.write_text(json.dumps(broken))
        assert lines(*runs.values()) == {}, broken
        warnings = [ln for ln in capsys.readouterr().err.splitlines() if "random" in ln]
        assert len(warnings) == 1 and f"{ref} is not a random reference" in warnings[0]


def test_the_pattern_given_for_a_folder_of_runs_names_the_runs_alone(tmp_path, capsys):
    study = tmp_path / "study"
    run = make_run(study, "cheetah-run/qt-tdm/run", evals=[(0, 400, 1.0, 0)])
    (run.parent / "study.json").write_text("{}")  # beside the run, as a study writes it
    assert plot.main([str(run.parent), "--out", str(tmp_path / "f.png")]) == 2
    assert capsys.readouterr().err.strip().endswith(f"; give the run below it: {run}")
    other = make_run(study, "walker-walk/qt-tdm/run", task="walker-walk")
    (study / "reacher-easy" / "qt-tdm" / "run").mkdir(parents=True)  # failed: no config.json
    assert plot.main([str(study), "--out", str(tmp_path / "f.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith(f"(2: {run}, {other})") and "e.g. as" not in err, err
    assert plot.main([str(tmp_path / "nope"), "--out", str(tmp_path / "f.png")]) == 2
    assert capsys.readouterr().err.strip() == (f"error: {tmp_path / 'nope'} does not exist: give "
                                               "run directories (from experiments.train)")


def test_a_torn_or_short_row_is_no_value(tmp_path, capsys, saved):
    """A last line cut short without its newline (a write interrupted) is left out, as a resume
    drops it: its first digit was drawn as seed 1's return (2.0 for 225.2). A short row inside
    the log is an error naming its line, not a value read from the wrong column."""
    d = make_run(tmp_path, "torn", evals=[(0, 400, 1.0, 0), (1, 400, 3.0, 0), (0, 800, 5.0, 0)])
    (d / "eval.csv").write_text((d / "eval.csv").read_text() + "1,7,800,2")
    assert plot.main([str(d), "--out", str(tmp_path / "f.png")]) == 0
    # seed 1 has not reached 800, so the seeds' curves are drawn each on its own steps
    drawn = {label.rsplit(" ", 1)[-1]: c[:2] for label, c in curves(saved[-1].axes[0]).items()}
    assert list(drawn["1"][0]) == [400] and np.allclose(drawn["1"][1], [3.0]), drawn
    assert list(drawn["0"][0]) == [400, 800] and np.allclose(drawn["0"][1], [1.0, 5.0])
    (d / "eval.csv").write_text((d / "eval.csv").read_text() + "\n")  # now a whole short row
    assert plot.main([str(d), "--out", str(tmp_path / "g.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {d / 'eval.csv'}, line 5: 4 fields under a header of 6: not a row "
                   "of a run's log"], err


def test_env_step_ticks_read_as_thousands_and_millions(tmp_path, close_figures):
    d = make_run(tmp_path, "long", evals=[(0, s, 1.0, 0) for s in range(20_000, 140_001, 20_000)])
    fig = plot.figure([d])
    fig.canvas.draw()
    labels = [t.get_text() for t in fig.axes[0].get_xticklabels() if t.get_text()]
    assert "20K" in labels and "100K" in labels and all(len(t) <= 5 for t in labels), labels
    assert [plot.steps_label(x) for x in (0, 500, 1500, 250_000, 1_000_000, 2_500_000)] == [
        "0", "500", "1.5K", "250K", "1M", "2.5M"]
