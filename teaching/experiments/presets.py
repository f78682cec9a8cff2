"""The paper's simulated-teacher figures as named experiments (the one home of the presets).

``coachlab experiment --preset NAME`` and ``POST /api/experiments`` with ``"preset": NAME`` both
resolve a preset with :func:`resolve`: the preset's fields, then the fields given on top.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from coachlab.teaching.experiments.spec import ExperimentSpec

_ADVISED = ("coach", "sequential", "simultaneous", "pibb-cma", "teacher")

#: Presets, one per figure of the paper (Celemin et al. 2019) that uses simulated teachers:
#: fields of :class:`ExperimentSpec` (the rest keep their defaults).
PRESETS: dict[str, dict[str, Any]] = {
    "fig4": {"task": "cartpole", "agents": ("cem", "pibb", "pibb-cma"), "rollouts": 1000},
    "fig5": {"task": "cartpole", "agents": _ADVISED, "eta": (0.0,), "rollouts": 300},
    "fig6": {"task": "cartpole", "agents": _ADVISED, "eta": (0.2,), "rollouts": 300},
    "fig7": {"task": "cartpole", "agents": _ADVISED, "eta": (0.4,), "rollouts": 300},
    "fig10": {"task": "pendulum", "agents": _ADVISED, "eta": (0.0,), "rollouts": 300},
    "fig12": {
        "task": "arm",
        "agents": _ADVISED,
        "eta": (0.0,),
        "rollouts": 100,
        "advice_rollouts": 5,
        "coach_episodes": 5,
    },
}


def resolve(preset: str | None, given: Mapping[str, Any]) -> ExperimentSpec:
    """The spec of a preset (or of no preset) with the ``given`` fields on top.

    Args:
        preset: A name of :data:`PRESETS`, or None.
        given: Fields set explicitly (CLI flags given, JSON keys sent); a task is needed unless
            a preset names it, and may not be given with one.

    Raises:
        ValueError: For an unknown preset, a missing or doubled task, or an invalid spec.
    """
    values = {k: v for k, v in given.items() if not (k == "task" and v is None)}
    if preset is None:
        if "task" not in values:
            raise ValueError("give a task (cartpole, pendulum, wedge, arm) or a preset")
        return ExperimentSpec(**values)
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    if "task" in values:
        raise ValueError("give either a task or a preset, not both")
    return ExperimentSpec(**{**PRESETS[preset], **values})
