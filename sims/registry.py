"""Registry of tasks by name: ``make("cartpole")`` builds a task with its default parameters.

Three kinds of names:

- the built-in tasks (``cartpole``, ``pendulum``, ``wedge``, ``arm``);
- tasks of installed packages, found through the ``coachlab.tasks`` entry-point group: an entry
  ``mytask = "mypkg.mytask:MyTask"`` (a class or factory called with no arguments) adds the task
  ``mytask`` without touching coachlab (docs/tasks.md);
- ``gym:ENV_ID`` (with optional ``?options``): any Gymnasium env with a Box action space
  (:mod:`coachlab.sims.gymnasium_task`).

:func:`check_name` validates a name for every entry point of coachlab (sessions, studies,
experiments): an unknown name raises :class:`UnknownTaskError`, a ``gym:`` name that cannot be
built raises :class:`~coachlab.sims.gymnasium_task.GymTaskError`; both are ``ValueError``.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Iterable
from functools import lru_cache
from importlib.metadata import EntryPoint, entry_points
from urllib.parse import urlencode

from coachlab.sims.base import Task

log = logging.getLogger(__name__)

#: Entry-point group an installed package registers its tasks in.
ENTRY_POINT_GROUP = "coachlab.tasks"

#: Prefix of Gymnasium env tasks (:mod:`coachlab.sims.gymnasium_task`).
GYM_PREFIX = "gym:"

#: name -> "module:Class" of the built-in tasks' default constructors.
_TASKS: dict[str, str] = {
    "cartpole": "coachlab.sims.cartpole:CartPole",
    "pendulum": "coachlab.sims.pendulum:Pendulum",
    "wedge": "coachlab.sims.wedge:Wedge",
    "arm": "coachlab.sims.arm:Arm3DoF",
}


class UnknownTaskError(KeyError, ValueError):
    """No task of that name (a KeyError for old callers, a ValueError for validation)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unknown task"


_injected: list[EntryPoint] | None = None


def set_plugin_entry_points(eps: Iterable[EntryPoint] | None) -> None:
    """Use ``eps`` instead of the installed distributions' entry points (None: go back).

    For tests and embedding; the entry points are loaded exactly as installed ones are.
    """
    global _injected
    _injected = None if eps is None else list(eps)
    plugin_entry_points.cache_clear()


@lru_cache(maxsize=1)
def plugin_entry_points() -> dict[str, EntryPoint]:
    """The ``coachlab.tasks`` entry points by task name (built-in names cannot be taken)."""
    eps = _injected if _injected is not None else list(entry_points(group=ENTRY_POINT_GROUP))
    out: dict[str, EntryPoint] = {}
    for ep in eps:
        if ep.group != ENTRY_POINT_GROUP:
            continue
        if ep.name in _TASKS or ep.name.startswith(GYM_PREFIX) or ep.name in out:
            log.warning("task plugin %s = %s ignored: the name is taken", ep.name, ep.value)
            continue
        out[ep.name] = ep
    return out


def reload_plugins() -> None:
    """Forget the discovered plugins (e.g. after installing a package in this process)."""
    plugin_entry_points.cache_clear()


def task_names() -> tuple[str, ...]:
    """All named tasks: built-in ones, then plugins (``gym:ENV_ID`` names are open-ended)."""
    return (*_TASKS, *plugin_entry_points())


def is_gym(name: str) -> bool:
    """Whether ``name`` is a ``gym:ENV_ID`` task."""
    return name.startswith(GYM_PREFIX)


def check_name(name: str) -> str:
    """Validate a task name (building a ``gym:`` task once to check its spaces).

    Returns:
        ``name``.

    Raises:
        UnknownTaskError: For a name that is neither built in, a plugin nor ``gym:``.
        GymTaskError: For a ``gym:`` task that cannot be built (the message says why).
    """
    if is_gym(name):
        _gym_task_check(name)
        return name
    if name not in task_names():
        raise UnknownTaskError(
            f"unknown task {name!r}; known tasks: {', '.join(task_names())}, or "
            f"{GYM_PREFIX}ENV_ID for a Gymnasium env with a Box action space"
        )
    return name


@lru_cache(maxsize=64)
def _gym_task_check(name: str) -> None:
    from coachlab.sims.gymnasium_task import GymTask  # noqa: PLC0415 (lazy: gym envs only)

    GymTask(name)


def make(name: str) -> Task:
    """Build the task registered as ``name`` with default parameters.

    Raises:
        UnknownTaskError: For an unknown name (a KeyError); the message lists the known ones.
        GymTaskError: For a ``gym:`` name that cannot be built (a ValueError).
        TypeError: If a plugin's entry point does not build a task.
    """
    if is_gym(name):
        from coachlab.sims.gymnasium_task import GymTask  # noqa: PLC0415

        gym_task: Task = GymTask(name)  # type: ignore[assignment]
        return gym_task
    if name in _TASKS:
        module_name, class_name = _TASKS[name].split(":")
        factory: Callable[[], Task] = getattr(importlib.import_module(module_name), class_name)
        return factory()
    plugin = plugin_entry_points().get(name)
    if plugin is None:
        check_name(name)  # raises with the list of known names
    assert plugin is not None
    task = plugin.load()()
    for attr in ("spec", "reset", "step", "step_cost", "is_failed", "observe", "scene"):
        if not hasattr(task, attr):
            raise TypeError(f"task plugin {name} = {plugin.value} built {task!r} without {attr}")
    if task.spec.name != name:
        raise TypeError(f"task plugin {name} = {plugin.value} has spec.name {task.spec.name!r}")
    built: Task = task
    return built


def with_options(name: str, options: Iterable[str]) -> str:
    """``name`` with ``KEY=VALUE`` options (``--task-option``) appended as its query string.

    ``with_options("gym:Pendulum-v1", ["centres=5"])`` is ``"gym:Pendulum-v1?centres=5"``.

    Raises:
        ValueError: For an option without ``=``, or options on a task that is not ``gym:``.
    """
    pairs = []
    for option in options:
        key, sep, value = option.partition("=")
        if not sep or not key:
            raise ValueError(f"expected KEY=VALUE, got {option!r}")
        pairs.append((key, value))
    if not pairs:
        return name
    if not is_gym(name):
        raise ValueError(f"only {GYM_PREFIX}ENV_ID tasks take options, not {name!r}")
    joiner = "&" if "?" in name else "?"
    return name + joiner + urlencode(pairs, safe=",")


def module_of(name: str) -> str | None:
    """The module that defines the task ``name`` (None for ``gym:`` tasks)."""
    if is_gym(name):
        return None
    if name in _TASKS:
        return _TASKS[name].split(":")[0]
    plugin = plugin_entry_points().get(name)
    return plugin.module if plugin is not None else None
