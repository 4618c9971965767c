"""The files of a run directory: config.json, metrics.csv, eval.csv and TensorBoard events.

CSV rows are appended as whole lines and flushed to disk at each chunk boundary; a resumed run
first cuts each CSV back to the rows of the iterations its checkpoint holds, so an interrupted
and resumed run ends with exactly the rows of an uninterrupted one.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from experiments import replacing
from qttdm_jax.config import ExperimentConfig
from qttdm_jax.update import COUNTS, METRIC_COLUMNS

# per episode (one per env), then per iteration (the learning step's, named in update.py)
EPISODE_COLUMNS = ("episode_return", "success", "physics_errors")
KEY_COLUMNS = ("seed", "iteration", "env", "env_step")  # where a row belongs, not a measurement
METRICS_COLUMNS = KEY_COLUMNS + EPISODE_COLUMNS + tuple(METRIC_COLUMNS.values())
EVAL_COLUMNS = ("seed", "iteration", "env_step", "return_mean", "return_std", "success_rate")


def _write_atomic(path: Path, text: str) -> None:
    with replacing(path) as tmp, open(tmp, "w", newline="") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def write_json_atomic(path: Path | str, obj: Any) -> None:
    _write_atomic(Path(path), json.dumps(obj, indent=2, sort_keys=True))


def read_run_config(out: Path) -> tuple[dict, Any, list[int]]:
    """(config.json as saved, its ExperimentConfig, its seeds) of run directory `out`; ValueError
    naming the file when it is missing or not a run's config."""
    path = Path(out) / "config.json"
    if not Path(out).exists():
        raise ValueError(f"{out} does not exist: give a run directory (from experiments.train)")
    if not path.is_file():
        raise ValueError(f"{out} is not a run directory: {path} does not exist"
                         + runs_below(Path(out), one=True))
    try:
        saved = json.loads(path.read_text())
        config = ExperimentConfig.from_dict(saved["config"])
        seeds = [int(s) for s in saved["seeds"]]
    except (OSError, AttributeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path} is not a run's config ({type(e).__name__}: {e})") from None
    if not seeds:
        raise ValueError(f"{path} lists no seeds")
    return saved, config, seeds


def runs_below(path: Path, one: bool = False) -> str:
    """Where the runs are when `path` holds them deeper (a study's OUT/<task>/<agent>/run), for
    an error about `path`: to give the one a command takes (`one`), or to pass them all."""
    for depth in (1, 2, 3):
        pattern = "/".join(["*"] * depth)
        found = sorted(c.parent for c in path.glob(f"{pattern}/config.json"))
        if not found:
            continue
        if len(found) == 1:
            return f"; give the run below it: {found[0]}"
        if len({f.name for f in found}) == 1:  # a study's */*/run, not its logs beside
            pattern = "/".join(["*"] * (depth - 1) + [found[0].name])
        names = ", ".join(str(f) for f in found[:3]) + (", ..." if len(found) > 3 else "")
        if one:
            return f"; give one of the runs below it ({len(found)}: {names})"
        # a pattern only when it names these runs alone (a failed run has no config.json)
        named = sorted(path.glob(pattern)) == found
        return (f"; pass the runs below it ({len(found)}: {names})"
                + (f", e.g. as {path}/{pattern}" if named else ""))
    return ""


def format_table(rows: list[dict[str, Any]], columns: Iterable[str]) -> str:
    """A ` | `-separated table of `columns` (floats to 4 significant digits, "-" where absent)."""
    columns = tuple(columns)
    lines = [" | ".join(columns)]
    for r in rows:
        lines.append(" | ".join(f"{r[c]:.4g}" if isinstance(r.get(c), float) else str(r.get(c, "-"))
                                for c in columns))
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    if isinstance(v, (float, np.floating)):
        return "" if math.isnan(v) else repr(float(v))
    return str(int(v)) if isinstance(v, (bool, np.bool_, np.integer)) else str(v)


def check_columns(path: Path, columns: Iterable[str]) -> None:
    """ValueError naming `path` if its header is not `columns` (an empty file passes)."""
    with open(path, newline="") as f:
        first = f.readline().rstrip("\n")
    want = ",".join(columns)
    if first and first != want:
        raise ValueError(f"{path} has columns {first!r}, but this version of qttdm-jax writes "
                         f"{want!r}")


def _whole_lines(path: Path) -> list[str]:
    """The lines of a log that end in their newline: the last element of the split is "" after
    a final newline, or a torn line without one (a write cut short), left out either way."""
    with open(path, newline="") as f:
        return f.read().split("\n")[:-1]


