"""Functional environments for QT-TDM: MJX ports of three DMC tasks and six MetaWorld tasks."""

from envs.core import Env, State
from envs.registry import make, names

__all__ = ["Env", "State", "make", "names"]
