"""Train QT-TDM (or the `tdm` / `qt` ablations) on one task for several seeds at once.

    python -m experiments.train --task walker-walk --agent qt-tdm --seeds 3 \
        --env-steps 500000 --out runs/walker

Everything that can be checked (task, agent, `--set` overrides, the budget against the seed
phase, the output directory, and on `--resume` the flags against the saved run) is checked before
anything compiles; README.md describes the run directory, `--resume` and the compilation cache.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

from envs import registry
from experiments import (OutLock, Parser, as_flag, fail, inform, integer, run_main, set_keys,
                         steps_label)
from qttdm_jax.config import (AGENTS, SIZE_PRESETS, TASK_PRESETS, TASKS, ExperimentConfig,
                              differences, flat, make_config, override)

CACHE_ENV = "QTTDM_COMPILE_CACHE"


def _budgets_text() -> str:
    """The presets' env-step budgets in words, read from the config's tables."""
    per_suite = []
    for label, suite in (("DMC", "dmc"), ("MetaWorld", "metaworld")):
        budgets = sorted({TASK_PRESETS[t]["train.env_steps"] for t in registry.names(suite)})
        per_suite.append(f"{label} {'/'.join(map(steps_label, budgets))}")
    sized = [f"{name} {steps_label(over['train.env_steps'])}" for name, over in SIZE_PRESETS.items()
             if "train.env_steps" in over]
    return f"the preset's: paper {' and '.join(per_suite)}, " + ", ".join(sized)


def parse_args(argv=None) -> argparse.Namespace:
    p = Parser(prog="python -m experiments.train", description=__doc__.split("\n")[0])
    p.add_argument("--task", choices=TASKS,
                   help="one of the paper's nine tasks (required unless --resume)")
    p.add_argument("--agent", choices=AGENTS, help="qt-tdm (default), tdm or qt")
    p.add_argument("--seeds", type=integer,
                   help="number of seeds, numbered from --seed-offset on (default 1)")
    p.add_argument("--seed-offset", type=integer, help="first seed (default 0)")
    p.add_argument("--env-steps", type=integer,
                   help=f"budget in env steps, e.g. 500000, 5e5 or 500k (default: "
                        f"{_budgets_text()})")
    p.add_argument("--out", help="run directory (required, except with --list-tasks)")
    p.add_argument("--preset", choices=tuple(SIZE_PRESETS),
                   help="paper (default: the paper's model sizes, a GPU run) or tiny (about 1%% "
                        "of the parameters, a CPU run)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config field; repeatable")
    p.add_argument("--envs-per-seed", type=integer, help="parallel envs per seed (paper: 1)")
    p.add_argument("--chunk", type=integer, default=1,
                   help="iterations (episodes per env) per device call (default 1)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--force", action="store_true",
                   help="delete an existing --out and start afresh")
    p.add_argument("--no-tensorboard", action="store_true",
                   help="write no TensorBoard events (tb/)")
    p.add_argument("--no-progress", action="store_true", help="plain log lines instead of a bar")
    p.add_argument("--no-compile-cache", action="store_true",
                   help=f"do not use the persistent compilation cache (${CACHE_ENV} or "
                        "~/.cache/qttdm-jax/xla)")
    p.add_argument("--list-tasks", action="store_true",
                   help="print the tasks with their sizes and exit")
    args = p.parse_args(argv)
    if not args.list_tasks and args.out is None:
        p.error("the following arguments are required: --out")
    if args.out is not None and not args.out.strip():  # "" would be the working directory
        p.error("argument --out: an empty path: give the run directory")
    return args


@dataclass(frozen=True)
class Plan:
    config: ExperimentConfig
    seeds: list[int]
    saved: ExperimentConfig | None  # the run being resumed, as saved
    command: dict  # preset and --set entries, kept in config.json for the next --resume


def _resume_plan(args, out: Path, extra: list[str]) -> Plan:
    from experiments import runlog

    if not (out / "config.json").is_file():
        raise ValueError(f"nothing to resume: {out / 'config.json'} does not exist")
    try:
        saved_json, saved, seeds = runlog.read_run_config(out)
        for name, columns in (("metrics.csv", runlog.METRICS_COLUMNS),
                              ("eval.csv", runlog.EVAL_COLUMNS)):
            if (out / name).is_file():
                runlog.check_columns(out / name, columns)
    except ValueError as e:
        raise ValueError(f"cannot resume: {e}") from None
    command = saved_json.get("command")
    preset = command.get("preset") if isinstance(command, dict) else None  # None: an older run
    for flag, given, have in (("--task", args.task, saved.task),
                              ("--agent", args.agent, saved.agent.kind),
                              ("--seeds", args.seeds, len(seeds)),
                              ("--seed-offset", args.seed_offset, seeds[0]),
                              ("--preset", args.preset, preset)):
        if given is not None and have is not None and given != have:
            raise ValueError(f"{flag}={given} differs from the run being resumed ({have}); "
                             "only --env-steps may change (upwards)")
    # The flags, applied as at the start, must rebuild the saved config (the budget aside).
    base = saved if args.preset is None else make_config(saved.task, saved.agent.kind, args.preset)
    given = override(base, *args.set, *extra)
    old, new = flat(saved.to_dict()), flat(given.to_dict())
    for key in differences(saved.to_dict(), given.to_dict())[:1]:  # the first one
        raise ValueError(f"{key} is {old[key]!r} in the run being resumed but {new[key]!r} "
                         "from the given --preset/--set/--envs-per-seed; a resumed run keeps "
                         "its config (only --env-steps may grow, and env.workers, which "
                         "changes no result, may be set for this machine)")
    # every other field agrees (above), so the --set entries can change only the budget
    budget = override(saved, *args.set).train.env_steps
    if budget != saved.train.env_steps:
        raise ValueError(f"--set train.env_steps={budget} on --resume: a resumed run's budget is "
                         f"given as --env-steps N (it is {saved.train.env_steps}; only larger "
                         "values)")
    config = override(saved, ("env.workers", given.env.workers))
    if args.env_steps is not None:
        if args.env_steps < saved.train.env_steps:
            raise ValueError(f"--env-steps={args.env_steps} is smaller than the run's budget "
                             f"({saved.train.env_steps}): a resumed run can only be extended")
        config = override(config, ("train.env_steps", args.env_steps))
    from qttdm_jax import checkpoint

    if checkpoint.latest_step(out / "checkpoints") is None:
        raise ValueError(f"nothing to resume: no checkpoint in {out / 'checkpoints'} " + (
            "although metrics.csv logs iterations: " + _NO_CHECKPOINT + "; --force would start "
            "afresh and delete those logs" if _logged(out) else
            "(the run stopped before it logged an iteration: its first command, without "
            "--resume, starts it again)"))
    return Plan(config, seeds, saved, saved_json.get("command", {}))


_NO_CHECKPOINT = ("the run was stopped before its first checkpoint (a second Ctrl-C, a kill), "
                  "or its checkpoints were moved or deleted")


def _logged(out: Path) -> bool:
    """Whether the run's metrics.csv holds rows (iterations ran), not its header alone."""
    try:
        with open(out / "metrics.csv") as f:
            return bool(f.readline() and f.readline())
    except OSError:
        return False


