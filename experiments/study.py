"""A learning study on a CPU: tasks and agents trained next to random actions, in one table.

    python -m experiments.study --tasks all --agents qt-tdm --preset tiny --seeds 2 --out runs/study
    python -m experiments.study --tasks walker-walk,cheetah-run --agents tdm,qt --out runs/study
    python -m experiments.study --out runs/study --report RESULTS-table.md --figure fig.png

Each (task, agent) is one `python -m experiments.train` subprocess into `OUT/<task>/<agent>/`
(`train.log`; wall-clock and CPU seconds in `study.json`); finished runs are kept and a run
stopped by Ctrl-C continues from its checkpoint, so an interrupted study resumes (with the same
flags: a changed one is refused). A task's random reference is `OUT/<task>/random.json`.
`--report` and `--figure` summarise every run under OUT (with `--tasks none` nothing is trained).
"""

from __future__ import annotations

import collections
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

from experiments import (OutLock, Parser, as_flag, check_output, fail, inform, positive_int,
                         reference, replacing, run_main, set_keys)
from experiments.plot import plot
from experiments.reference import random_reference
from experiments.runlog import read_log, write_json_atomic
from qttdm_jax.config import (AGENTS, METAWORLD_TASKS, RESUMABLE, SIZE_PRESETS, TASKS,
                              ExperimentConfig, make_config, override)
from qttdm_jax.train import make_schedule

# Env steps per task sized to a short CPU run of the `tiny` preset with 2 seeds (BENCHMARKS.md):
# a decision costs the same everywhere, so tasks with less action repeat (walker: 2) get fewer.
BUDGETS = {"walker-walk": 30_000, "cheetah-run": 50_000, "reacher-easy": 50_000,
           **{t: 50_000 for t in METAWORLD_TASKS}}
def _budgets_text() -> str:
    """BUDGETS in words: the exceptions by name, then the most common budget."""
    common = collections.Counter(BUDGETS.values()).most_common(1)[0][0]
    named = [f"{t} {b}" for t, b in BUDGETS.items() if b != common]
    return ", ".join(named + [f"the others {common} env steps"])


# Evaluation for the study: more episodes than `tiny`'s 2, so that a sparse task can be judged.
EVAL = ["train.eval_every=5000", "train.eval_episodes=6"]


def _run_done(run: Path) -> bool:
    info = run / "study.json"
    return info.is_file() and json.loads(info.read_text()).get("rc") == 0


def _finished_runs(out: Path) -> list[Path]:
    """The `task/agent` folders of `out` whose run finished, in order."""
    return [d for d in sorted(out.glob("*/*")) if _run_done(d)]


def _resumable(run_dir: Path) -> bool:
    """Whether the train run in `run_dir` saved a checkpoint to continue from with --resume."""
    from qttdm_jax import checkpoint  # imports orbax: only when a run was interrupted

    return ((run_dir / "config.json").is_file()
            and bool(checkpoint.all_steps(run_dir / "checkpoints")))


def _identity(record: dict) -> dict:
    """`record` without what a resume may change (env.workers: this machine's cores)."""
    out = dict(record)
    if isinstance(out.get("env"), dict):
        out["env"] = {k: v for k, v in out["env"].items() if f"env.{k}" not in RESUMABLE}
    if isinstance(out.get("set"), list):
        out["set"] = [a for a in out["set"] if set_keys([a])[0] not in RESUMABLE]
    return out


def _check_same(path: Path, stored: dict, requested: dict, delete: Path) -> None:
    """ValueError when `path` (a record this study would reuse) was made with other flags.

    study.json files of older studies lack some fields (the --set entries): a missing field is
    unknown and accepted, so that their study directories still resume."""
    stored, requested = _identity(stored), _identity(requested)
    for key, want in requested.items():
        if key in stored and stored[key] != want:
            raise ValueError(f"{path} was made with {key} {stored[key]!r}, but this study asks for "
                             f"{want!r}: use another --out (or delete {delete})")


