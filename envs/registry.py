"""Task names -> environment constructors. `make(name, **overrides)` and `names()`.

Constructors are imported lazily, so that `import envs` pulls in neither MJX nor MetaWorld.
"""

from __future__ import annotations

import importlib
from typing import Any, Callable

from envs.core import Env

# name -> (module, factory attribute); each factory takes the overrides as keyword arguments.
_REGISTRY: dict[str, tuple[str, str]] = {
    "walker-walk": ("envs.dmc.walker", "make_walker_walk"),
    "cheetah-run": ("envs.dmc.cheetah", "make_cheetah_run"),
    "reacher-easy": ("envs.dmc.reacher", "make_reacher_easy"),
    "mw-drawer-open": ("envs.metaworld", "make_drawer_open"),
    "mw-plate-slide": ("envs.metaworld", "make_plate_slide"),
    "mw-reach-wall": ("envs.metaworld", "make_reach_wall"),
    "mw-hammer": ("envs.metaworld", "make_hammer"),
    "mw-door-unlock": ("envs.metaworld", "make_door_unlock"),
    "mw-button-press-wall": ("envs.metaworld", "make_button_press_wall"),
}


def names() -> tuple[str, ...]:
    """All task names, in the paper's order."""
    return tuple(_REGISTRY)


def make(name: str, **overrides: Any) -> Env:
    """Build task `name` with the paper's settings, changed by `overrides`.

    Accepted overrides are each task's keyword arguments (at least `action_repeat` and
    `episode_env_steps`); an unknown name or override key raises ValueError listing the valid ones.
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown environment {name!r}: valid names are {', '.join(_REGISTRY)}")
    module, attr = _REGISTRY[name]
    factory: Callable[..., Env] = getattr(importlib.import_module(module), attr)
    return factory(**overrides)