def resolve(args) -> Plan:
    """The run's config and seeds: from the flags, or on --resume from the saved run."""
    out = Path(args.out)
    extra = []
    if args.envs_per_seed is not None:
        extra.append(f"train.envs_per_seed={args.envs_per_seed}")
    for flag, value, least in (("--chunk", args.chunk, 1), ("--seed-offset", args.seed_offset, 0),
                               ("--seeds", args.seeds, 1)):
        if value is not None and value < least:
            raise ValueError(f"invalid {flag}={value}: accepted values are integers >= {least}")
    given = set_keys(args.set)
    for flag, value, key in (("--env-steps", args.env_steps, "train.env_steps"),
                             ("--envs-per-seed", args.envs_per_seed, "train.envs_per_seed")):
        if value is not None and key in given:  # the flag would win, unseen
            raise ValueError(f"{flag} and --set {key} both give {key}: give it once, as {flag}")
    if args.resume:
        if args.force:
            raise ValueError("--resume and --force exclude each other: choose one")
        return _resume_plan(args, out, extra)
    if args.task is None:
        if (out / "config.json").is_file():  # `--out DIR` alone: the run there was meant
            raise ValueError(f"--task is required for a new run, and {out} already holds one: "
                             "add --resume to continue it (its task and settings come from its "
                             "config.json)")
        raise ValueError("--task is required: accepted values are " + ", ".join(TASKS))
    if args.env_steps is not None:
        extra.append(f"train.env_steps={args.env_steps}")
    offset, n = args.seed_offset or 0, args.seeds or 1
    if offset + n > 2**32:  # a seed is a PRNGKey's 32 bits: larger ones would repeat others
        raise ValueError(f"invalid --seed-offset={offset} with --seeds={n}: the seeds must be "
                         f"integers 0 to {2**32 - 1}")
    preset = args.preset or "paper"
    config = make_config(args.task, args.agent or "qt-tdm", preset, list(args.set) + extra)
    return Plan(config, list(range(offset, offset + n)), None,
                {"preset": preset, "set": list(args.set)})


