"""The ``/api/experiments`` wire models; the request body is generated from the spec.

:data:`ExperimentCreate` (the body of ``POST /api/experiments``) has one field per field of
:class:`~coachlab.teaching.experiments.spec.ExperimentSpec` and
:class:`~coachlab.teaching.experiments.spec.Placement`, with the same name, default, bounds and
help text, plus ``preset``: exactly the options of ``coachlab experiment``. The pydantic bounds
give 422s that name the field; the spec checks the same bounds again for every other caller.
"""

from __future__ import annotations

from dataclasses import MISSING
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

from coachlab.server.auth import AUTH_ERRORS, ErrorOut
from coachlab.teaching.experiments.presets import PRESETS, resolve
from coachlab.teaching.experiments.spec import (
    ExperimentSpec,
    FieldInfo,
    Placement,
    spec_fields,
)

Status = Literal["queued", "running", "done", "failed", "cancelled", "interrupted"]


def _body_field(info: FieldInfo) -> tuple[Any, Any]:
    """The pydantic ``(annotation, Field)`` of a spec field.

    A required field may come from a preset, so it is optional in the body.
    """
    opt = info.option
    value: Any = info.kind if opt.choices is None else Literal[opt.choices]
    bounds = {k: getattr(opt, k) for k in ("ge", "gt", "le") if getattr(opt, k) is not None}
    default = None if info.default is MISSING else info.default
    if info.is_list:
        item = Annotated[value, Field(**bounds)] if bounds else value
        annotation: Any = list[item]  # type: ignore[valid-type]
        limits = {"min_length": 1, "max_length": opt.max_len}
        default = None if default is None else list(default)
    else:
        annotation = value
        limits = {**bounds, "max_length": opt.max_len}
    if info.optional or info.required:
        annotation = annotation | None
    limits = {k: v for k, v in limits.items() if v is not None}
    return annotation, Field(default=default, description=opt.help, **limits)


class _ExperimentBody(BaseModel):
    """Base of :data:`ExperimentCreate`: the generated fields plus the way to the spec."""

    model_config = ConfigDict(extra="forbid")

    def to_spec(self) -> ExperimentSpec:
        """The experiment spec: the preset (if any) with the fields sent on top.

        Raises:
            ValueError: For combinations pydantic cannot see (no task and no preset, ...).
        """
        names = {info.name for info in spec_fields(ExperimentSpec)}
        sent = self.model_dump(include=names, exclude_unset=True)
        return resolve(getattr(self, "preset"), sent)  # noqa: B009 - a generated field

    def to_placement(self) -> Placement:
        """Where the blocks run (ValueError: an address without the Ray executor)."""
        names = {info.name for info in spec_fields(Placement)}
        return Placement(**self.model_dump(include=names))


ExperimentCreate = create_model(  # type: ignore[call-overload]
    "ExperimentCreate",
    __base__=_ExperimentBody,
    __doc__="Body of ``POST /api/experiments``: the options of ``coachlab experiment``.",
    preset=(
        Literal[tuple(PRESETS)] | None,
        Field(default=None, description="a paper figure; the other fields change it"),
    ),
    **{
        info.name: _body_field(info)
        for cls in (ExperimentSpec, Placement)
        for info in spec_fields(cls)
    },
)


class Progress(BaseModel):
    """How far an experiment is."""

    done: int = Field(description="Rollouts done (runs x rollouts, all agents and etas).")
    total: int = Field(description="Rollouts of the whole experiment.")
    fraction: float = Field(description="done / total.")
    elapsed_s: float | None = Field(description="Time since it (last) started running [s].")
    eta_s: float | None = Field(description="Estimated time to completion [s]; None if unknown.")


