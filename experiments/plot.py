"""Learning curves in the style of the paper's Fig. 3 from one or more run directories.

    python -m experiments.plot runs/walker-qttdm runs/walker-tdm runs/hammer-qttdm --out fig.png

One panel per task, one line per agent: the mean over seeds of the evaluation metric (episode
return for DMC, success rate in % for MetaWorld) against env steps, with a band of one standard
deviation over seeds. Runs of the same task and agent are pooled.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np


def load_run(path: Path):
    """(task, agent, {seed: [(env_step, value)]}) of one run directory."""
    cfg_path, eval_path = path / "config.json", path / "eval.csv"
    if not cfg_path.is_file() or not eval_path.is_file():
        raise ValueError(f"{path} is not a run directory: it needs config.json and eval.csv")
    config = json.loads(cfg_path.read_text())["config"]
    task, agent = config["task"], config["agent"]["kind"]
    metric = "success_rate" if task.startswith("mw-") else "return_mean"
    scale = 100.0 if metric == "success_rate" else 1.0
    curves: dict[int, list[tuple[int, float]]] = defaultdict(list)
    with open(eval_path, newline="") as f:
        for row in csv.DictReader(f):
            if row[metric] != "":
                curves[int(row["seed"])].append((int(row["env_step"]), scale * float(row[metric])))
    return task, agent, dict(curves)


def aggregate(curves: dict[int, list[tuple[int, float]]]):
    """Mean and std over seeds at the env steps that every seed reached."""
    by_step: dict[int, list[float]] = defaultdict(list)
    for points in curves.values():
        for step, v in points:
            by_step[step].append(v)
    n = len(curves)
    steps = sorted(s for s, vs in by_step.items() if len(vs) == n)
    mean = np.array([np.mean(by_step[s]) for s in steps])
    std = np.array([np.std(by_step[s]) for s in steps])
    return np.array(steps), mean, std


def plot(run_dirs: list[Path], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, dict[str, dict]] = defaultdict(lambda: defaultdict(dict))
    for d in run_dirs:
        task, agent, curves = load_run(d)
        pooled = groups[task][agent]
        for seed, pts in curves.items():
            pooled[(str(d), seed)] = pts
    tasks = sorted(groups)
    cols = min(3, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        for agent in sorted(groups[task]):
            steps, mean, std = aggregate(groups[task][agent])
            if len(steps) == 0:
                continue
            (line,) = ax.plot(steps, mean, label=f"{agent} ({len(groups[task][agent])} seeds)")
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("env steps")
        ax.set_ylabel("success (%)" if task.startswith("mw-") else "episode return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.plot", description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories (from experiments.train)")
    p.add_argument("--out", type=Path, required=True, help="image file (png, pdf, svg)")
    args = p.parse_args(argv)
    try:
        plot(args.runs, args.out)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
