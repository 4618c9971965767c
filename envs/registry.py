"""The paper's nine tasks (Table 1), in one table: `make(name, **overrides)`, `names()`, `spec(name)`.

Every other list of tasks (the config's, the command lines', the benchmarks') reads this one.
Constructors are imported lazily, so that `import envs` pulls in neither MJX nor MetaWorld.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from envs.core import Env, positive_int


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

    @property
    def episode_length(self) -> int:
        """Decisions per episode."""
        return self.episode_env_steps // self.action_repeat


METAWORLD_OBS_SIZE, METAWORLD_ACTION_SIZE = 39, 4  # every MetaWorld v3 task's


def _mw(task: str) -> TaskSpec:
    return TaskSpec("metaworld", METAWORLD_OBS_SIZE, METAWORLD_ACTION_SIZE, 2, 200,
                    "envs.metaworld", "make", (task,))


_TASKS: dict[str, TaskSpec] = {
    "walker-walk": TaskSpec("dmc", 24, 6, 2, 1000, "envs.dmc.walker", "WalkerWalk"),
    "cheetah-run": TaskSpec("dmc", 17, 6, 4, 1000, "envs.dmc.cheetah", "CheetahRun"),
    "reacher-easy": TaskSpec("dmc", 6, 2, 4, 1000, "envs.dmc.reacher", "ReacherEasy"),
    **{f"mw-{t}": _mw(t) for t in ("drawer-open", "plate-slide", "reach-wall", "hammer",
                                   "door-unlock", "button-press-wall")},
}


def names(suite: str | None = None) -> tuple[str, ...]:
    """Task names in the paper's order (of one suite, "dmc" or "metaworld", if given)."""
    return tuple(n for n, s in _TASKS.items() if suite is None or s.suite == suite)


def spec(name: str) -> TaskSpec:
    if name not in _TASKS:
        raise ValueError(f"unknown environment {name!r}: valid names are {', '.join(_TASKS)}")
    return _TASKS[name]


def make(name: str, **overrides: Any) -> Env:
    """Build task `name` with the paper's settings, changed by `overrides`.

    Accepted overrides are the suite's `OVERRIDES` (at least `action_repeat` and
    `episode_env_steps`; None keeps the paper's value); an unknown name or override key raises
    ValueError listing the valid ones. The episode is `episode_env_steps // action_repeat`
    decisions; the suite's factory checks its own overrides.
    """
    s = spec(name)
    module = importlib.import_module(s.module)
    suite = importlib.import_module("envs.dmc.common") if s.suite == "dmc" else module
    overrides = {k: v for k, v in overrides.items() if v is not None}
    unknown = sorted(set(overrides) - set(suite.OVERRIDES))
    if unknown:
        raise ValueError(f"unknown override(s) {', '.join(map(repr, unknown))} for {name}: "
                         f"accepted keys are {', '.join(suite.OVERRIDES)}")
    kwargs = {"action_repeat": s.action_repeat, "episode_env_steps": s.episode_env_steps}
    kwargs.update(overrides)
    repeat = positive_int("action_repeat", kwargs["action_repeat"], f" for {name}")
    env_steps = positive_int("episode_env_steps", kwargs["episode_env_steps"], f" for {name}")
    if env_steps % repeat:
        raise ValueError(f"episode_env_steps={env_steps} is not a multiple of action_repeat="
                         f"{repeat} for {name}: an episode must be a whole number of decisions")
    if s.suite == "dmc":
        return suite.make_task(name, getattr(module, s.factory), kwargs)
    return getattr(module, s.factory)(*s.args, **kwargs)