class Stopped(Exception):
    """A SIGINT/SIGTERM stopped the study while a run trained; the run recorded its rc."""

    def __init__(self, signum: int, record: dict):
        super().__init__(signum, record)
        self.signum, self.record = signum, record


def _wait_forwarding(cmd: list[str], log) -> tuple[int, int | None]:
    """(rc, first signal received) of `cmd` run to its end in its own session.

    A terminal's Ctrl-C then reaches only the study, which passes SIGINT/SIGTERM on and waits:
    the run checkpoints after its chunk (a second signal, 1 s or more later, stops it at once),
    where subprocess.run would kill it 0.25 s after the first signal. A closed terminal's SIGHUP is
    passed on as SIGTERM: the run would otherwise outlive the study, unseen, and a rerun of the
    study would find its directory in use."""
    got, proc = [], None

    def forward(signum, frame):
        got.append(signum)
        if proc is not None:
            proc.send_signal(signal.SIGTERM if signum == signal.SIGHUP else signum)

    # a signal the study was started ignoring (nohup's SIGHUP, a background job's SIGINT) is
    # ignored by its run as well
    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
           if signal.getsignal(s) is not signal.SIG_IGN}
    try:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        if got:  # a signal that came before the child existed
            forward(got.pop(0), None)
        rc = proc.wait()
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
    return rc, (got[0] if got else None)


def train_one(args, out: Path, task: str, agent: str) -> dict:
    """One `experiments.train` subprocess (of a run not yet finished); returns its study.json
    record.

    A run that saved a checkpoint (an interrupted study) is continued with --resume; one without
    is started afresh. Raises Stopped after recording the run when a signal stopped the study.
    """
    run, env_steps = out / task / agent, _budget(args, task)
    resume = _resumable(run / "run")
    cmd = [sys.executable, "-m", "experiments.train", "--task", task, "--agent", agent,
           "--preset", args.preset, "--seeds", str(args.seeds), "--env-steps", str(env_steps),
           "--out", str(run / "run"), "--resume" if resume else "--force", "--no-progress",
           "--no-tensorboard"]
    for item in EVAL + args.set:
        cmd += ["--set", item]
    run.mkdir(parents=True, exist_ok=True)
    # a resumed run's time so far counts in the table's wall-clock and CPU time
    info = run / "study.json"
    before = json.loads(info.read_text()) if resume and info.is_file() else {}
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    print(f"{task} / {agent}: {'resuming' if resume else 'training'} (budget {env_steps} env "
          f"steps; progress in {run / 'train.log'})", flush=True)
    with open(run / "train.log", "a" if resume else "w") as log:
        rc, signum = _wait_forwarding(cmd, log)
    wall = time.perf_counter() - t0 + before.get("wall_s", 0.0)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = ((after.ru_utime - usage.ru_utime) + (after.ru_stime - usage.ru_stime)
           + before.get("cpu_s", 0.0))
    record = {"task": task, "agent": agent, **_request(args, task),
              "rc": rc, "wall_s": wall, "cpu_s": cpu, "load_avg_end": os.getloadavg()[0],
              "command": " ".join(cmd[1:])}
    write_json_atomic(info, record)
    if signum is not None:
        raise Stopped(signum, record)
    return record


def _budget(args, task: str) -> int:
    """The env steps a task's runs train for: --env-steps, else its BUDGETS entry."""
    return args.env_steps or BUDGETS[task]


def _request(args, task: str) -> dict:
    """The fields of study.json that a reused or resumed run must share with the request."""
    return {"preset": args.preset, "seeds": args.seeds, "env_steps": _budget(args, task),
            "set": list(args.set)}


def _final_evals(run_dir: Path) -> tuple[int, list[dict]]:
    """The env step of a run's last evaluation and its rows, one per seed; (0, []) if none."""
    try:
        _, rows = read_log(run_dir / "eval.csv")
    except FileNotFoundError:
        rows = []
    last = max((int(r["env_step"]) for r in rows), default=0)
    return last, sorted((r for r in rows if int(r["env_step"]) == last), key=lambda r: int(r["seed"]))


