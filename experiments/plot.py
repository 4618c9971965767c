"""Learning curves in the style of the paper's Fig. 3 from one or more run directories.

    python -m experiments.plot runs/walker-qttdm runs/walker-tdm runs/hammer-qttdm --out fig.png
    python -m experiments.plot runs/walker-qttdm --metric episode_return --out train.png

One panel per task, one line per agent: the mean over seeds of a metric (an eval.csv column, or
a metrics.csv one for the training episodes, several envs per seed averaged per env step) against
env steps, with a band of one standard deviation over seeds.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments import (Parser, check_output, fail, inform, reference, replacing, run_main,
                         steps_label)
from experiments.runlog import (EVAL_COLUMNS, KEY_COLUMNS, METRICS_COLUMNS, read_log,
                                runs_below)
from qttdm_jax.config import AGENT_KINDS, METAWORLD_TASKS, RESUMABLE, current, flat
from qttdm_jax.update import MODEL_OF

EVAL_METRICS = tuple(c for c in EVAL_COLUMNS if c not in KEY_COLUMNS)
TRAIN_METRICS = tuple(c for c in METRICS_COLUMNS if c not in KEY_COLUMNS)
METRICS = EVAL_METRICS + TRAIN_METRICS
_PERCENT = ("success_rate", "success")
_LABELS = {"return_mean": "episode return", "return_std": "std of the episode return",
           "success_rate": "success (%)", "episode_return": "training episode return",
           "success": "training success (%)"}


def default_metric(task: str) -> str:
    return "success_rate" if task in METAWORLD_TASKS else "return_mean"


def check_metric(metric: str | None) -> None:
    if metric is not None and metric not in METRICS:
        raise ValueError(f"invalid --metric {metric!r}: accepted values are "
                         f"{', '.join(METRICS)} (default: return_mean for DMC tasks, "
                         "success_rate for MetaWorld)")


@dataclass
class Run:
    path: Path
    task: str
    agent: str
    metric: str
    curves: dict[int, list[tuple[int, float]]]  # seed -> [(env_step, value)], steps ascending
    setting: str  # the config but for the budget and env.workers: runs pool only if equal
    logs: dict[int, int]  # seed -> hash of its rows in both logs
    env: dict  # its env overrides but workers (a random.json's)


def _read_log(table: Path) -> tuple[list[str], list[dict]] | None:
    """A log's columns and rows; None when the run has not written it yet (still compiling, or
    stopped before its first rows: no file, or an empty one)."""
    try:
        return read_log(table) if table.stat().st_size else None
    except FileNotFoundError:
        return None
    except OSError as e:
        raise ValueError(f"cannot read {table}: {e.strerror or e}") from None
    except (csv.Error, UnicodeDecodeError) as e:
        raise ValueError(f"{table} is not a run's log ({type(e).__name__}: {e})") from None


def _seed_logs(logs: dict[str, tuple | None]) -> dict[int, int]:
    """Each seed's rows of both logs, hashed: equal only for one seed's copies."""
    rows: dict[int, list] = defaultdict(list)
    for table, log in logs.items():
        for row in log[1] if log else ():
            rows[row.get("seed")].append((table, tuple(row.items())))
    # repr: one hashable text of the rows
    return {int(seed): hash(repr(r)) for seed, r in rows.items() if str(seed).isdigit()}


def load_run(path: Path, metric: str | None = None) -> Run:
    """One run directory's curves of `metric` (None: the task's default)."""
    path = Path(path)
    cfg_path = path / "config.json"
    if not path.exists():
        raise ValueError(f"{path} does not exist: give run directories (from experiments.train)")
    if not cfg_path.is_file():
        raise ValueError(f"{path} is not a run directory: it has no config.json"
                         + runs_below(path))
    try:
        config = json.loads(cfg_path.read_text())["config"]
        task, agent = config["task"], config["agent"]["kind"]
        env = reference.episodes_env({k: v for k, v in (config.get("env") or {}).items()
                                      if v is not None})
        setting = json.dumps({k: v for k, v in current(flat(config)).items()
                              if k not in RESUMABLE}, sort_keys=True)
    except (OSError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{cfg_path} is not a run's config ({type(e).__name__}: {e})") from None
    metric = metric or default_metric(task)
    table = path / ("eval.csv" if metric in EVAL_METRICS else "metrics.csv")
    logs = {}
    for name in ("eval.csv", "metrics.csv"):
        try:
            logs[name] = _read_log(path / name)
        except ValueError:  # a broken row: an error in the log plotted, else only unhashed
            if name == table.name:
                raise
            logs[name] = None
    if logs[table.name] is None:
        return Run(path, task, agent, metric, {}, setting, {}, env)
    columns, rows = logs[table.name]
    if metric not in columns:
        raise ValueError(f"{table} has no {metric} column")
    scale = 100.0 if metric in _PERCENT else 1.0
    values: dict[int, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for n, row in enumerate(rows, start=2):
        text = row.get(metric) or ""
        if text == "":
            continue
        try:
            v, seed, step = float(text), int(row["seed"]), int(row["env_step"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{table}, line {n}: not a row of a run's log") from None
        if math.isfinite(v):
            values[seed][step].append(scale * v)
    # several envs per seed (metrics.csv): their mean per env step
    curves = {seed: [(step, float(np.mean(vs))) for step, vs in sorted(by_step.items())]
              for seed, by_step in values.items()}
    return Run(path, task, agent, metric, curves, setting, _seed_logs(logs), env)


def aggregate(curves: dict):
    """(steps, mean, std) over the seeds of `curves` at the env steps that every seed reached."""
    by_step: dict[int, list[float]] = defaultdict(list)
    for points in curves.values():
        for step, v in points:
            by_step[step].append(v)
    n = len(curves)
    steps = sorted(s for s, vs in by_step.items() if len(vs) == n)
    mean = np.array([np.mean(by_step[s]) for s in steps])
    std = np.array([np.std(by_step[s]) for s in steps])
    return np.array(steps), mean, std


def _steps(points) -> tuple[int, ...]:
    return tuple(s for s, _ in points)


def _seeds(n: int) -> str:
    return f"{n} seed" + ("s" if n != 1 else "")


_STYLES, _MARKERS = ("-", "--", ":", "-."), "osD^v<>"


def group_curves(runs: list[Run]) -> list[tuple[str, dict]]:
    """[(label, {seed key: points})] for the runs of one task and agent: pooled when every run has
    the same setting and every seed the same steps, else one entry per run (per seed within a
    run whose seeds' steps differ), so that no curve averages two settings or loses points to
    another's steps."""
    agent = runs[0].agent
    steps = {_steps(p) for r in runs for p in r.curves.values()}
    if len(steps) == 1 and len({r.setting for r in runs}) == 1:
        pooled = _pool_seeds(runs)
        return [(f"{agent} ({_seeds(len(pooled))})", pooled)]
    out = []
    for r in runs:
        if len({_steps(p) for p in r.curves.values()}) == 1:
            out.append((f"{agent}: {r.path} ({_seeds(len(r.curves))})", dict(r.curves)))
        else:
            out += [(f"{agent}: {r.path} seed {s}", {s: p}) for s, p in sorted(r.curves.items())]
    return out


def _pool_seeds(runs: list[Run]) -> dict:
    """The seeds of runs of one setting: a seed whose whole log another run already holds (a
    copy, a finished twin of a resumed run) counts once; a seed id held with other values
    (another code version?) is kept, and both cases are said."""
    pooled: dict[tuple[int, int], list] = {}
    logs: dict[tuple[int, int], int | None] = {}  # the same keys: each pooled seed's logs
    for r in runs:
        copies, others = [], []
        for s, pts in r.curves.items():
            same_id = [k for k in pooled if k[0] == s]
            if any(logs[k] == r.logs.get(s) for k in same_id):  # its curve, too, is a copy
                copies.append(s)
                continue
            if same_id:
                others.append(s)
            pooled[(s, len(same_id))], logs[(s, len(same_id))] = pts, r.logs.get(s)
        if copies:
            inform(f"warning: {r.path} repeats the logs of seed(s) {_ids(copies)} that another "
                   f"run named holds: each counts once")
        if others:
            inform(f"warning: {r.path} and another run of its setting both hold seed(s) "
                   f"{_ids(others)}, with other values: both kept (runs pooled as one experiment "
                   f"take distinct seeds: --seed-offset)")
    return pooled


def _ids(seeds: list[int]) -> str:
    return ", ".join(map(str, sorted(seeds)))


def _why_empty(r: Run) -> str:
    model = MODEL_OF.get(r.metric)  # these metrics' log columns are their names
    if model is None or dict(zip(("tdm", "qt"), AGENT_KINDS[r.agent]))[model]:
        return "yet"
    return f"(its {r.agent!r} agent trains no {model.upper()})"


def _random_reference(run: Run, warned: set) -> tuple[Path, float, int] | None:
    """A study's random-actions reference for a run of it (OUT/<task>/<agent>/run beside
    OUT/<task>/random.json, of the run's task and env), in the run's metric: (its file, mean,
    episodes); None elsewhere. A file that is no reference is named once (`warned`)."""
    ref_path = run.path.resolve().parent.parent / "random.json"
    column = {"return_mean": "returns", "success_rate": "successes"}.get(run.metric)
    if column is None or not ref_path.is_file():
        return None
    try:
        ref = reference.read(ref_path, (column,))
    except ValueError as e:
        if ref_path not in warned:
            warned.add(ref_path)
            inform(f"warning: {e}; left out")
        return None
    values = ref[column]
    if ref["task"] not in (None, run.task) or ref["env"] != run.env:  # another task's or env's
        return None
    return ref_path, float(values.mean()) * (100.0 if run.metric in _PERCENT else 1.0), values.size


def figure(run_dirs: list[Path], metric: str | None = None):
    """The matplotlib Figure of the runs' curves. Raises ValueError when there is nothing to plot.

    Runs without any value of the metric are left out (and named on stderr). Runs of a study
    draw their task's random-actions reference as a dotted line.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    check_metric(metric)
    groups: dict[str, dict[str, list[Run]]] = defaultdict(lambda: defaultdict(list))
    empty = []
    # a run named twice (`runs/a /abs/runs/a`, overlapping globs) would count its seeds twice
    for d in {Path(d).resolve(): d for d in run_dirs}.values():
        run = load_run(d, metric)
        if run.curves:
            groups[run.task][run.agent].append(run)
        else:
            empty.append(run)
    if not groups:
        names = "; ".join(f"{r.path} has no {r.metric} values {_why_empty(r)}" for r in empty)
        raise ValueError(f"nothing to plot: {names}")
    for r in empty:
        inform(f"warning: {r.path} has no {r.metric} values {_why_empty(r)}; left out")
    tasks, warned = sorted(groups), set()
    # one colour per agent in every panel; an agent's curves that do not pool (other settings,
    # other steps) differ by line style, then marker, so they never take another agent's colour
    agents = sorted({a for g in groups.values() for a in g})
    colour = {a: f"C{i}" for i, a in enumerate(agents)}
    cols = min(3, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        for agent in sorted(groups[task]):
            for j, (label, curves) in enumerate(group_curves(groups[task][agent])):
                steps, mean, std = aggregate(curves)
                c, marker = colour[agent], _MARKERS[j % len(_MARKERS)]
                if len(steps) == 1:
                    line = ax.errorbar(steps, mean, yerr=std, fmt=marker, capsize=3, color=c,
                                       label=label).lines[0]
                else:
                    (line,) = ax.plot(steps, mean, color=c, label=label,
                                      linestyle=_STYLES[j % len(_STYLES)],
                                      marker=None if j < len(_STYLES) else marker)
                    ax.fill_between(steps, mean - std, mean + std, color=line.get_color(),
                                    alpha=0.2)
        refs = {r[0]: r for runs in groups[task].values() for run in runs
                if (r := _random_reference(run, warned)) is not None}
        for i, (_, mean, episodes) in enumerate(sorted(refs.values())):
            ax.axhline(mean, color="0.4", linestyle=":", linewidth=1.2,
                       label=None if i else f"random actions ({episodes} episodes)")
        ax.set_title(task)
        ax.set_xlabel("env steps")
        ax.xaxis.set_major_formatter(steps_label)  # plain numbers overran each other from 100K
        shown = metric or default_metric(task)  # load_run's choice: one metric per task
        ax.set_ylabel(_LABELS.get(shown, shown))
        if shown in _PERCENT:  # the whole 0-100 scale, as the paper's panels: a flat 0 reads as 0
            ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.tight_layout()
    return fig


def plot(run_dirs: list[Path], out: Path, metric: str | None = None) -> None:
    """Write the runs' figure to `out` (its folder created), atomically; OSError/ValueError on
    failure."""
    import matplotlib.pyplot as plt

    out = Path(out)
    fig = figure(run_dirs, metric)
    try:
        check_output(out, "--out", image=True)
        with replacing(out) as tmp:
            fig.savefig(tmp, dpi=120, format=out.suffix.lower().lstrip("."))
    finally:
        plt.close(fig)


def main(argv=None) -> int:
    p = Parser(prog="python -m experiments.plot", description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories (from experiments.train)")
    p.add_argument("--out", type=Path, required=True, help="image file (png, pdf, svg, ...)")
    p.add_argument("--metric", help=f"one of {', '.join(METRICS)} (default: return_mean for DMC, "
                                    "success_rate for MetaWorld)")
    args = p.parse_args(argv)
    out = args.out.expanduser()
    try:
        plot([r.expanduser() for r in args.runs], out, args.metric)
    except ValueError as e:
        return fail(e)
    except OSError as e:
        return fail(f"cannot write --out {out}: {e.strerror or e}")
    print(out)
    return 0


if __name__ == "__main__":
    run_main(main)