def prepare_out(args) -> Path:
    """The run directory (a writable one: `lock_out` checked it); an existing run is deleted
    only with --force."""
    out = Path(args.out)
    if not args.resume and out.exists() and any(out.iterdir()):
        if not (out / "config.json").is_file():
            raise ValueError(f"--out {out} is not empty and holds no run (no config.json), so "
                             "neither --force nor a new run may use it: give a new or empty "
                             "directory")
        if not args.force:
            from qttdm_jax import checkpoint

            if checkpoint.all_steps(out / "checkpoints"):
                raise ValueError(f"{out} already holds a run: use --resume to continue it or "
                                 "--force to delete it and start again")
            if _logged(out):  # --resume would be refused too
                raise ValueError(f"{out} already holds a run without checkpoints: metrics.csv "
                                 f"logs iterations ({_NO_CHECKPOINT}); --force would delete "
                                 "those logs and start again")
            # stopped in its compile or its first chunk: its config.json is all there is
            inform(f"note: {out} holds a run stopped before it logged an iteration (no "
                   "checkpoint, no metrics): starting afresh in its place")
        for entry in out.iterdir():  # the contents: `out` may be a link to another disk
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
    return out


def compile_cache(enabled: bool) -> str | None:
    """Turn JAX's persistent compilation cache on (unless disabled); returns its directory."""
    if not enabled:
        return None
    import jax

    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = (os.environ.get(CACHE_ENV) or os.environ.get("JAX_COMPILATION_CACHE_DIR")
            or os.path.join(base, "qttdm-jax", "xla"))
    jax.config.update("jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path


class CacheHits:
    """Counts JAX's persistent-cache hits and misses (jax.monitoring events) while it lives."""

    def __init__(self):
        import jax

        self.events = collections.Counter()
        jax.monitoring.register_event_listener(lambda event, **_: self.events.update([event]))

    def summary(self, host_callbacks: bool) -> str:
        """How the programs compiled so far came; `host_callbacks`: whether the run's env steps
        through them (JAX stores no such program, so it compiles at every start)."""
        hits = self.events["/jax/compilation_cache/cache_hits"]
        misses = self.events["/jax/compilation_cache/cache_misses"]  # counted as stored
        if host_callbacks:
            return ("compiled afresh, as at every start of this task: JAX caches no program "
                    "with host callbacks, which its simulator steps through")
        if hits and not misses:
            return "from the compilation cache"
        if hits:
            return f"partly from the compilation cache ({hits} hit(s), {misses} miss(es))"
        return "compiled afresh (now cached)"


# Below this many lanes MuJoCo C is taken to be the faster walker simulator on a GPU (BENCHMARKS.md)
_MJX_PAYS_FROM = 256


def simulator_hint(config: ExperimentConfig, seeds: int, platform: str) -> str | None:
    """A note for a DMC task that MuJoCo C steps many times faster at a few lanes
    (`host_faster_at_few_lanes`), run on MJX on a GPU with few lanes; None elsewhere."""
    lanes = seeds * config.train.envs_per_seed
    if (platform != "gpu" or config.env.simulator not in (None, "mjx") or lanes >= _MJX_PAYS_FROM
            or not registry.spec(config.task).host_faster_at_few_lanes):
        return None
    return (f"note: {config.task} steps MJX on the GPU, {lanes} lane(s) (walker, measured: 58-85 "
            "ms per decision there against 1.1 ms on MuJoCo C on an H100 host); --set "
            f"env.simulator=mujoco is the faster simulator below about {_MJX_PAYS_FROM} lanes "
            "(BENCHMARKS.md)")


def size_hint(preset: str, platform: str) -> str | None:
    """A note for the `paper` preset on a CPU, which it is not sized for; None elsewhere."""
    if preset != "paper" or platform != "cpu":
        return None
    return ("note: the paper preset (the default) is sized for a GPU: on a CPU it is slow, and a "
            "walker-walk run of it with planner.horizon=9 was killed for lack of memory on a "
            "24 GiB machine; --preset tiny is the size for a CPU (README)")


def shape_notes(config: ExperimentConfig, seeds: int, chunk: int, eval_iterations) -> list[str]:
    """Notes for a --chunk past the longest device call the run can make (a call ends at each
    evaluation, `eval_iterations`) and for MetaWorld worker processes that no lane keeps busy
    (the lanes: an env per seed, or an evaluation episode per seed)."""
    from qttdm_jax.train import eval_periods  # imports jax: after the flags are checked

    notes = []
    longest = max(length for length, _ in eval_periods(eval_iterations))
    if chunk > longest:
        notes.append(f"note: --chunk {chunk} acts as {longest}: a device call ends at each "
                     f"evaluation, here at most {longest} iteration(s) apart")
    lanes = seeds * max(config.train.envs_per_seed, config.train.eval_episodes)
    if (config.env.workers or 1) > lanes:
        notes.append(f"note: env.workers={config.env.workers} starts more MetaWorld processes "
                     f"than the {lanes} lane(s) any step has (seeds x envs or evaluation "
                     f"episodes per seed): {config.env.workers - lanes} of them stay idle")
    return notes


def list_tasks() -> int:
    print(f"{'task':<22} {'obs':>4} {'act':>4} {'repeat':>7} {'decisions/episode':>18}")
    for name in TASKS:
        s = registry.spec(name)
        print(f"{name:<22} {s.observation_size:>4} {s.action_size:>4} {s.action_repeat:>7} "
              f"{s.episode_length:>18}")
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.list_tasks:
        return list_tasks()
    # orbax refuses relative paths; every later use of the run directory sees this absolute one
    args.out = str(Path(args.out).expanduser().absolute())
    lock = OutLock(Path(args.out))
    try:
        lock.early()
        plan = resolve(args)
        for key in set_keys(args.set):
            if (why := plan.config.agent.unused(key)) is not None:
                inform(f"note: --set {key} has no effect: {why}")
        import envs  # after the flags are checked: importing the simulators takes seconds
        import jax
        from qttdm_jax.train import make_train

        env = envs.make(plan.config.task, **plan.config.env.overrides())
        trainer = make_train(plan.config, env)  # budget errors before --out is touched
        saved_trainer = None if plan.saved is None else make_train(plan.saved, env)
        s = trainer.schedule
        if (total := s.env_steps) != plan.config.train.env_steps:
            inform(f"note: train.env_steps={plan.config.train.env_steps} is not a whole number "
                   f"of iterations (an episode of every env): the run takes {total} env steps")
        if saved_trainer is not None and (was := saved_trainer.schedule.env_steps) < total:
            inform(f"note: the run's budget grows from {was} to {total} env steps")
        for hint in (simulator_hint(plan.config, len(plan.seeds), jax.default_backend()),
                     size_hint(plan.command.get("preset"), jax.default_backend()),
                     *shape_notes(plan.config, len(plan.seeds), args.chunk, s.eval_iterations)):
            if hint:
                inform(hint)
        lock.take()
        out = prepare_out(args)
    except ValueError as e:
        lock.close()
        return fail(as_flag(str(e), args))
    try:
        return _train(args, plan, trainer, saved_trainer, out)
    finally:
        lock.close()


def _train(args, plan: Plan, trainer, saved_trainer, out: Path) -> int:
    import jax

    from experiments.runner import restore_run, run_training
    from qttdm_jax import checkpoint
    from qttdm_jax.train import seed_keys

    cache = compile_cache(not args.no_compile_cache)
    hits = CacheHits()
    try:
        if plan.saved is not None:
            states, start = restore_run(trainer, saved_trainer, plan.seeds, out / "checkpoints")
        else:
            states, start = jax.jit(jax.vmap(trainer.init))(seed_keys(plan.seeds)), 0

        def say(msg):
            if msg.startswith("compiled in") and cache:
                msg += f", {hits.summary(trainer.env.unwrapped.host_callbacks)} [{cache}]"
            inform(msg)

        return run_training(trainer, plan.seeds, out, states, start, chunk=args.chunk,
                            resume=plan.saved is not None, tensorboard=not args.no_tensorboard,
                            progress=not args.no_progress and sys.stderr.isatty(),
                            command=plan.command, say=say)
    except (checkpoint.CheckpointError, FloatingPointError) as e:  # the latter: diverged
        return fail(e)
    except OSError as e:  # a log or checkpoint write (disk full): what was saved is intact
        return fail(f"{e}; {_what_is_left(out)} once it is fixed")
    except jax.errors.JaxRuntimeError as e:  # the host side of a simulator, e.g. a dead worker
        lost = re.findall(r"MetaWorldError: (.*)", str(e))
        if not lost:
            raise
        return fail(f"{lost[-1]}; {_what_is_left(out)}")


def _what_is_left(out: Path) -> str:
    """How to go on after a run that stopped with an error."""
    from qttdm_jax import checkpoint

    if checkpoint.latest_step(out / "checkpoints") is None:
        return "no checkpoint was saved yet: start the run again with --force"
    return "the checkpoints saved so far are intact: continue with --resume"


if __name__ == "__main__":
    run_main(main)
