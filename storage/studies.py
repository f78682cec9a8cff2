"""User studies: the study definition schema, built-in questionnaires, participants and their flow.

A study definition (YAML, JSON or a dict) is validated into :class:`StudyDefinition`; errors name
the field (``conditions[1].agent``) and, for YAML, its line. Participants get unguessable invite
tokens of which only the sha256 is stored, a condition order from
:mod:`coachlab.teaching.latin`, and walk a fixed flow of :class:`Step` (consent, optional
practice, each condition followed by its questionnaires, the final questionnaires, done) whose
index is stored, so a reload or a dropped connection resumes where they were.

Everything here is synchronous SQLAlchemy on an :class:`~sqlalchemy.Engine`; the server calls it
from worker threads. The study tables are written directly, not through the background writer.
"""

from __future__ import annotations

import hashlib
import json
import math
import random
import re
import secrets
import time
import urllib.parse
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields, is_dataclass
from typing import Any, Literal, get_type_hints

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from sqlalchemy import Engine, delete, func, select
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session

from coachlab import __version__
from coachlab.sims.registry import check_name, is_gym, make, task_names
from coachlab.storage.models import (
    ControlEventRow,
    DelayCalibrationRow,
    EpisodeRow,
    FeedbackEventRow,
    ParticipantRow,
    QuestionnaireAnswerRow,
    QuestionnaireResponseRow,
    StepSampleRow,
    StudyEventRow,
    StudyRow,
    StudyRunRow,
    TeachingSessionRow,
)
from coachlab.teaching.latin import Counterbalance, condition_order, participant_seed
from coachlab.teaching.session import SessionConfig

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\- ]{0,63}$"
ID_PATTERN = r"^[A-Za-z0-9_\-]{1,64}$"
#: SessionConfig fields a condition may set in ``params`` (the rest come from the study).
CONDITION_PARAMS = frozenset(
    f.name
    for f in fields(SessionConfig)
    if f.name
    not in {"task", "agent", "mode", "seed", "max_episodes", "sample_every", "calibration_id"}
)
#: Most participants one request may add.
MAX_NEW_PARTICIPANTS = 500
#: Largest study file [characters] (the REST endpoints also cap the body at 256 KiB).
MAX_DEFINITION_CHARS = 256 * 1024
#: Most YAML aliases (``*name``) in a study file.
MAX_YAML_ALIASES = 100
#: Most values a study file may expand to once its aliases are resolved.
MAX_YAML_NODES = 20_000


# --------------------------------------------------------------------------- errors


class StudyError(Exception):
    """Base of the study errors; ``status`` is the HTTP status the server answers with."""

    status = 400


class NotFound(StudyError):
    """No such study / participant (or not visible to the caller)."""

    status = 404


class Conflict(StudyError):
    """The request contradicts the current state (duplicate name, running sessions, ...)."""

    status = 409


class Full(Conflict):
    """The open link admitted its ``max_participants`` already."""


class Gone(StudyError):
    """An expired invite link."""

    status = 410


class InvalidInput(StudyError):
    """Invalid input; ``field`` says where."""

    status = 422

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field


@dataclass(frozen=True)
class FieldError:
    """One problem of a study definition.

    Attributes:
        path: Where, e.g. ``conditions[1].agent`` (empty for the whole document).
        message: What is wrong.
        line: 1-based line in the source file (YAML/JSON text only), when known.
    """

    path: str
    message: str
    line: int | None = None

    def __str__(self) -> str:
        where = self.path or "(document)"
        at = f" (line {self.line})" if self.line else ""
        return f"{where}{at}: {self.message}"


class DefinitionError(InvalidInput):
    """An invalid study definition; ``errors`` lists every problem found."""

    def __init__(self, errors: Sequence[FieldError], source: str = "") -> None:
        self.errors = list(errors)
        prefix = f"{source}: " if source else ""
        super().__init__(prefix + "; ".join(str(e) for e in self.errors))
        self.field = self.errors[0].path if self.errors else None


# --------------------------------------------------------------------------- definition schema


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", str_strip_whitespace=True)


def _check_params(params: dict[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(params) - CONDITION_PARAMS)
    if unknown:
        raise ValueError(
            f"unknown parameter(s) {', '.join(unknown)}; "
            f"allowed: {', '.join(sorted(CONDITION_PARAMS))}"
        )
    return params


def _check_task_params(task: str, value: Any) -> None:
    """``params.task_params`` must name fields of the task's parameter dataclass, with numbers.

    Raises:
        ValueError: Naming the first bad key or value.
    """
    if not isinstance(value, dict):
        raise ValueError("params.task_params must be a mapping {parameter: number}")
    params = getattr(make(task), "params", None)
    if params is None or not is_dataclass(params) or isinstance(params, type):
        raise ValueError(f"task {task!r} has no parameters to override")
    hints = get_type_hints(type(params))
    for key, v in value.items():
        if key not in hints:
            raise ValueError(
                f"params.task_params: task {task!r} has no parameter {key!r}; "
                f"known: {', '.join(sorted(hints))}"
            )
        want = hints[key]
        is_number = isinstance(v, int | float) and not isinstance(v, bool)
        if want is int and not (is_number and float(v).is_integer()):
            raise ValueError(f"params.task_params.{key}: must be an integer, got {v!r}")
        if want is float and not (is_number and math.isfinite(v)):
            raise ValueError(f"params.task_params.{key}: must be a finite number, got {v!r}")
        if want is bool and not isinstance(v, bool):
            raise ValueError(f"params.task_params.{key}: must be true or false, got {v!r}")
        if want not in (int, float, bool):
            raise ValueError(f"params.task_params.{key}: cannot be overridden")


class TeachingDef(_Strict):
    """What is taught in a condition or the practice."""

    task: str = "cartpole"
    """Task registry name (cartpole, pendulum, wedge, arm)."""
    agent: Literal["coach", "sequential", "simultaneous", "robust"] = "coach"
    """Learner: COACH, Sequential COACH+PS or Simultaneous COACH+PS."""
    mode: Literal["teach", "teleop"] = "teach"
    """teach (keys are corrections) or teleop (keys drive the actuator, paper Table 2)."""
    episodes: int | None = Field(default=None, ge=1, le=10_000)
    """Episodes in this condition (the session finishes after them)."""
    minutes: float | None = Field(default=None, gt=0, le=240)
    """Or: minutes in this condition (the participant may go on once they have passed)."""
    params: dict[str, Any] = Field(default_factory=dict)
    """SessionConfig overrides, e.g. ``n_coach_episodes``, ``max_steps``, ``beta``."""
    instructions: str = Field(default="", max_length=5000)
    """Shown to the participant before and while teaching (after the task's built-in text)."""
    label: str = Field(default="", max_length=64)
    """What participants see as this block's name (e.g. "Robot A"); empty = "Part 2 of 3"."""
    view: Literal["3d", "2d"] = "3d"
    """The participant's view of the robot: viser's 3-D scene or the 2-D side view."""
    show_cost_curve: bool = True
    """Show the participant the learning curve (cost per episode)."""
    allow_pause: bool = False
    """Allow Pause and Restart episode (studies refuse them by default: the clock stays fair)."""
    countdown: int = Field(default=3, ge=0, le=10)
    """Seconds of 3-2-1 countdown after the participant presses Space to start an episode."""
    min_minutes: float | None = Field(default=None, gt=0, le=240)
    """With ``episodes``: also run at least this long (connected, unpaused time) [min]."""

    @field_validator("task")
    @classmethod
    def _known_task(cls, value: str) -> str:
        check_name(value)
        return value

    @field_validator("params")
    @classmethod
    def _known_params(cls, value: dict[str, Any]) -> dict[str, Any]:
        return _check_params(value)

    @model_validator(mode="after")
    def _budget_and_config(self) -> TeachingDef:
        if self.episodes is None and self.minutes is None:
            raise ValueError("give episodes or minutes")
        if self.episodes is not None and self.minutes is not None:
            raise ValueError("give episodes or minutes, not both")
        if self.min_minutes is not None and self.episodes is None:
            raise ValueError("min_minutes goes with episodes (with minutes the time is the budget)")
        if "task_params" in self.params:
            _check_task_params(self.task, self.params["task_params"])
        try:
            self.session_config(0, sample_every=10)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"params: {exc}") from exc
        return self

    def session_config(self, seed: int, *, sample_every: int) -> SessionConfig:
        """The teaching session configuration for this condition with ``seed``.

        The session stops by itself after ``episodes`` unless a minimum duration keeps it going
        (the study then stops it once both are met).
        """
        values = dict(self.params)
        if values.get("error_magnitude") is not None:
            values["error_magnitude"] = tuple(float(e) for e in values["error_magnitude"])
        return SessionConfig(
            task=self.task,
            agent=self.agent,
            mode=self.mode,
            seed=seed,
            max_episodes=self.episodes if self.min_minutes is None else None,
            sample_every=sample_every,
            **values,
        )

    def budget_s(self) -> float | None:
        """The running time after which the session stops [s] (``minutes``), or None."""
        return None if self.minutes is None else self.minutes * 60.0

    def min_s(self) -> float:
        """The least running time before the block is complete [s]."""
        if self.minutes is not None:
            return self.minutes * 60.0
        return 0.0 if self.min_minutes is None else self.min_minutes * 60.0

    def is_complete(self, n_episodes: int, running_s: float) -> bool:
        """Whether a block with ``n_episodes`` finished episodes in ``running_s`` is done."""
        if self.episodes is not None and n_episodes < self.episodes:
            return False
        return running_s >= self.min_s() - 1e-9


