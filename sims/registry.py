"""Registry of tasks by name: ``make("cartpole")`` builds a task with its default parameters."""

from __future__ import annotations

import importlib
from collections.abc import Callable

from coachlab.sims.base import Task

#: name -> "module:Class" of the task's default constructor.
_TASKS: dict[str, str] = {
    "cartpole": "coachlab.sims.cartpole:CartPole",
    "pendulum": "coachlab.sims.pendulum:Pendulum",
    "wedge": "coachlab.sims.wedge:Wedge",
    "arm": "coachlab.sims.arm:Arm3DoF",
}


def task_names() -> tuple[str, ...]:
    """All registered task names."""
    return tuple(_TASKS)


def make(name: str) -> Task:
    """Build the task registered as ``name`` with default parameters.

    Raises:
        KeyError: For an unknown name; the message lists the known ones.
    """
    if name not in _TASKS:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(_TASKS)}")
    module_name, class_name = _TASKS[name].split(":")
    factory: Callable[[], Task] = getattr(importlib.import_module(module_name), class_name)
    return factory()