class ExperimentPublic(BaseModel):
    """An experiment's state."""

    id: str
    status: Status = Field(
        description="queued, running, done, failed, cancelled, or interrupted (the server "
        "stopped while it ran; resumed at the next start unless COACHLAB_RESUME_EXPERIMENTS=0)."
    )
    created_at: float = Field(description="Seconds since the epoch.")
    started_at: float | None
    finished_at: float | None
    spec: dict[str, Any] = Field(description="The full experiment spec, defaults filled in.")
    executor: str
    progress: Progress
    error: str | None = Field(description="Why it failed, was cancelled or interrupted.")
    n_resumes: int = Field(description="Times it was resumed after a server restart.")
    wall_time_s: float | None = Field(description="Compute time of the finished run [s].")
    plots: list[str] = Field(description="Plot names (GET .../plots/{name}.png), once done.")
    links: dict[str, str] = Field(description="Paths of its result endpoints.")


class CurvesPublic(BaseModel):
    """``curves.csv`` as JSON: the same rows as the CSV (and the CLI's file)."""

    columns: list[str] = Field(
        description="agent, eta, run, rollout, cost, policy_cost, n_feedback."
    )
    rows: list[tuple[str, float, int, int, float, float | None, int]] = Field(
        description="One row per (agent, eta, run, rollout), at full precision (the CSV has 6 "
        "significant digits); policy_cost null where the mean policy was not evaluated "
        "(between PS updates)."
    )


class AgentSummary(BaseModel):
    """Summary of one agent at one eta (plus ``speedup_vs_<reference>`` when computable)."""

    model_config = ConfigDict(extra="allow")

    final_cost_mean: float
    final_cost_std: float
    final_policy_cost_mean: float | None = None
    rollouts_to_threshold: int | None = None
    feedback_steps_total_mean: float


class Threshold(BaseModel):
    """The cost threshold speed-ups are measured at."""

    value: float
    definition: str
    reference_agent: str
    reference_rollouts: int | None


class EtaSummary(BaseModel):
    """Results at one mistake probability."""

    agents: dict[str, AgentSummary]
    threshold: Threshold | None = None


class SummaryPublic(BaseModel):
    """The content of ``summary.json``."""

    coachlab_version: str
    python: str
    numpy: str
    spec: dict[str, Any]
    teacher_cost: float | None
    wall_time_s: float
    results: dict[str, EtaSummary] = Field(description="Keyed by eta as written in the CSV.")


class PlotList(BaseModel):
    """Plot names of an experiment."""

    plots: list[str]


class SimulatedTeacherIn(BaseModel):
    """Body of ``POST /api/sessions/{id}/simulated-teacher``: the teacher's parameters."""

    model_config = ConfigDict(extra="forbid")

    client: str = Field(default="unknown", max_length=64, description="e.g. coachlab-teacher/0.1")
    eta: float = Field(ge=0, le=1, description="Mistake probability (eq. 13).")
    epsilon0: float = Field(default=0.6, ge=0, le=1, description="Initial advice probability.")
    epsilon_decay: float = Field(default=0.95, gt=0, le=1, description="Per-episode decay.")
    delay_ms: float = Field(default=0.0, ge=0, le=5000, description="Reaction delay [ms].")
    jitter_ms: float = Field(default=0.0, ge=0, le=5000, description="Delay jitter [ms].")
    max_rate: float = Field(default=10.0, gt=0, le=50, description="Most presses per second.")
    hold_ms: float = Field(default=40.0, ge=0, le=1000, description="Key hold time [ms].")
    teacher: str = Field(default="auto", max_length=32, description="Teacher policy kind.")
    tolerance: float = Field(
        default=0.0, ge=0, le=100, description="Perception tolerance [action units] (0: eq. 12)."
    )
    seed: int | None = Field(default=None, description="Seed of the teacher's randomness.")


class SimulatedTeacherPublic(BaseModel):
    """A simulated teacher recorded for a session."""

    session_id: str
    created_at: float
    client: str
    config: dict[str, Any]


ERRORS: dict[int | str, dict[str, Any]] = AUTH_ERRORS
NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorOut, "description": "No experiment with this id."}
}
NOT_DONE: dict[int | str, dict[str, Any]] = {
    409: {"model": ErrorOut, "description": "Results exist only once the experiment is done."}
}