class ConditionDef(TeachingDef):
    """One experimental condition."""

    name: str = Field(pattern=NAME_PATTERN)
    """Unique name within the study (used in exports)."""


class CalibrationDef(_Strict):
    """A reaction-delay calibration in the practice (``coachlab.learners.delay``)."""

    trials: int = Field(default=12, ge=5, le=30)
    """Number of trials (press Space when the marker jumps across the line)."""
    apply: bool = True
    """Credit the participant's conditions with the estimated delay (false: only measure it).
    A condition whose ``params`` set ``credit_low``, ``credit_high``, ``immediate_credit`` or
    ``delay_median`` keeps what it sets."""
    is_required: bool = True
    """The practice cannot be finished (only skipped, if skippable) before the calibration ran."""


#: Condition params that fix the credit themselves (a calibration does not override them).
CREDIT_PARAMS = frozenset(
    {"credit_low", "credit_high", "immediate_credit", "delay_median", "delay_spread"}
)

#: Tasks a participant cannot teach with the default credit window, and why (measured).
DEFAULT_CREDIT_FAILS: dict[str, str] = {
    "pendulum": (
        "the default 0.2-0.6 s credit window spans about half a swing, whose states need "
        "opposite pushes; with it the human-paced simulated teacher's pupil learned nothing in "
        "3 minutes, with a calibrated delay it swung up (docs/reproduction.md, live teaching "
        "benchmark at speed 1)"
    ),
}


