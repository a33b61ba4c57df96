"""The task suite, installed as ``rlvlmf_jax.envs``: ``make(name)`` and ``names()``."""

from __future__ import annotations

import importlib
from typing import Any

from rlvlmf_jax.envs.base import FrameState, Task

# name -> "module:Class", imported on first use so that `rlvlmf tasks` stays fast.
_REGISTRY: dict[str, str] = {
    "cartpole": "rlvlmf_jax.envs.cartpole:CartPole",
    "drawer-open": "rlvlmf_jax.envs.drawer_open:DrawerOpen",
    "soccer": "rlvlmf_jax.envs.soccer:Soccer",
    "sweep-into": "rlvlmf_jax.envs.sweep_into:SweepInto",
    "rope-straighten": "rlvlmf_jax.envs.rope_straighten:RopeStraighten",
    "cloth-fold": "rlvlmf_jax.envs.cloth_fold:ClothFold",
    "pass-water": "rlvlmf_jax.envs.pass_water:PassWater",
}


def register(name: str, target: str) -> None:
    """Adds a task: ``target`` is ``"package.module:ClassName"``."""
    _REGISTRY[name] = target


def names() -> list[str]:
    """Names of every registered task, sorted."""
    return sorted(_REGISTRY)


def task_class(name: str) -> type[Task]:
    if name not in _REGISTRY:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(names())}")
    module, cls = _REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), cls)


def make(name: str, **kwargs: Any) -> Task:
    """Builds task ``name``; keyword arguments go to the task's constructor."""
    return task_class(name)(**kwargs)


__all__ = ["FrameState", "Task", "make", "names", "register", "task_class"]