def read_log(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """A log as `CsvLog` writes it: its columns and its whole rows, ([], []) for an empty file.
    A last line without its newline (a write cut short) is left out, as a resume drops it; any
    other row of the wrong length is a ValueError naming its line."""
    lines = _whole_lines(path)
    if not lines:
        return [], []
    header, *body = csv.reader(lines)
    for n, fields in enumerate(body, start=2):
        if len(fields) != len(header):
            raise ValueError(f"{path}, line {n}: {len(fields)} fields under a header of "
                             f"{len(header)}: not a row of a run's log")
    return header, [dict(zip(header, fields)) for fields in body]


class CsvLog:
    """An append-only CSV whose rows carry an `iteration` column."""

    def __init__(self, path: Path, columns: Iterable[str]):
        self.path, self.columns = Path(path), tuple(columns)
        if not self.path.exists():
            with open(self.path, "w", newline="") as f:
                f.write(",".join(self.columns) + "\n")
        self._f = open(self.path, "a", newline="")

    def truncate_to(self, iterations: int, among: Iterable[int] | None = None
                    ) -> tuple[int, list[dict[str, str]]]:
        """Keep only whole rows of iterations < `iterations` (a torn last line is dropped too),
        and, if given, `among` them; returns how many rows are kept, and the rows of iterations
        < `iterations` that `among` left out."""
        self._f.close()
        lines = _whole_lines(self.path)
        check_columns(self.path, self.columns)
        header = ",".join(self.columns)
        col = self.columns.index("iteration")
        among = None if among is None else set(among)
        keep, left_out = [], []
        for ln in lines[1:]:
            fields = ln.split(",")
            if len(fields) == len(self.columns) and int(fields[col]) < iterations:
                if among is None or int(fields[col]) in among:
                    keep.append(ln)
                else:
                    left_out.append(dict(zip(self.columns, fields)))
        _write_atomic(self.path, "\n".join([header] + keep) + "\n")
        self._f = open(self.path, "a", newline="")
        return len(keep), left_out

    def append(self, rows: Iterable[dict[str, Any]]) -> None:
        """Append whole rows and flush them to disk."""
        w = csv.writer(self._f, lineterminator="\n")
        for r in rows:
            w.writerow([_fmt(r[c]) for c in self.columns])
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


def rows_from_metrics(metrics: dict[str, np.ndarray], seeds: list[int]) -> list[dict[str, Any]]:
    """Host copies of one chunk's iteration metrics ([S, num, ...] leaves) -> metrics.csv rows."""
    S, num = metrics["iteration"].shape[:2]
    E = metrics["episode_return"].shape[-1]
    rows = []
    for si in range(S):
        for j in range(num):
            for e in range(E):
                rows.append(dict(
                    seed=seeds[si], iteration=int(metrics["iteration"][si, j]), env=e,
                    env_step=int(metrics["env_step"][si, j]),
                    episode_return=float(metrics["episode_return"][si, j, e]),
                    success=float(metrics["success"][si, j, e]),
                    physics_errors=int(metrics["physics_errors"][si, j, e]),
                    **{col: (int if k in COUNTS else float)(metrics[k][si, j])
                       for k, col in METRIC_COLUMNS.items()}))
    return rows


def rows_from_eval(ev: dict[str, np.ndarray], seeds: list[int]) -> list[dict[str, Any]]:
    """Host copies of one evaluation's metrics ([S] leaves) -> eval.csv rows."""
    return [dict(seed=seeds[si], iteration=int(ev["iteration"][si]),
                 env_step=int(ev["env_step"][si]),
                 return_mean=float(ev["eval_return_mean"][si]),
                 return_std=float(ev["eval_return_std"][si]),
                 success_rate=float(ev["eval_success"][si])) for si in range(len(seeds))]


def _number(text: str) -> float | int:
    if text == "":
        return math.nan
    f = float(text)
    return int(f) if f.is_integer() and "." not in text and "e" not in text else f


class TensorBoard:
    """One event directory per seed under `<out>/tb/seed_<s>`."""

    def __init__(self, out: Path, seeds: list[int]):
        self.out, self.seeds = Path(out), list(seeds)
        self._open()

    def _open(self) -> None:
        from tensorboardX import SummaryWriter

        self.writers = {s: SummaryWriter(str(self.out / "tb" / f"seed_{s}")) for s in self.seeds}

    def rebuild(self, metrics_csv: Path, eval_csv: Path) -> None:
        """Replace the event files by the points of the CSVs (after a resume cut them back), so
        that each (tag, step) is written once."""
        for s, w in self.writers.items():
            w.close()
            for f in (self.out / "tb" / f"seed_{s}").glob("events.out.tfevents.*"):
                f.unlink()
        self._open()

        def read(path):
            return [{k: _number(v) for k, v in r.items()} for r in read_log(path)[1]]
        self.write(read(metrics_csv), read(eval_csv))

    def write(self, rows: list[dict[str, Any]], evals: list[dict[str, Any]]) -> None:
        """One point per (seed, tag, env step): an iteration's rows (one per env) give the mean
        of their episodes' columns and the update metrics they share."""
        iterations: dict[tuple, list[dict[str, Any]]] = {}
        for r in rows:
            iterations.setdefault((r["seed"], r["env_step"]), []).append(r)
        for (seed, step), envs in iterations.items():
            points = {k: np.mean([r[k] for r in envs]) for k in EPISODE_COLUMNS}
            points.update({k: envs[0][k] for k in METRIC_COLUMNS.values()})
            for k, v in points.items():
                if not math.isnan(v):
                    self.writers[seed].add_scalar(f"train/{k}", v, step)
        for r in evals:
            w, step = self.writers[r["seed"]], r["env_step"]
            w.add_scalar("eval/return_mean", r["return_mean"], step)
            w.add_scalar("eval/success_rate", r["success_rate"], step)
        for w in self.writers.values():
            w.flush()

    def close(self) -> None:
        for w in self.writers.values():
            w.close()