class PracticeDef(TeachingDef):
    """An optional practice block before the conditions (not counterbalanced).

    Defined by time (``minutes``) or by episodes (default 2), optionally with a minimum
    duration (``min_minutes``), so a task with short episodes still gives time to try the keys.
    """

    is_skippable: bool = True
    """Whether the participant may skip it."""
    calibration: CalibrationDef | None = None
    """A delay calibration before the practice's episodes (None: none; the default credit)."""

    @model_validator(mode="before")
    @classmethod
    def _default_episodes(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("episodes") is None and data.get("minutes") is None:
            return {**data, "episodes": 2}
        return data


class ItemDef(_Strict):
    """One questionnaire item."""

    id: str = Field(pattern=ID_PATTERN)
    text: str = Field(min_length=1, max_length=2000)
    type: Literal["likert", "text", "slider", "choice"] = "likert"
    scale: int = Field(default=7, ge=2, le=11)
    """likert: number of points, answers 1..scale."""
    low_label: str = ""
    high_label: str = ""
    min: float = 0
    """slider: smallest value."""
    max: float = 100
    """slider: largest value."""
    step: float = Field(default=5, gt=0)
    """slider: answers are min + k * step."""
    max_length: int = Field(default=2000, ge=1, le=20_000)
    """text: most characters."""
    options: list[str] = Field(default_factory=list, max_length=50)
    """choice: the options (one may be picked; the answer is the option's text)."""
    is_required: bool = True

    @model_validator(mode="after")
    def _range(self) -> ItemDef:
        if self.type == "slider" and self.max <= self.min:
            raise ValueError("slider needs max > min")
        if self.type == "choice":
            if len(self.options) < 2:
                raise ValueError("a choice item needs at least 2 options")
            if len(set(self.options)) != len(self.options):
                raise ValueError("choice options must differ")
            if any(not o.strip() or len(o) > 500 for o in self.options):
                raise ValueError("choice options must be 1-500 characters")
        elif self.options:
            raise ValueError("options go with type: choice")
        return self


class QuestionnaireDef(_Strict):
    """A questionnaire: built-in SUS / raw NASA-TLX, or custom Likert/text/slider items."""

    name: str = Field(pattern=ID_PATTERN)
    kind: Literal["sus", "nasa_tlx", "custom"] = "custom"
    when: Literal["after_each_condition", "end"] = "after_each_condition"
    title: str = ""
    items: list[ItemDef] = Field(default_factory=list)

    @model_validator(mode="after")
    def _items(self) -> QuestionnaireDef:
        if self.kind == "custom" and not self.items:
            raise ValueError("a custom questionnaire needs items")
        if self.kind != "custom" and self.items:
            raise ValueError(f"{self.kind} has built-in items; remove 'items'")
        ids = [i.id for i in self.items]
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise ValueError(f"duplicate item ids: {', '.join(dupes)}")
        return self

    def resolved_items(self) -> list[ItemDef]:
        """The items (built-in ones for SUS and NASA-TLX)."""
        if self.kind == "sus":
            return SUS_ITEMS
        if self.kind == "nasa_tlx":
            return TLX_ITEMS
        return self.items

    def display_title(self) -> str:
        """Title shown to participants."""
        if self.title:
            return self.title
        # Never the internal name: participants may read it as a hint about the condition.
        return {"sus": "System Usability Scale", "nasa_tlx": "NASA Task Load Index"}.get(
            self.kind, "Questionnaire"
        )


class RecruitmentDef(_Strict):
    """An open study link for a recruitment platform (Prolific, or any that passes ids in the URL).

    ``/s/<study id>?PROLIFIC_PID=...&STUDY_ID=...&SESSION_ID=...`` creates a participant on
    arrival, keeps the three ids with them, and refuses a second run of the same participant id.
    At the end the page sends the participant to ``completion_url``.
    """

    is_open: bool = True
    """Whether the open link admits new participants."""
    participant_param: str = Field(default="PROLIFIC_PID", pattern=ID_PATTERN)
    """Query parameter with the platform's participant id (required on the open link)."""
    study_param: str = Field(default="STUDY_ID", pattern=ID_PATTERN)
    """Query parameter with the platform's study id (kept if present)."""
    session_param: str = Field(default="SESSION_ID", pattern=ID_PATTERN)
    """Query parameter with the platform's session id (kept if present)."""
    completion_url: str | None = Field(default=None, max_length=2000)
    """Where the finished participant is sent; ``{code}`` is replaced by the completion code,
    e.g. ``https://app.prolific.com/submissions/complete?cc={code}``."""
    per_participant_codes: bool = False
    """Give every participant their own random completion code (instead of ``completion_code``)."""
    max_participants: int | None = Field(default=None, ge=1, le=100_000)
    """Most participants the open link admits (e.g. the places of the Prolific study; None: no
    limit). Later arrivals are told the study is full; invites made by the researcher do not
    count."""

    @field_validator("completion_url")
    @classmethod
    def _http_url(cls, value: str | None) -> str | None:
        if value is not None and not re.match(r"^https?://[^\s]+$", value):
            raise ValueError("must be an http:// or https:// URL without spaces")
        return value


class StudyDefinition(_Strict):
    """A whole study, as written in ``study.yaml``."""

    name: str = Field(pattern=NAME_PATTERN)
    title: str = Field(default="", max_length=200)
    """The heading participants see (the name is the researcher's; empty = "Study")."""
    description: str = Field(default="", max_length=10_000)
    consent: str = Field(min_length=1, max_length=50_000)
    """Consent text; participants must agree before anything is recorded."""
    conditions: list[ConditionDef] = Field(min_length=1, max_length=12)
    counterbalance: Counterbalance = "balanced"
    """balanced (Williams Latin square), random or fixed (the listed order)."""
    practice: PracticeDef | None = None
    questionnaires: list[QuestionnaireDef] = Field(default_factory=list)
    seed: int | None = Field(default=None, ge=0, lt=2**31)
    """Seeds the orders (random) and every session; None picks one at creation."""
    invite_expires_days: float | None = Field(default=None, gt=0)
    thanks: str = Field(default="Thank you for taking part!", max_length=10_000)
    completion_code: str | None = Field(default=None, max_length=64)
    """Shown at the end (e.g. for a recruiting platform)."""
    recruitment: RecruitmentDef | None = None
    """An open link for a recruitment platform (see :class:`RecruitmentDef`)."""
    instructions: dict[str, str] = Field(default_factory=dict)
    """Per task, replaces the built-in instructions (:data:`TASK_INSTRUCTIONS`), e.g.
    ``{cartpole: "..."}``."""
    key_labels: dict[str, dict[str, str]] = Field(default_factory=dict)
    """Per task, replaces the plain key labels shown to participants, e.g.
    ``{cartpole: {ArrowLeft: "push left"}}``."""

    @field_validator("instructions", "key_labels")
    @classmethod
    def _known_tasks(cls, value: dict[str, Any]) -> dict[str, Any]:
        unknown = sorted(t for t in set(value) - set(task_names()) if not is_gym(t))
        if unknown:
            raise ValueError(
                f"unknown task(s) {', '.join(unknown)}; known: {', '.join(task_names())}"
            )
        for text in value.values():
            if isinstance(text, str) and len(text) > 5000:
                raise ValueError("at most 5000 characters")
        return value

    def task_instructions(self, task: str) -> str:
        """The instructions participants read for ``task`` (the study's, else built-in)."""
        return self.instructions.get(task, TASK_INSTRUCTIONS.get(task, ""))

    def task_key_labels(self, task: str) -> dict[str, str]:
        """Plain key labels for ``task``: built-in ones updated by the study's."""
        return {**TASK_KEY_LABELS.get(task, {}), **self.key_labels.get(task, {})}

    def completion_code_for(self, participant: ParticipantRow) -> str | None:
        """The completion code a participant is shown (their own, else the study's)."""
        return participant.completion_code or self.completion_code

    def completion_url_for(self, participant: ParticipantRow) -> str | None:
        """The URL a finished participant is sent to (None: stay on the thank-you page)."""
        if self.recruitment is None or not self.recruitment.completion_url:
            return None
        code = urllib.parse.quote(self.completion_code_for(participant) or "", safe="")
        return self.recruitment.completion_url.replace("{code}", code)

    @model_validator(mode="after")
    def _unique(self) -> StudyDefinition:
        for what, names in (
            ("condition", [c.name for c in self.conditions]),
            ("questionnaire", [q.name for q in self.questionnaires]),
        ):
            dupes = sorted({n for n in names if names.count(n) > 1})
            if dupes:
                raise ValueError(f"duplicate {what} names: {', '.join(dupes)}")
        return self

    @property
    def tasks(self) -> list[str]:
        """Tasks used by the conditions, in first-use order."""
        return list(dict.fromkeys(c.task for c in self.conditions))

    def advisories(self) -> list[str]:
        """What in this valid definition will probably not work as meant, one line per finding.

        A taught condition on a task in :data:`DEFAULT_CREDIT_FAILS` credits with the default
        window unless the practice calibrates the participant (and applies it) or the condition
        fixes its own credit (:data:`CREDIT_PARAMS`).
        """
        calibrated = (
            self.practice is not None
            and self.practice.calibration is not None
            and self.practice.calibration.apply
        )
        out = []
        for c in self.conditions:
            why = DEFAULT_CREDIT_FAILS.get(c.task)
            if why and c.mode == "teach" and not calibrated and not CREDIT_PARAMS & set(c.params):
                out.append(
                    f"condition {c.name!r} ({c.task}) teaches with the default credit: {why}; "
                    "add practice.calibration (docs/studies.md, section 3) or set its credit "
                    "in params"
                )
        return out

    def condition(self, name: str) -> ConditionDef:
        """The condition called ``name``.

        Raises:
            KeyError: If there is none.
        """
        for c in self.conditions:
            if c.name == name:
                return c
        raise KeyError(name)

    def questionnaire(self, name: str) -> QuestionnaireDef:
        """The questionnaire called ``name``.

        Raises:
            KeyError: If there is none.
        """
        for q in self.questionnaires:
            if q.name == name:
                return q
        raise KeyError(name)


# --------------------------------------------------------------------------- built-in texts

_CORRECTION = (
    "You do not steer the robot yourself: it has its own controller, which learns. When you see "
    "it doing something wrong, press an arrow key to tell it which way it should have moved "
    "(a correction). A short tap is one correction. It learns from your corrections, so it "
    "should get better over the episodes. An episode ends when the robot fails or its time is "
    "up; then press Space for the next one."
)
#: Built-in participant instructions per task (a study overrides them with ``instructions``).
TASK_INSTRUCTIONS: dict[str, str] = {
    "cartpole": (
        "A cart carries a pole on a hinge. The goal is to keep the pole upright and the cart "
        "near the middle of the track. " + _CORRECTION
    ),
    "pendulum": (
        "A motor turns a pendulum that hangs down. The goal is to swing it up and hold it "
        "upright; the motor is too weak to lift it in one go, so it must swing back and forth. "
        + _CORRECTION
    ),
    "wedge": (
        "A wedge stands on its edge and is balanced by a spinning wheel. The goal is to keep the "
        "wedge upright. " + _CORRECTION
    ),
    "arm": (
        "A robot arm with three joints should reach the target. Up and down pick a joint; left "
        "and right correct the picked joint. " + _CORRECTION
    ),
}
#: Plain key labels per task for the participant's key legend.
TASK_KEY_LABELS: dict[str, dict[str, str]] = {
    "cartpole": {"ArrowLeft": "nudge the cart left", "ArrowRight": "nudge the cart right"},
    "wedge": {"ArrowLeft": "tip the wedge left", "ArrowRight": "tip the wedge right"},
    "pendulum": {
        "ArrowLeft": "push the weight left",
        "ArrowRight": "push the weight right",
        "ArrowUp": "push the weight up",
        "ArrowDown": "push the weight down",
    },
    "arm": {
        "ArrowLeft": "move the picked joint one way",
        "ArrowRight": "move the picked joint the other way",
        "ArrowUp": "pick the previous joint",
        "ArrowDown": "pick the next joint",
    },
}


# --------------------------------------------------------------------------- built-in items

_AGREE = {"low_label": "Strongly disagree", "high_label": "Strongly agree"}
#: System Usability Scale (Brooke 1996, "SUS: a quick and dirty usability scale"), 5 points.
SUS_ITEMS: list[ItemDef] = [
    ItemDef(id=f"sus{i + 1}", text=text, type="likert", scale=5, **_AGREE)
    for i, text in enumerate(
        [
            "I think that I would like to use this system frequently.",
            "I found the system unnecessarily complex.",
            "I thought the system was easy to use.",
            "I think that I would need the support of a technical person to be able to use "
            "this system.",
            "I found the various functions in this system were well integrated.",
            "I thought there was too much inconsistency in this system.",
            "I would imagine that most people would learn to use this system very quickly.",
            "I found the system very cumbersome to use.",
            "I felt very confident using the system.",
            "I needed to learn a lot of things before I could get going with this system.",
        ]
    )
]
#: Raw NASA-TLX (Hart & Staveland 1988; raw/unweighted scoring, Hart 2006), 0-100 in steps of 5.
TLX_ITEMS: list[ItemDef] = [
    ItemDef(id=i, text=t, type="slider", min=0, max=100, step=5, low_label=lo, high_label=hi)
    for i, t, lo, hi in [
        ("mental", "Mental demand: how mentally demanding was the task?", "Very low", "Very high"),
        ("physical", "Physical demand: how physically demanding was the task?", "Very low",
         "Very high"),
        ("temporal", "Temporal demand: how hurried or rushed was the pace of the task?",
         "Very low", "Very high"),
        ("performance", "Performance: how successful were you in accomplishing what you were "
         "asked to do?", "Perfect", "Failure"),
        ("effort", "Effort: how hard did you have to work to accomplish your level of "
         "performance?", "Very low", "Very high"),
        ("frustration", "Frustration: how insecure, discouraged, irritated, stressed and "
         "annoyed were you?", "Very low", "Very high"),
    ]
]  # fmt: skip


def sus_score(answers: Mapping[str, Any]) -> float:
    """SUS score 0-100: odd items contribute x - 1, even items 5 - x, the sum times 2.5."""
    total = 0.0
    for i in range(1, 11):
        x = float(answers[f"sus{i}"])
        total += (x - 1) if i % 2 == 1 else (5 - x)
    return total * 2.5


def tlx_raw_score(answers: Mapping[str, Any]) -> float:
    """Raw TLX: the unweighted mean of the six subscales (0-100)."""
    return sum(float(answers[item.id]) for item in TLX_ITEMS) / len(TLX_ITEMS)


def validate_answers(q: QuestionnaireDef, answers: Any) -> dict[str, Any]:
    """Check a questionnaire submission item by item.

    Args:
        q: The questionnaire.
        answers: ``{item id: value}`` from the participant.

    Returns:
        The answers, normalised (likert as int, slider as float, text stripped).

    Raises:
        InvalidInput: Naming the first bad item (unknown, missing, out of range, too long).
    """
    if not isinstance(answers, dict):
        raise InvalidInput("answers must be an object {item: value}", "answers")
    items = {i.id: i for i in q.resolved_items()}
    unknown = sorted(set(answers) - set(items))
    if unknown:
        raise InvalidInput(f"unknown item(s) {', '.join(unknown)}", "answers")
    out: dict[str, Any] = {}
    for item_id, item in items.items():
        value = answers.get(item_id)
        where = f"answers.{item_id}"
        if value is None or value == "":
            if item.is_required or q.kind != "custom":
                raise InvalidInput("an answer is required", where)
            continue
        if item.type == "text":
            if not isinstance(value, str):
                raise InvalidInput("must be text", where)
            if len(value) > item.max_length:
                raise InvalidInput(
                    f"answer too long ({len(value)} characters; at most {item.max_length})", where
                )
            out[item_id] = value.strip()
            continue
        if item.type == "choice":
            if not isinstance(value, str) or value not in item.options:
                raise InvalidInput(f"must be one of the {len(item.options)} options", where)
            out[item_id] = value
            continue
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise InvalidInput("must be a number", where)
        if item.type == "likert":
            if int(value) != value or not 1 <= value <= item.scale:
                raise InvalidInput(f"must be an integer 1..{item.scale}", where)
            out[item_id] = int(value)
        else:
            k = (value - item.min) / item.step
            if not item.min <= value <= item.max or abs(k - round(k)) > 1e-9:
                raise InvalidInput(
                    f"must be in {item.min:g}..{item.max:g} in steps of {item.step:g}", where
                )
            out[item_id] = float(value)
    return out


def score(q: QuestionnaireDef, answers: Mapping[str, Any]) -> float | None:
    """The questionnaire's score (SUS, raw TLX) or None for custom questionnaires."""
    if q.kind == "sus":
        return sus_score(answers)
    if q.kind == "nasa_tlx":
        return tlx_raw_score(answers)
    return None


# --------------------------------------------------------------------------- parsing


def _path(loc: Iterable[int | str]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def _yaml_line(root: yaml.Node | None, loc: Sequence[int | str]) -> int | None:
    """1-based line of the node at ``loc`` (or its deepest existing parent) in a YAML tree."""
    node = root
    line = None if node is None else node.start_mark.line + 1
    for part in loc:
        if isinstance(node, yaml.MappingNode) and isinstance(part, str):
            match = [(k, v) for k, v in node.value if getattr(k, "value", None) == part]
            if not match:
                break
            key, node = match[0]
            line = key.start_mark.line + 1
        elif isinstance(node, yaml.SequenceNode) and isinstance(part, int):
            if not 0 <= part < len(node.value):
                break
            node = node.value[part]
            line = node.start_mark.line + 1
        else:
            break
    return line


def _clean_loc(loc: Sequence[int | str]) -> list[int | str]:
    # pydantic adds the union member / validator names (e.g. "function-after[...]") to loc.
    return [p for p in loc if not (isinstance(p, str) and ("[" in p or p.startswith("function")))]


def parse_definition(
    data: Any, *, source: str = "", yaml_root: yaml.Node | None = None
) -> StudyDefinition:
    """Validate a study definition.

    Args:
        data: The decoded document (a dict).
        source: File name for messages.
        yaml_root: The composed YAML tree, to give line numbers.

    Raises:
        DefinitionError: Listing every problem, each pointing at its field.
    """
    if not isinstance(data, dict):
        raise DefinitionError(
            [FieldError("", "a study must be a mapping (name, consent, ...)")], source
        )
    try:
        return StudyDefinition.model_validate(data)
    except ValidationError as exc:
        errors = []
        for err in exc.errors():
            loc = _clean_loc(err["loc"])
            message = err["msg"].removeprefix("Value error, ")
            if err["type"] == "extra_forbidden":
                message = "unknown field"
            errors.append(FieldError(_path(loc), message, _yaml_line(yaml_root, loc)))
        raise DefinitionError(errors, source) from None


class _YamlTooLarge(yaml.YAMLError):
    def __init__(self, problem: str, node: yaml.Node | None) -> None:
        super().__init__(problem)
        self.problem = problem
        self.problem_mark = node.start_mark if node is not None else None


def _check_yaml_size(root: yaml.Node | None) -> None:
    """Refuse alias bombs: too many aliases, or a document that expands to too many nodes.

    An alias is a reference to an earlier node, so the composed graph is small while the loaded
    document (and the JSON stored from it) may be exponentially large. The expanded size is
    counted on the graph with memoisation, in time linear in the graph.

    Raises:
        _YamlTooLarge: Above :data:`MAX_YAML_ALIASES` aliases or :data:`MAX_YAML_NODES` nodes.
    """
    if root is None:
        return
    sizes: dict[int, int] = {}
    seen: set[int] = set()
    n_aliases = 0
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, is_done = stack.pop()
        key = id(node)
        if is_done:
            children = _children(node)
            sizes[key] = 1 + sum(sizes[id(c)] for c in children)
            if sizes[key] > MAX_YAML_NODES:
                raise _YamlTooLarge(
                    f"the document expands to more than {MAX_YAML_NODES} values "
                    "(too many aliases: a YAML alias bomb?)",
                    node,
                )
            continue
        if key in sizes:
            n_aliases += 1  # a node reached again is an alias
            if n_aliases > MAX_YAML_ALIASES:
                raise _YamlTooLarge(f"more than {MAX_YAML_ALIASES} aliases", node)
            continue
        if key in seen:
            raise _YamlTooLarge("recursive alias", node)
        seen.add(key)
        stack.append((node, True))
        stack.extend((c, False) for c in _children(node))


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def load_definition_text(text: str, *, source: str = "", fmt: str | None = None) -> StudyDefinition:
    """Parse and validate a study file's text (YAML, of which JSON is a subset).

    Args:
        text: The file's contents.
        source: Its name, for messages (its suffix picks the format when ``fmt`` is None).
        fmt: ``yaml`` or ``json``.

    Raises:
        DefinitionError: On a syntax error (with its line) or invalid fields.
    """
    fmt = fmt or ("json" if source.endswith(".json") else "yaml")
    if len(text) > MAX_DEFINITION_CHARS:
        error = FieldError("", f"the study file is too large ({len(text)} characters; at most "
                               f"{MAX_DEFINITION_CHARS})")  # fmt: skip
        raise DefinitionError([error], source)
    if fmt == "json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            error = FieldError("", f"invalid JSON: {exc.msg}", exc.lineno)
            raise DefinitionError([error], source) from None
        return parse_definition(data, source=source)
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        _check_yaml_size(root)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(exc, "problem", None) or str(exc)
        raise DefinitionError([FieldError("", f"invalid YAML: {problem}", line)], source) from None
    return parse_definition(data, source=source, yaml_root=root)


# --------------------------------------------------------------------------- flow


StepKind = Literal["consent", "practice", "condition", "questionnaire", "done"]


@dataclass(frozen=True)
class Step:
    """One step of a participant's flow.

    Attributes:
        kind: consent, practice, condition, questionnaire or done.
        condition: The condition (condition steps, and questionnaires after a condition).
        position: 0-based position of the condition in the participant's order (-1 otherwise).
        questionnaire: The questionnaire's name (questionnaire steps).
    """

    kind: StepKind
    condition: str | None = None
    position: int = -1
    questionnaire: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {
            "kind": self.kind,
            "condition": self.condition,
            "position": self.position,
            "questionnaire": self.questionnaire,
        }


def flow(definition: StudyDefinition, order: Sequence[str]) -> list[Step]:
    """The participant's steps: consent, practice, conditions with questionnaires, final, done."""
    steps = [Step("consent")]
    if definition.practice is not None:
        steps.append(Step("practice"))
    after = [q.name for q in definition.questionnaires if q.when == "after_each_condition"]
    for position, name in enumerate(order):
        steps.append(Step("condition", name, position))
        steps += [Step("questionnaire", name, position, q) for q in after]
    steps += [Step("questionnaire", questionnaire=q.name) for q in definition.questionnaires
              if q.when == "end"]  # fmt: skip
    steps.append(Step("done"))
    return steps


# --------------------------------------------------------------------------- tokens


def new_token() -> str:
    """A fresh capability token (192 bits, URL-safe)."""
    return secrets.token_urlsafe(24)


def hash_token(token: str) -> str:
    """sha256 hex of a token (tokens are random, so no salt is needed)."""
    return hashlib.sha256(token.encode()).hexdigest()


# --------------------------------------------------------------------------- studies


def definition_of(study: StudyRow) -> StudyDefinition:
    """The stored definition of a study."""
    return StudyDefinition.model_validate(study.definition)


def create_study(
    engine: Engine,
    definition: StudyDefinition,
    *,
    now: float | None = None,
    source: str | None = None,
) -> StudyRow:
    """Store a new study (a seed is picked when the definition has none) and its file's text.

    Raises:
        Conflict: If a study with that name exists.
    """
    now = time.time() if now is None else now
    seed = definition.seed if definition.seed is not None else secrets.randbelow(2**31)
    row = StudyRow(
        id=secrets.token_hex(16),
        name=definition.name,
        created_at=now,
        updated_at=now,
        status="open",
        seed=seed,
        definition=definition.model_copy(update={"seed": seed}).model_dump(mode="json"),
        code_version=__version__,
        source=source,
    )
    with Session(engine, expire_on_commit=False) as db:
        if db.scalar(select(StudyRow.id).where(StudyRow.name == definition.name)) is not None:
            raise Conflict(f"a study named {definition.name!r} already exists")
        db.add(row)
        try:
            db.commit()
        except IntegrityError:
            raise Conflict(f"a study named {definition.name!r} already exists") from None
    return row


def list_studies(engine: Engine) -> list[tuple[StudyRow, dict[str, int]]]:
    """Every study with its participant counts by status, newest first."""
    with Session(engine, expire_on_commit=False) as db:
        studies = list(db.scalars(select(StudyRow).order_by(StudyRow.created_at.desc())))
        counts: dict[str, dict[str, int]] = {s.id: {} for s in studies}
        for study_id, status, n in db.execute(
            select(ParticipantRow.study_id, ParticipantRow.status, func.count()).group_by(
                ParticipantRow.study_id, ParticipantRow.status
            )
        ):
            counts.setdefault(study_id, {})[status] = n
        return [(s, counts[s.id]) for s in studies]


def get_study(engine: Engine, study_id: str) -> StudyRow:
    """A study by id.

    Raises:
        NotFound: If there is none.
    """
    with Session(engine, expire_on_commit=False) as db:
        row = db.get(StudyRow, study_id)
    if row is None:
        raise NotFound("no such study")
    return row


def find_study(engine: Engine, id_or_name: str) -> StudyRow:
    """A study by id or by name.

    Raises:
        NotFound: If there is none.
    """
    with Session(engine, expire_on_commit=False) as db:
        row = db.get(StudyRow, id_or_name) or db.scalar(
            select(StudyRow).where(StudyRow.name == id_or_name)
        )
    if row is None:
        raise NotFound(f"no study {id_or_name!r}")
    return row


def update_study(
    engine: Engine,
    study_id: str,
    definition: StudyDefinition | None = None,
    *,
    status: str | None = None,
    source: str | None = None,
) -> StudyRow:
    """Replace a study's definition and/or open or close it.

    Once participants exist, only texts may change (description, consent, thanks, instructions,
    titles, completion code): changing conditions, order scheme, practice or questionnaires would
    make their data incomparable.

    Raises:
        NotFound: No such study.
        Conflict: Duplicate name, or a structural change after participants were added.
        InvalidInput: An unknown status.
    """
    if status is not None and status not in ("open", "closed"):
        raise InvalidInput("must be open or closed", "status")
    with Session(engine, expire_on_commit=False) as db:
        row = db.get(StudyRow, study_id)
        if row is None:
            raise NotFound("no such study")
        if definition is not None:
            if definition.seed is None:
                definition = definition.model_copy(update={"seed": row.seed})
            n_participants = db.scalar(
                select(func.count()).where(ParticipantRow.study_id == study_id)
            )
            if n_participants and _structure(definition) != _structure(definition_of(row)):
                raise Conflict(
                    f"the study has {n_participants} participant(s): only texts can change "
                    "(conditions, counterbalance, practice, questionnaires and seed are fixed)"
                )
            if definition.name != row.name and db.scalar(
                select(StudyRow.id).where(StudyRow.name == definition.name)
            ):
                raise Conflict(f"a study named {definition.name!r} already exists")
            row.name = definition.name
            row.seed = definition.seed if definition.seed is not None else row.seed
            row.definition = definition.model_dump(mode="json")
            row.source = source
        if status is not None:
            row.status = status
        row.updated_at = time.time()
        db.commit()
    return row


def _structure(d: StudyDefinition) -> dict[str, Any]:
    data = d.model_dump(mode="json")
    for key in ("name", "title", "description", "consent", "thanks", "completion_code",
                "invite_expires_days", "instructions", "key_labels", "recruitment"):  # fmt: skip
        data.pop(key, None)
    for c in data["conditions"] + ([data["practice"]] if data["practice"] else []):
        c.pop("instructions", None)
        c.pop("label", None)
    for q in data["questionnaires"]:
        q.pop("title", None)
    return data


def delete_study(engine: Engine, study_id: str) -> dict[str, int]:
    """Delete a study and every row of its participants (the caller refuses running sessions).

    Returns:
        Rows removed per table.

    Raises:
        NotFound: No such study.
    """
    get_study(engine, study_id)
    with Session(engine) as db:
        session_ids = list(
            db.scalars(select(TeachingSessionRow.id).where(TeachingSessionRow.study_id == study_id))
        )
        session_ids += list(db.scalars(select(StudyRunRow.session_id).where(
            StudyRunRow.study_id == study_id)))  # fmt: skip
        counts = _delete_sessions(db, sorted(set(session_ids)))
        participant_ids = list(
            db.scalars(select(ParticipantRow.id).where(ParticipantRow.study_id == study_id))
        )
        counts.update(_delete_participant_rows(db, participant_ids))
        for table in (StudyEventRow, StudyRow):
            key = table.__tablename__
            column = StudyRow.id if table is StudyRow else StudyEventRow.study_id
            counts[key] = db.execute(delete(table).where(column == study_id)).rowcount
        db.commit()
    return counts


def _delete_sessions(db: Session, session_ids: list[str]) -> dict[str, int]:
    counts: dict[str, int] = {}
    children: tuple[Any, ...] = (EpisodeRow, FeedbackEventRow, ControlEventRow, StepSampleRow)
    for table in children:
        n = 0
        for i in range(0, len(session_ids), 500):
            chunk = session_ids[i : i + 500]
            n += db.execute(delete(table).where(table.session_id.in_(chunk))).rowcount
        counts[table.__tablename__] = n
    n = 0
    for i in range(0, len(session_ids), 500):
        chunk = session_ids[i : i + 500]
        n += db.execute(delete(TeachingSessionRow).where(TeachingSessionRow.id.in_(chunk))).rowcount
    counts["teaching_sessions"] = n
    return counts


def _delete_participant_rows(db: Session, participant_ids: list[str]) -> dict[str, int]:
    counts: dict[str, int] = {}
    tables: tuple[Any, ...] = (
        QuestionnaireAnswerRow,
        QuestionnaireResponseRow,
        StudyRunRow,
        DelayCalibrationRow,
    )
    for table in tables:
        counts[table.__tablename__] = db.execute(
            delete(table).where(table.participant_id.in_(participant_ids))
        ).rowcount
    counts["participants"] = db.execute(
        delete(ParticipantRow).where(ParticipantRow.id.in_(participant_ids))
    ).rowcount
    return counts


# --------------------------------------------------------------------------- participants


@dataclass(frozen=True)
class NewParticipant:
    """A participant just added, with the only copy of their invite token.

    Attributes:
        row: The stored participant.
        token: The invite token (not stored; show it once).
    """

    row: ParticipantRow
    token: str


def add_participants(
    engine: Engine,
    study_id: str,
    n: int,
    *,
    labels: Sequence[str] | None = None,
    now: float | None = None,
    external: Mapping[str, str | None] | None = None,
) -> list[NewParticipant]:
    """Add ``n`` participants, each with a counterbalanced order and a fresh token.

    The participant indices (counterbalancing rows and seeds) are allocated in the same
    transaction that inserts the participants, under a unique ``(study_id, i_participant)``
    index: concurrent requests that picked the same index lose at commit and retry with fresh
    indices, so every participant gets their own.

    Args:
        engine: The database.
        study_id: The study.
        n: How many.
        labels: Their labels (default ``P01``, ``P02``, ... from the index).
        now: Creation time [s since the epoch].
        external: For one participant from an open link: ``external_id``,
            ``external_study_id``, ``external_session_id`` (recruitment-platform ids).

    Raises:
        NotFound: No such study.
        Conflict: The study is closed, a label is taken, or the external id already took part.
        InvalidInput: Bad ``n`` or labels.
    """
    if labels is not None:
        if len(labels) != n:
            raise InvalidInput(f"give {n} labels, got {len(labels)}", "labels")
        for i, label in enumerate(labels):
            if not re.match(ID_PATTERN, label):
                raise InvalidInput("use 1-64 letters, digits, _ or -", f"labels[{i}]")
        if len(set(labels)) != len(labels):
            raise InvalidInput("labels must be unique", "labels")
    if not 1 <= n <= MAX_NEW_PARTICIPANTS:
        raise InvalidInput(f"must be 1..{MAX_NEW_PARTICIPANTS}", "n")
    if external is not None and n != 1:
        raise InvalidInput("external ids go with one participant", "n")
    now = time.time() if now is None else now
    for attempt in range(MAX_INDEX_ATTEMPTS):
        try:
            return _insert_participants(engine, study_id, n, labels, now, external)
        except (IntegrityError, OperationalError) as exc:
            # A concurrent request took our indices (unique index) or, on SQLite, wrote
            # between our read and our write (a stale snapshot, "database is locked"): try
            # again with fresh indices. Any other operational error is not ours to hide.
            if isinstance(exc, OperationalError) and "locked" not in str(exc).lower():
                raise
            if external is not None and _external_taken(engine, study_id, external):
                raise Conflict(ALREADY_TOOK_PART) from None
            time.sleep(random.uniform(0.005, 0.02) * (attempt + 1))
    raise Conflict("too many participants are being added at once; please retry")


#: Tries to allocate participant indices against concurrent requests.
MAX_INDEX_ATTEMPTS = 30
#: What an arrival on a full open link is told.
STUDY_FULL = "all places of this study are taken; thank you for your interest"
#: What a second run of the same recruitment-platform id is told.
ALREADY_TOOK_PART = (
    "you have already taken part in this study (or started it in another browser); "
    "each person can take part once"
)


def _external_taken(engine: Engine, study_id: str, external: Mapping[str, str | None]) -> bool:
    with Session(engine) as db:
        return db.scalar(select(ParticipantRow.id).where(
            ParticipantRow.study_id == study_id,
            ParticipantRow.external_id == external["external_id"])) is not None  # fmt: skip


def _insert_participants(
    engine: Engine,
    study_id: str,
    n: int,
    labels: Sequence[str] | None,
    now: float,
    external: Mapping[str, str | None] | None,
) -> list[NewParticipant]:
    with Session(engine, expire_on_commit=False) as db:
        study = db.get(StudyRow, study_id)
        if study is None:
            raise NotFound("no such study")
        if study.status != "open":
            raise Conflict("the study is closed; open it to add participants")
        d = definition_of(study)
        names = [c.name for c in d.conditions]
        if external is not None and _external_taken(engine, study_id, external):
            raise Conflict(ALREADY_TOOK_PART)
        cap = d.recruitment.max_participants if d.recruitment is not None else None
        if external is not None and cap is not None:
            n_open = db.scalar(select(func.count()).where(
                ParticipantRow.study_id == study_id,
                ParticipantRow.external_id.is_not(None))) or 0  # fmt: skip
            if n_open >= cap:
                raise Full(STUDY_FULL)
        existing = set(db.scalars(select(ParticipantRow.label).where(
            ParticipantRow.study_id == study_id)))  # fmt: skip
        # Indices keep counting after deletions, so the counterbalancing rows keep cycling.
        n_added = db.scalar(select(func.count()).where(
            StudyEventRow.study_id == study_id, StudyEventRow.kind == "added")) or 0  # fmt: skip
        top = db.scalar(select(func.max(ParticipantRow.i_participant)).where(
            ParticipantRow.study_id == study_id))  # fmt: skip
        n_ever = max(n_added, -1 if top is None else top + 1)
        expires = now + d.invite_expires_days * 86400 if d.invite_expires_days else None
        per_code = d.recruitment is not None and d.recruitment.per_participant_codes
        out = []
        for k in range(n):
            i_participant = n_ever + k
            label = labels[k] if labels is not None else f"P{i_participant + 1:02d}"
            if label in existing:
                raise Conflict(f"a participant labelled {label!r} already exists")
            existing.add(label)
            seed = participant_seed(study.seed, i_participant)
            order = condition_order(
                i_participant, len(names), d.counterbalance, rng=np.random.default_rng(seed)
            )
            token = new_token()
            row = ParticipantRow(
                id=secrets.token_hex(16),
                study_id=study_id,
                i_participant=i_participant,
                label=label,
                token_hash=hash_token(token),
                created_at=now,
                expires_at=expires,
                order=[names[i] for i in order],
                seed=seed,
                status="invited",
                i_step=0,
                step_started_at=now,
                completion_code=new_completion_code() if per_code else None,
                **(dict(external) if external is not None else {}),
            )
            db.add(row)
            detail: dict[str, Any] = {"i_participant": i_participant, "order": row.order}
            if external is not None:
                detail["open_link"] = True
            db.add(
                StudyEventRow(
                    study_id=study_id, at=now, kind="added", participant_label=label, detail=detail
                )
            )
            out.append(NewParticipant(row, token))
        db.commit()
    return out


def new_completion_code() -> str:
    """A per-participant completion code: 8 characters from an unambiguous alphabet."""
    alphabet = "ABCDEFGHJKLMNPQRSTUVWXYZ23456789"
    return "".join(secrets.choice(alphabet) for _ in range(8))


def list_participants(engine: Engine, study_id: str) -> list[ParticipantRow]:
    """A study's participants in the order they were added."""
    with Session(engine, expire_on_commit=False) as db:
        return list(
            db.scalars(
                select(ParticipantRow)
                .where(ParticipantRow.study_id == study_id)
                .order_by(ParticipantRow.i_participant)
            )
        )


def get_participant(engine: Engine, study_id: str, participant_id: str) -> ParticipantRow:
    """A participant of a study.

    Raises:
        NotFound: If the study has no such participant.
    """
    with Session(engine, expire_on_commit=False) as db:
        row = db.get(ParticipantRow, participant_id)
    if row is None or row.study_id != study_id:
        raise NotFound("no such participant")
    return row


def participant_by_token(engine: Engine, token: str, *, now: float | None = None) -> ParticipantRow:
    """The participant an invite token belongs to.

    Raises:
        NotFound: Unknown token (wrong, withdrawn or deleted).
        Gone: The link expired.
    """
    if not token or len(token) > 128:
        raise NotFound("this link is not valid")
    with Session(engine, expire_on_commit=False) as db:
        row = db.scalar(
            select(ParticipantRow).where(ParticipantRow.token_hash == hash_token(token))
        )
    if row is None:
        raise NotFound("this link is not valid (it may have been withdrawn or replaced)")
    now = time.time() if now is None else now
    if row.expires_at is not None and now > row.expires_at and row.status != "completed":
        raise Gone(
            "this link expired on "
            + time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(row.expires_at))
        )
    return row


def reissue_token(engine: Engine, study_id: str, participant_id: str) -> str:
    """Replace a participant's token (the old link stops working); returns the new token.

    Raises:
        NotFound: No such participant in the study.
    """
    token = new_token()
    with Session(engine) as db:
        row = db.get(ParticipantRow, participant_id)
        if row is None or row.study_id != study_id:
            raise NotFound("no such participant")
        row.token_hash = hash_token(token)
        study = db.get(StudyRow, study_id)
        days = definition_of(study).invite_expires_days if study is not None else None
        if days:
            row.expires_at = time.time() + days * 86400
        db.add(StudyEventRow(study_id=study_id, at=time.time(), kind="link_reissued",
                             participant_label=row.label, detail={}))  # fmt: skip
        db.commit()
    return token


def delete_participant(
    engine: Engine, participant_id: str, *, kind: Literal["withdrawn", "deleted"]
) -> dict[str, int]:
    """Remove every row of a participant: sessions with all their logs, runs, answers, itself.

    The audit log keeps that it happened (label, time, rows removed), not the data.

    Returns:
        Rows removed per table.

    Raises:
        NotFound: No such participant.
    """
    with Session(engine) as db:
        row = db.get(ParticipantRow, participant_id)
        if row is None:
            raise NotFound("no such participant")
        study_id, label = row.study_id, row.label
        session_ids = set(db.scalars(select(StudyRunRow.session_id).where(
            StudyRunRow.participant_id == participant_id)))  # fmt: skip
        session_ids |= set(db.scalars(select(TeachingSessionRow.id).where(
            TeachingSessionRow.participant_id == participant_id)))  # fmt: skip
        counts = _delete_sessions(db, sorted(session_ids))
        counts.update(_delete_participant_rows(db, [participant_id]))
        db.add(StudyEventRow(study_id=study_id, at=time.time(), kind=kind, participant_label=label,
                             detail={"rows_removed": counts}))  # fmt: skip
        db.commit()
    return counts


def participant_session_ids(engine: Engine, participant_id: str) -> list[str]:
    """Ids of every teaching session a participant ran."""
    with Session(engine) as db:
        return list(db.scalars(select(StudyRunRow.session_id).where(
            StudyRunRow.participant_id == participant_id)))  # fmt: skip


# --------------------------------------------------------------------------- progress


def current_step(definition: StudyDefinition, participant: ParticipantRow) -> Step:
    """The step a participant is at."""
    steps = flow(definition, participant.order)
    return steps[min(participant.i_step, len(steps) - 1)]


def advance(engine: Engine, participant_id: str, from_step: int) -> ParticipantRow:
    """Move a participant past step ``from_step`` (idempotent: a repeated request is a no-op).

    Raises:
        NotFound: No such participant.
    """
    now = time.time()
    with Session(engine, expire_on_commit=False) as db:
        row = db.get(ParticipantRow, participant_id)
        if row is None:
            raise NotFound("this link is not valid")
        study = db.get(StudyRow, row.study_id)
        assert study is not None
        steps = flow(definition_of(study), row.order)
        if row.i_step == from_step and row.i_step < len(steps) - 1:
            if steps[row.i_step].kind == "consent":
                row.consented_at = now
                row.status = "active"
            row.i_step += 1
            row.step_started_at = now
            if steps[row.i_step].kind == "done":
                row.status = "completed"
                row.completed_at = now
        db.commit()
    return row


def runs_of(engine: Engine, participant_id: str) -> list[StudyRunRow]:
    """A participant's runs, oldest first."""
    with Session(engine, expire_on_commit=False) as db:
        return list(db.scalars(select(StudyRunRow).where(
            StudyRunRow.participant_id == participant_id).order_by(StudyRunRow.id)))  # fmt: skip


def add_run(engine: Engine, run: StudyRunRow) -> StudyRunRow:
    """Store a new run."""
    with Session(engine, expire_on_commit=False) as db:
        db.add(run)
        db.commit()
    return run


def end_run(
    engine: Engine, session_id: str, status: str, *, running_s: float | None = None
) -> None:
    """Mark a run done or interrupted, with its running time [s] when known."""
    with Session(engine) as db:
        run = db.scalar(select(StudyRunRow).where(StudyRunRow.session_id == session_id))
        if run is not None and run.status == "running":
            run.status = status
            run.ended_at = time.time()
            if running_s is not None:
                run.running_s = running_s
            db.commit()


def mark_budget(
    engine: Engine,
    session_id: str,
    at: float,
    frame_id: int,
    i_episode: int,
    step: int,
    running_s: float,
) -> None:
    """Store on a session's run the moment its time budget ran out (the session stopped there).

    Args:
        engine: The database.
        session_id: The teaching session.
        at: Server time [s since the epoch].
        frame_id: The session's step count then.
        i_episode: Its episode index then.
        step: The step within that episode.
        running_s: Its running time then [s].
    """
    with Session(engine) as db:
        run = db.scalar(select(StudyRunRow).where(StudyRunRow.session_id == session_id))
        if run is not None and run.budget_reached_at is None:
            run.budget_reached_at = at
            run.budget_frame_id = frame_id
            run.budget_i_episode = i_episode
            run.budget_step = step
            run.running_s = running_s
            db.commit()


def run_for_session(engine: Engine, session_id: str) -> StudyRunRow | None:
    """The study run of a teaching session (None for sessions outside studies)."""
    with Session(engine, expire_on_commit=False) as db:
        return db.scalar(select(StudyRunRow).where(StudyRunRow.session_id == session_id))


def submit_questionnaire(
    engine: Engine,
    participant: ParticipantRow,
    step: Step,
    q: QuestionnaireDef,
    answers: dict[str, Any],
) -> QuestionnaireResponseRow:
    """Store validated answers (one response row, one answer row per item) and the score."""
    with Session(engine, expire_on_commit=False) as db:
        response = QuestionnaireResponseRow(
            study_id=participant.study_id,
            participant_id=participant.id,
            questionnaire=q.name,
            kind=q.kind,
            condition=step.condition,
            i_step=participant.i_step,
            score=score(q, answers),
            submitted_at=time.time(),
        )
        db.add(response)
        db.flush()
        for item, value in answers.items():
            db.add(QuestionnaireAnswerRow(response_id=response.id, participant_id=participant.id,
                                          item=item, value=json.dumps(value)))  # fmt: skip
        db.commit()
    return response


def study_events(engine: Engine, study_id: str) -> list[StudyEventRow]:
    """The study's audit log, oldest first."""
    with Session(engine, expire_on_commit=False) as db:
        return list(db.scalars(select(StudyEventRow).where(
            StudyEventRow.study_id == study_id).order_by(StudyEventRow.id)))  # fmt: skip


def episode_costs(engine: Engine, study_id: str) -> dict[str, dict[str, list[float]]]:
    """Logged episode costs per condition per participant: ``{condition: {label: [cost, ...]}}``.

    Practice runs are left out; a condition resumed after a restart concatenates its runs.
    """
    with Session(engine) as db:
        rows = db.execute(
            select(StudyRunRow.condition, ParticipantRow.label, EpisodeRow.cost)
            .join(ParticipantRow, ParticipantRow.id == StudyRunRow.participant_id)
            .join(EpisodeRow, EpisodeRow.session_id == StudyRunRow.session_id)
            .where(StudyRunRow.study_id == study_id, StudyRunRow.is_practice.is_(False))
            .order_by(StudyRunRow.id, EpisodeRow.i_episode)
        ).all()
    out: dict[str, dict[str, list[float]]] = {}
    for condition, label, cost in rows:
        out.setdefault(condition, {}).setdefault(label, []).append(float(cost))
    return out


def study_runs(engine: Engine, study_id: str) -> list[StudyRunRow]:
    """Every run of a study, oldest first."""
    with Session(engine, expire_on_commit=False) as db:
        return list(
            db.scalars(
                select(StudyRunRow).where(StudyRunRow.study_id == study_id).order_by(StudyRunRow.id)
            )
        )


def costs_by_session(engine: Engine, session_ids: Sequence[str]) -> dict[str, list[float]]:
    """Logged episode costs of each session, in episode order."""
    out: dict[str, list[float]] = {sid: [] for sid in session_ids}
    ids = list(session_ids)
    with Session(engine) as db:
        for i in range(0, len(ids), 500):
            rows = db.execute(
                select(EpisodeRow.session_id, EpisodeRow.cost)
                .where(EpisodeRow.session_id.in_(ids[i : i + 500]))
                .order_by(EpisodeRow.session_id, EpisodeRow.i_episode)
            )
            for sid, cost in rows:
                out[sid].append(float(cost))
    return out


def aggregate_curves(
    curves: Mapping[str, Mapping[str, Sequence[float]]],
) -> dict[str, dict[str, list[float]]]:
    """Per condition, mean and std (population) of the cost per episode across participants.

    Args:
        curves: ``{condition: {participant label: [cost per episode]}}``.

    Returns:
        ``{condition: {"episode": [1..], "mean": [...], "std": [...], "n": [...]}}``; an episode
        index averages the participants that reached it.
    """
    out: dict[str, dict[str, list[float]]] = {}
    for condition, by_label in curves.items():
        longest = max((len(c) for c in by_label.values()), default=0)
        mean, std, n = [], [], []
        for i in range(longest):
            values = np.array([c[i] for c in by_label.values() if len(c) > i], dtype=float)
            mean.append(float(values.mean()))
            std.append(float(values.std()))
            n.append(float(len(values)))
        out[condition] = {"episode": [float(i + 1) for i in range(longest)], "mean": mean,
                          "std": std, "n": n}  # fmt: skip
    return out