def _env_overrides(run_dir: Path) -> dict | None:
    """The env overrides (but workers, which do not change the episodes) a run trained with,
    as a reference stores them; None when its config.json does not say."""
    try:
        saved = json.loads((run_dir / "config.json").read_text())["config"]
        return reference.episodes_env(ExperimentConfig.from_dict(saved).env.overrides())
    except (OSError, KeyError, TypeError, ValueError):
        return None


def report(out: Path) -> str:
    """The markdown table of every finished run under `out`."""
    lines = ["| task | agent | env steps | final eval return per seed | success per seed | "
             "random return (mean +- std) | random success | beats random | wall-clock (CPU) |",
             "|---|---|---|---|---|---|---|---|---|"]
    unrun = []  # (task, reference) of the tasks with a reference and no finished run
    for task in TASKS:
        ref_path, mw = out / task / "random.json", task in METAWORLD_TASKS
        ref = None
        if ref_path.is_file():
            try:  # DMC's table gives no success rate: its file needs none
                ref = reference.read(ref_path, reference.COLUMNS if mw else ("returns",))
            except ValueError as e:
                inform(f"warning: {e}; the table gives '?' for its random columns")
            if ref is not None and ref["task"] not in (None, task):
                inform(f"warning: {ref_path} is {ref['task']}'s reference, not {task}'s; the "
                       "table gives '?' for its random columns")
                ref = None
        if ref is not None and not any(_run_done(out / task / a) for a in AGENTS):
            unrun.append((task, ref))
        for agent in AGENTS:
            run = out / task / agent
            if not _run_done(run):
                continue
            rec = json.loads((run / "study.json").read_text())
            step, rows = _final_evals(run / "run")
            if not rows:  # finished, yet its log was emptied or deleted since
                inform(f"warning: {run / 'run' / 'eval.csv'} holds no evaluation; the table "
                       "leaves the run out")
                continue
            env, row_ref = _env_overrides(run / "run"), ref
            if ref is not None and env is not None and env != ref["env"]:
                inform(f"warning: {ref_path} was drawn with env {ref['env']}, but {run} trained "
                       f"with {env}; the table gives '?' for its random columns")
                row_ref = None
            rets = [float(r["return_mean"]) for r in rows]
            succ = [float(r["success_rate"]) for r in rows]
            if row_ref is not None:
                rr = row_ref["returns"]
                rand, rand_s = reference.summary(row_ref)  # "-": DMC's was read without successes
                # a seed beats random when its evaluation mean is above random's mean + 2 std
                beats = sum(x > rr.mean() + 2 * rr.std() for x in rets)
                verdict = f"{beats}/{len(rets)} seeds"
                if mw:
                    rs = row_ref["successes"].mean()
                    verdict += f"; success {sum(s > rs for s in succ)}/{len(succ)}"
            else:
                rand, rand_s, verdict = "?", "?", "?"
            lines.append(
                f"| {task} | {agent} | {step} | {' / '.join(f'{x:.1f}' for x in rets)} | "
                f"{' / '.join(f'{100 * s:.0f}%' for s in succ) if mw else '-'} | {rand} | "
                f"{rand_s} | {verdict} | {rec['wall_s'] / 60:.1f} min ({rec['cpu_s'] / 60:.0f} "
                f"CPU-min) |")
    if len(lines) == 2 and unrun:  # no run to tabulate: the references alone
        lines = []
    elif len(lines) > 2:
        lines += ["", "Beats random: a seed's final evaluation return is above the random "
                  "return's mean + 2 std; MetaWorld's success k/n counts the seeds whose success "
                  "rate is above random's."]
    if unrun:  # what `--agents none` computes: the references alone
        lines += ([""] if lines else []) + ["Random references of the tasks without a "
                                            "finished run:", ""]
        lines += ["| task | random return (mean +- std) | random success | episodes |",
                  "|---|---|---|---|"]
        lines += [f"| {task} | {' | '.join(reference.summary(ref))} | {ref['episodes']} |"
                  for task, ref in unrun]
    return "\n".join(lines) + "\n"


