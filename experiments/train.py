"""Train QT-TDM (or the `tdm` / `qt` ablations) on one task for several seeds at once.

    python -m experiments.train --task walker-walk --agent qt-tdm --seeds 3 \
        --env-steps 500000 --out runs/walker

Everything that can be checked is checked before anything compiles: the task, agent and
`--set section.key=value` overrides, the budget against the random seed phase, the output
directory. The seeds run as one vmapped program, sharded over the local devices. Checkpoints are
written every `train.checkpoint_every` episodes, at the end, and on SIGINT/SIGTERM;
`--resume` continues a run (also past its old budget, given a larger --env-steps) and ends with
exactly the logs of an uninterrupted run.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from qttdm_jax.config import AGENTS, SIZE_PRESETS, TASKS, ExperimentConfig, make_config, override


class UsageError(ValueError):
    """A problem with the command line or the run directory, found before any compile."""


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.train", description=__doc__.split("\n")[0])
    p.add_argument("--task", choices=TASKS, help="one of the paper's nine tasks")
    p.add_argument("--agent", choices=AGENTS, help="qt-tdm (default), tdm or qt")
    p.add_argument("--seeds", type=int, help="number of seeds (0 .. seeds-1 + --seed-offset); default 1")
    p.add_argument("--seed-offset", type=int, default=None)
    p.add_argument("--env-steps", type=int, help="budget in env steps (default: the paper's)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--preset", choices=tuple(SIZE_PRESETS), help="paper (default) or tiny")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config field; repeatable")
    p.add_argument("--envs-per-seed", type=int, help="parallel envs per seed (paper: 1)")
    p.add_argument("--chunk", type=int, default=1, help="iterations (episodes per env) per device call")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--force", action="store_true", help="delete an existing --out and start afresh")
    p.add_argument("--no-tensorboard", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize()")
    args = p.parse_args(argv)
    # orbax refuses relative paths; every later use of the run directory sees this absolute one
    args.out = str(Path(args.out).expanduser().absolute())
    return args


def _resolve_config(args) -> tuple[ExperimentConfig, list[int], ExperimentConfig | None]:
    """(config, seeds, saved config): from the flags, or on --resume from the saved run."""
    out = Path(args.out)
    extra = []
    if args.env_steps is not None:
        extra.append(f"train.env_steps={args.env_steps}")
    if args.envs_per_seed is not None:
        extra.append(f"train.envs_per_seed={args.envs_per_seed}")
    if args.chunk < 1:
        raise UsageError(f"invalid --chunk={args.chunk}: accepted values are integers >= 1")
    if args.resume:
        if args.force:
            raise UsageError("--resume and --force exclude each other: choose one")
        path = out / "config.json"
        if not path.is_file():
            raise UsageError(f"nothing to resume: {path} does not exist")
        try:
            saved = json.loads(path.read_text())
            config = ExperimentConfig.from_dict(saved["config"])
            seeds = [int(s) for s in saved["seeds"]]
        except (OSError, KeyError, TypeError, json.JSONDecodeError) as e:
            raise UsageError(f"cannot resume from {path}: it is not a run's config ({e})") from None
        for flag, value, have in (("--task", args.task, config.task),
                                  ("--agent", args.agent, config.agent.kind)):
            if value is not None and value != have:
                raise UsageError(f"{flag}={value} differs from the run being resumed ({have})")
        if args.seeds is not None and args.seeds != len(seeds):
            raise UsageError(f"--seeds={args.seeds} differs from the run being resumed ({len(seeds)})")
        if args.set or args.preset or args.envs_per_seed is not None:
            raise UsageError("--set, --preset and --envs-per-seed cannot change a run being resumed; "
                             "only --env-steps may grow")
        resumed = config
        for item in extra:
            config = override(config, item)
        return config, seeds, resumed
    if args.task is None:
        raise UsageError("--task is required: accepted values are " + ", ".join(TASKS))
    seeds_n = 1 if args.seeds is None else args.seeds
    if seeds_n < 1:
        raise UsageError(f"invalid --seeds={seeds_n}: accepted values are integers >= 1")
    offset = args.seed_offset or 0
    config = make_config(args.task, args.agent or "qt-tdm", args.preset or "paper",
                         overrides=list(args.set) + extra)
    return config, list(range(offset, offset + seeds_n)), None


def _prepare_out(args) -> Path:
    out = Path(args.out)
    if not args.resume and out.exists() and any(out.iterdir()):
        if not args.force:
            raise UsageError(f"{out} already holds a run: use --resume to continue it or --force "
                             "to delete it and start again")
        shutil.rmtree(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise UsageError(f"cannot write to --out {out}: {e.strerror or e}") from None
    return out


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        config, seeds, resumed = _resolve_config(args)
        import envs  # after the flags are checked: importing the simulators takes seconds

        env = envs.make(config.task, **config.env.overrides())
        from qttdm_jax.train import make_schedule

        schedule = make_schedule(config, env)  # budget errors before the run directory is touched
        out = _prepare_out(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from experiments.runner import Runner
    from qttdm_jax.checkpoint import CheckpointError

    try:
        return Runner(args, config, seeds, env, schedule, out, resumed).run()
    except (UsageError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
