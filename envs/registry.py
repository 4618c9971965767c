"""The paper's nine tasks (Table 1), in one table: `make(name, **overrides)`, `names()`, `spec(name)`,
and the overrides each suite takes, checked once here (`settings`) for `make` and the config.

Every other list of tasks (the config's, the command lines', the benchmarks') reads this one.
Constructors are imported lazily, so that `import envs` pulls in neither MJX nor MetaWorld.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from typing import Any

from envs.core import Env, positive_int, positive_number, wrap


@dataclass(frozen=True)
class TaskSpec:
    """A task's sizes and paper settings, and where its constructor lives."""

    suite: str  # "dmc" or "metaworld"
    observation_size: int
    action_size: int
    action_repeat: int  # paper Table 1
    episode_env_steps: int  # env steps per episode (the time limit)
    module: str
    factory: str
    args: tuple = ()  # positional arguments of the factory before the overrides
    # MuJoCo C steps it faster than MJX at a few lanes (BENCHMARKS.md); `train` says so on a GPU
    host_faster_at_few_lanes: bool = False

    @property
    def episode_length(self) -> int:
        """Decisions per episode."""
        return self.episode_env_steps // self.action_repeat


METAWORLD_OBS_SIZE, METAWORLD_ACTION_SIZE = 39, 4  # every MetaWorld v3 task's


def _mw(task: str) -> TaskSpec:
    return TaskSpec("metaworld", METAWORLD_OBS_SIZE, METAWORLD_ACTION_SIZE, 2, 200,
                    "envs.metaworld", "MetaWorldEnv", (task,))


_TASKS: dict[str, TaskSpec] = {
    "walker-walk": TaskSpec("dmc", 24, 6, 2, 1000, "envs.dmc.walker", "WalkerWalk",
                            host_faster_at_few_lanes=True),
    "cheetah-run": TaskSpec("dmc", 17, 6, 4, 1000, "envs.dmc.cheetah", "CheetahRun",
                            host_faster_at_few_lanes=True),
    "reacher-easy": TaskSpec("dmc", 6, 2, 4, 1000, "envs.dmc.reacher", "ReacherEasy"),
    **{f"mw-{t}": _mw(t) for t in ("drawer-open", "plate-slide", "reach-wall", "hammer",
                                   "door-unlock", "button-press-wall")},
}


# What `make` accepts beyond action_repeat and episode_env_steps. DMC: the physics (MJX, or
# MuJoCo C on the host: envs/dmc/host.py) and a cap on the Newton solver's line search (the XML's
# own is 50; under vmap MJX's loops run until every lane has converged, so fewer are a speed
# option). MetaWorld: a reward multiplier, the simulators kept for reuse, worker processes.
SUITE_OVERRIDES = {"dmc": ("simulator", "ls_iterations"),
                   "metaworld": ("reward_scale", "max_lanes", "workers")}
SIMULATORS = ("mjx", "mujoco")


def names(suite: str | None = None) -> tuple[str, ...]:
    """Task names in the paper's order (of one suite, "dmc" or "metaworld", if given)."""
    if suite is not None and suite not in SUITE_OVERRIDES:
        raise ValueError(f"unknown suite {suite!r}: accepted values are "
                         f"{', '.join(SUITE_OVERRIDES)}")
    return tuple(n for n, s in _TASKS.items() if suite is None or s.suite == suite)


def spec(name: str, **overrides: Any) -> TaskSpec:
    """Task `name`'s spec; with `overrides` (checked by `settings`), the action repeat and
    episode length they give (what a schedule is sized from, without building the env)."""
    if name not in _TASKS:
        raise ValueError(f"unknown environment {name!r}: valid names are {', '.join(_TASKS)}")
    if not overrides:
        return _TASKS[name]
    kw = settings(name, overrides)
    return dataclasses.replace(_TASKS[name], action_repeat=kw["action_repeat"],
                               episode_env_steps=kw["episode_env_steps"])


def overrides_of(name: str) -> tuple[str, ...]:
    """The override keys `make(name, ...)` accepts."""
    return ("action_repeat", "episode_env_steps") + SUITE_OVERRIDES[spec(name).suite]


def settings(name: str, overrides: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Task `name`'s paper action_repeat and episode_env_steps changed by `overrides` (None keeps
    a value), with the other overrides given: what `make` builds it from. ValueError for an
    unknown key or a value the key does not take, naming the key as `prefix + key` (the config
    says "env.workers")."""
    s = spec(name)
    given = {k: v for k, v in overrides.items() if v is not None}
    accepted = overrides_of(name)
    unknown = sorted(set(given) - set(accepted))
    if unknown:
        raise ValueError(f"unknown override(s) {', '.join(repr(prefix + k) for k in unknown)} "
                         f"for {name}: accepted keys are "
                         f"{', '.join(prefix + k for k in accepted)}")
    kw = {"action_repeat": s.action_repeat, "episode_env_steps": s.episode_env_steps, **given}
    for key in ("action_repeat", "episode_env_steps", "ls_iterations", "max_lanes", "workers"):
        if key in kw:
            positive_int(prefix + key, kw[key], f" for {name}")
    if "reward_scale" in kw:
        positive_number(prefix + "reward_scale", kw["reward_scale"], f" for {name}")
    if kw.get("simulator", "mjx") not in SIMULATORS:
        raise ValueError(f"invalid {prefix}simulator={kw['simulator']!r} for {name}: accepted "
                         f"values are {', '.join(SIMULATORS)}")
    repeat, env_steps = kw["action_repeat"], kw["episode_env_steps"]
    if env_steps % repeat:
        raise ValueError(f"{prefix}episode_env_steps={env_steps} is not a multiple of "
                         f"{prefix}action_repeat={repeat} for {name}: an episode must be a whole "
                         "number of decisions")
    return kw


def make(name: str, **overrides: Any) -> Env:
    """Build task `name` with the paper's settings, changed by `overrides` (`settings` lists and
    checks them; an unknown name or key raises ValueError listing the valid ones). The episode is
    `episode_env_steps // action_repeat` decisions."""
    s = spec(name)
    kwargs = settings(name, overrides)
    repeat = kwargs.pop("action_repeat")
    module = importlib.import_module(s.module)
    if s.suite == "dmc":
        from envs.dmc.common import make_task

        base = make_task(name, getattr(module, s.factory), kwargs)
    else:
        base = getattr(module, s.factory)(*s.args, **kwargs)
    return wrap(base, repeat, kwargs["episode_env_steps"] // repeat)