def _names(text: str, valid: tuple[str, ...], flag: str) -> list[str]:
    if text == "all":
        return list(valid)
    if text == "none":
        return []
    names = list(dict.fromkeys(t for t in text.split(",") if t))  # each once, in order
    bad = [t for t in names if t not in valid]
    if bad or not names:
        raise ValueError(f"invalid {flag} {', '.join(bad) or repr(text)}: accepted values are "
                         f"all, none or comma-separated names from {', '.join(valid)}")
    return names


def main(argv=None) -> int:
    p = Parser(prog="python -m experiments.study", description=__doc__.split("\n")[0])
    p.add_argument("--tasks", default="all",
                   help="all (the default: the nine tasks, hours on a CPU), none, or "
                        "comma-separated task names")
    p.add_argument("--agents", default="qt-tdm",
                   help="all, none (random references only), or comma-separated agents (qt-tdm, "
                        "tdm, qt; default qt-tdm)")
    p.add_argument("--preset", default="tiny", choices=tuple(SIZE_PRESETS),
                   help="model and schedule sizes of every run (default: tiny)")
    p.add_argument("--seeds", type=positive_int, default=2, help="seeds per run (default: 2)")
    p.add_argument("--env-steps", type=positive_int,
                   help=f"budget for every task (default: {_budgets_text()})")
    p.add_argument("--random-episodes", type=positive_int, default=16,
                   help="episodes of uniformly random actions per task (default: 16)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="a config field for every run, as experiments.train takes it")
    p.add_argument("--out", type=Path, required=True, help="study directory")
    p.add_argument("--report", type=Path, help="write the markdown table here")
    p.add_argument("--figure", type=Path, help="write the learning curves here (experiments.plot)")
    args = p.parse_args(argv)
    out = args.out.expanduser().absolute()
    args.report, args.figure = (None if a is None else a.expanduser()
                                for a in (args.report, args.figure))
    # one study per directory: a second would rewrite the train.log and study.json of a run
    # that the first one trains (the run's own lock refuses only its train, later)
    lock = OutLock(out)
    try:
        tasks = _names(args.tasks, TASKS, "--tasks")
        agents = _names(args.agents, AGENTS, "--agents")
        if not tasks and not _finished_runs(out):  # a mistyped --out
            raise ValueError(f"--out {args.out}: no finished study run there (with --tasks none "
                             f"nothing is trained, only OUT's runs reported)")
        if tasks:  # it writes random references, and trains unless --agents none
            lock.early()
        references = check_request(args, tasks, agents, out)
        if tasks:
            lock.take()
        return study(args, tasks, agents, out, references)
    except Stopped as e:
        rec = e.record
        inform(f"stopped by {signal.Signals(e.signum).name}: {rec['task']} / {rec['agent']} ended "
               f"with rc {rec['rc']}; run the same command again to continue it")
        return 128 + e.signum
    except KeyboardInterrupt:  # Ctrl-C outside a run: a random reference, the report
        inform("stopped by SIGINT between runs; run the same command again to continue")
        return 128 + signal.SIGINT
    except ValueError as e:
        return fail(as_flag(str(e), args))
    except OSError as e:  # a file of OUT, --report or --figure
        return fail(e)
    finally:
        lock.close()


def check_request(args, tasks: list[str], agents: list[str], out: Path) -> dict[str, dict]:
    """Everything checkable before anything trains: the --set entries of every run, the
    --report and --figure paths, and the stored records this study would reuse against the
    request. Returns each task's random.json request (its env overrides and episodes)."""
    for flag, path in (("--report", args.report), ("--figure", args.figure)):
        if path is not None:
            check_output(path, flag, image=flag == "--figure")
    if args.figure and not agents and not _finished_runs(out):
        raise ValueError(f"--figure {args.figure} draws finished runs, and with --agents none "
                         f"{out} holds none: leave --figure out (--report tabulates the random "
                         "references alone)")
    if (out / "config.json").is_file():  # a train's run: a study would write tasks into it
        raise ValueError(f"--out {out} is a run of experiments.train (it holds config.json): "
                         "give a study's own directory")
    if "train.env_steps" in set_keys(args.set):  # train's --env-steps would win
        raise ValueError("--set train.env_steps: a study gives each run its budget as "
                         "--env-steps N (default: each task's budget in study.BUDGETS)")
    references = {}
    for task in tasks:
        env = make_config(task, preset=args.preset, overrides=args.set).env.overrides()
        references[task] = {"env": json.loads(json.dumps(env)), "episodes": args.random_episodes}
        ref_path = out / task / "random.json"
        if ref_path.is_file():  # a reference that is no reference, before anything trains
            reference.read(ref_path)
            _check_same(ref_path, json.loads(ref_path.read_text()), references[task], ref_path)
        for agent in agents:
            config = make_config(task, agent, args.preset, EVAL + args.set)
            run = out / task / agent
            if not _run_done(run):  # what will train: its budget, its TDM's segments
                make_schedule(override(config, ("train.env_steps", _budget(args, task))))
            if _run_done(run) or (run / "study.json").is_file() and _resumable(run / "run"):
                _check_same(run / "study.json", json.loads((run / "study.json").read_text()),
                            _request(args, task), run)
    return references


def study(args, tasks: list[str], agents: list[str], out: Path, references: dict) -> int:
    """Train what is missing, print the table, write --report and --figure; 1 if a run failed."""
    failed = []
    for task in tasks:
        ref_path = out / task / "random.json"
        if not ref_path.is_file():
            ref = random_reference(task, args.random_episodes, **references[task]["env"])
            ref_path.parent.mkdir(parents=True, exist_ok=True)
            write_json_atomic(ref_path, ref)
        if not agents:  # --agents none: the references are what was asked for
            ref = reference.read(ref_path)
            ret, success = reference.summary(ref)
            success = f", success {success}" if task in METAWORLD_TASKS else ""
            print(f"{task}: random return {ret}{success} over {ref['episodes']} episodes "
                  f"({ref_path})", flush=True)
        for agent in agents:
            if _run_done(out / task / agent):
                rec = json.loads((out / task / agent / "study.json").read_text())
                print(f"{task} / {agent}: finished earlier, kept (rc 0, "
                      f"{rec['wall_s'] / 60:.1f} min)", flush=True)
                continue
            rec = train_one(args, out, task, agent)
            print(f"{task} / {agent}: rc {rec['rc']}, {rec['wall_s'] / 60:.1f} min", flush=True)
            if rec["rc"] != 0:
                log = out / task / agent / "train.log"
                errors = [ln for ln in log.read_text().splitlines() if ln.startswith("error:")]
                failed.append(f"{task} / {agent} failed (rc {rec['rc']}; {log}): "
                              + (errors[-1].removeprefix("error: ") if errors else "see the log"))
    table, runs = report(out), [d / "run" for d in _finished_runs(out)]
    if agents or runs:  # --agents none with no run printed its lines above
        print(table)
    if args.report:
        with replacing(args.report) as tmp:  # whole or not at all
            tmp.write_text(table)
        print(f"table: {args.report}", flush=True)
    if args.figure:
        if runs:
            plot(runs, args.figure)
            print(f"figure: {args.figure}", flush=True)
        else:  # every run failed, or none trains (--agents none): plot would name no run
            failed.append(f"nothing to plot for --figure {args.figure}: no finished run in {out}")
    for line in failed:
        inform("error: " + line)
    return 1 if failed else 0


if __name__ == "__main__":
    run_main(main)
