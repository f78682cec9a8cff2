"""What an experiment runs: :class:`ExperimentSpec`, the one definition of its options.

Every field carries an :class:`Option` (help text, allowed values, bounds). ``coachlab
experiment``'s flags and the ``POST /api/experiments`` body are generated from these fields by
:func:`spec_fields`, so both take the same names with the same defaults and the same checks:
a field is ``--name-with-dashes`` on the command line and ``name`` in JSON. The spec validates
itself (:meth:`ExperimentSpec.__post_init__` applies the options), so a Python caller, the CLI
and the REST API all get the same errors.
"""

from __future__ import annotations

import functools
import hashlib
import json
import numbers
import types
import typing
from collections.abc import Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import Any

import numpy as np

from coachlab import __version__
from coachlab.learners.robust import RobustConfig
from coachlab.learners.search import SearchConfig
from coachlab.sims.registry import check_name, is_gym, make
from coachlab.teaching.agents import AGENTS, PS_AGENTS, AgentConfig
from coachlab.teaching.defaults import PS_SIGMA0

#: Agent names an experiment takes: the learners and the teacher's own cost as a reference line.
AGENT_CHOICES = (*AGENTS, "teacher")

#: Largest count an experiment takes (runs, rollouts, block runs, episodes): far above any real
#: experiment, it keeps the arithmetic on absurd input cheap; a server's budget cap is the limit.
MAX_COUNT = 1_000_000

#: A delayed simulated teacher is credited over its delay +- this many steps (ours: the width of
#: the live default 0.2-0.6 s window, DESIGN.md "credit", is 20 steps at 50 Hz).
CREDIT_HALF_WIDTH = 10

#: Field names used before the CLI and the REST API shared one set (stored specs still have them).
LEGACY_NAMES = {
    "etas": "eta",
    "n_runs": "runs",
    "n_rollouts": "rollouts",
    "runs_per_block": "block_runs",
    "n_coach_episodes": "coach_episodes",
    "delay_steps": "delay",
    "ray_address": "address",
}


#: Fields added after experiments were stored whose unset value (None, today's behaviour) is
#: left out of :meth:`ExperimentSpec.key`.
UNSET_UNKEYED = ("robust_chance_until",)


@dataclass(frozen=True)
class Option:
    """How a spec field is described and checked (of each value, for a list field).

    Attributes:
        help: One line for ``--help`` and the OpenAPI description.
        choices: Allowed values.
        ge: Inclusive lower bound.
        gt: Exclusive lower bound.
        le: Inclusive upper bound.
        max_len: Most values of a list field, most characters of a text field.
    """

    help: str
    choices: tuple[str, ...] | None = None
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    max_len: int | None = None

    def bounds_text(self) -> str:
        """The bounds in words, e.g. ``in [0, 1]``, ``in (0, 1]`` or ``>= 1``."""
        low = None
        if self.ge is not None:
            low = f"[{_num(self.ge)}"
        elif self.gt is not None:
            low = f"({_num(self.gt)}"
        if low is not None and self.le is not None:
            return f"in {low}, {_num(self.le)}]"
        if self.le is not None:
            return f"<= {_num(self.le)}"
        if low is not None:
            return (">= " if low[0] == "[" else "> ") + low[1:]
        return "any number"

    def violates(self, value: float) -> bool:
        """Whether a number is out of bounds."""
        return (
            (self.ge is not None and value < self.ge)
            or (self.gt is not None and value <= self.gt)
            or (self.le is not None and value > self.le)
        )


def _num(value: float) -> str:
    """A bound as written: integers in full (1000000, not 1e+06)."""
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def option(
    default: Any = MISSING,
    *,
    help: str,  # noqa: A002 - the name argparse and pydantic use
    choices: tuple[str, ...] | None = None,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    max_len: int | None = None,
) -> Any:
    """A dataclass field with its :class:`Option` (no ``default``: the field is required)."""
    return field(default=default, metadata={"option": Option(help, choices, ge, gt, le, max_len)})


@dataclass(frozen=True)
class FieldInfo:
    """One public field, as the CLI and REST generators see it.

    Attributes:
        name: Field name (JSON key; ``--name-with-dashes`` on the command line).
        kind: ``int``, ``float`` or ``str``: the field's type, or its values' for a list.
        is_list: A tuple of values (comma-separated on the command line, a JSON array).
        optional: None is allowed.
        default: The default, or :data:`dataclasses.MISSING` for a required field.
        option: Help text and checks.
    """

    name: str
    kind: type
    is_list: bool
    optional: bool
    default: Any
    option: Option

    @property
    def required(self) -> bool:
        """The field has no default."""
        return self.default is MISSING


@functools.cache
def spec_fields(cls: type) -> tuple[FieldInfo, ...]:
    """The public fields of an options dataclass (:class:`ExperimentSpec`, :class:`Placement`)."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in fields(cls):
        kind, optional, is_list = hints[f.name], False, False
        if isinstance(kind, types.UnionType):
            args = [a for a in typing.get_args(kind) if a is not type(None)]
            kind, optional = args[0], True
        if typing.get_origin(kind) is tuple:
            kind, is_list = typing.get_args(kind)[0], True
        out.append(FieldInfo(f.name, kind, is_list, optional, f.default, f.metadata["option"]))
    return tuple(out)


def _check(info: FieldInfo, value: Any) -> Any:
    """``value`` normalised (lists to repeat-free tuples, plain numbers); ValueError if bad."""
    opt, name = info.option, info.name
    if value is None:
        if not info.optional:
            raise ValueError(f"{name} is required")
        return None
    values = tuple(dict.fromkeys(value)) if info.is_list else (value,)
    if info.is_list and not values:
        raise ValueError(f"{name} needs at least one value")
    expected = {int: numbers.Integral, float: numbers.Real, str: str}[info.kind]
    if any(not isinstance(v, expected) or isinstance(v, bool) for v in values):
        raise ValueError(f"{name} takes {info.kind.__name__} values, got {value!r}")
    if info.kind is not str:  # plain Python numbers (numpy scalars would not hash as JSON)
        values = tuple(info.kind(v) for v in values)
    if opt.choices is not None:
        unknown = [str(v) for v in values if v not in opt.choices]
        if unknown:
            raise ValueError(
                f"unknown {name} {', '.join(unknown)}; known: {', '.join(opt.choices)}"
            )
    if any(opt.violates(v) for v in values if not isinstance(v, str)):
        what = f"{name} values" if info.is_list else name
        shown = values if info.is_list else value
        raise ValueError(f"{what} must be {opt.bounds_text()}, got {shown}")
    if opt.max_len is not None:
        size = len(values) if info.is_list else len(str(value))
        if size > opt.max_len:
            unit = "values" if info.is_list else "characters"
            raise ValueError(f"{name} takes at most {opt.max_len} {unit}")
    return values if info.is_list else values[0]


def _validate(obj: object) -> None:
    """Check and normalise every field of a frozen options dataclass in place."""
    cls: type = obj.__class__
    for info in spec_fields(cls):
        object.__setattr__(obj, info.name, _check(info, getattr(obj, info.name)))


@dataclass(frozen=True)
class ExperimentSpec:
    """What to run: agents x mistake probabilities x seeded runs on one task.

    Everything that determines the results is here (see :meth:`key`); how and where the blocks
    run (:class:`Placement`, the number of processes) never changes them.
    """

    task: str = option(
        help="cartpole, pendulum, wedge, arm, an installed plugin's task, or gym:ENV_ID "
        "(options as gym:ID?feature_low=..; docs/tasks.md)",
        max_len=512,
    )
    agents: tuple[str, ...] = option(
        ("pibb-cma", "coach"),
        help="cem, pibb, pibb-cma, coach, sequential, simultaneous, robust, teacher (the "
        "teacher's own cost as a reference line)",
        choices=AGENT_CHOICES,
        max_len=len(AGENT_CHOICES),
    )
    eta: tuple[float, ...] = option(
        (0.0,),
        help="mistake probabilities of the simulated teacher (eq. 13); PS agents ignore them "
        "and run once",
        ge=0,
        le=1,
        max_len=10,
    )
    runs: int = option(50, help="independent runs per agent and eta", ge=1, le=MAX_COUNT)
    rollouts: int = option(500, help="rollouts per run", ge=1, le=MAX_COUNT)
    seed: int = option(0, help="master seed (same seed, same curves)", ge=0, le=2**63 - 1)
    block_runs: int = option(
        25,
        help="runs batched per work unit; part of the experiment's identity: changing it "
        "changes the random streams",
        ge=1,
        le=MAX_COUNT,
    )
    sigma0: float | None = option(
        None, help="PS exploration std [action units]; unset: the task's default", gt=0
    )
    coach_episodes: int = option(
        50, help="Sequential: COACH rollouts before PS", ge=0, le=MAX_COUNT
    )
    advice_rollouts: int | None = option(
        None,
        help="the teacher advises only in the first this-many rollouts; unset: always",
        ge=0,
        le=MAX_COUNT,
    )
    epsilon0: float = option(0.6, help="teacher's initial advice probability per step", ge=0, le=1)
    epsilon_decay: float = option(
        0.95,
        help="factor on the advice probability after each rollout (paper Sect. 4.1)",
        gt=0,
        le=1,
    )
    delay: int = option(
        0, help="simulated reaction delay [steps]; the credit window follows it", ge=0, le=100
    )
    teacher: str = option(
        "auto",
        help="teacher policy: the shipped PS-trained RBF file (rbf), the task's expert, or auto "
        "(rbf where a file exists)",
        choices=("auto", "rbf", "expert"),
    )

    robust_sure: int = option(
        RobustConfig().n_sure,
        help="robust: taught blocks every run starts with; the rest of its first "
        f"{RobustConfig().n_first} only while the teacher's costs fall (RobustConfig.n_sure; "
        f"{RobustConfig().n_first}: all sure)",
        ge=1,
        le=RobustConfig().n_first,
    )
    robust_chance_until: int | None = option(
        RobustConfig().chance_until,
        help="robust: blocks after which a taught stream behind policy search gets its "
        "laggard's chance only while its costs fall significantly (RobustConfig.chance_until); "
        "unset: always",
        ge=0,
        le=MAX_COUNT,
    )

    def __post_init__(self) -> None:
        """Check every field against its :class:`Option` (ValueError naming the field)."""
        _validate(self)
        check_name(self.task)  # ValueError naming what is wrong (gym: tasks included)
        advised = [a for a in self.agents if a not in PS_AGENTS]
        if is_gym(self.task) and advised:
            raise ValueError(
                f"{self.task} has no simulated teacher, so {', '.join(advised)} cannot run "
                f"headless; use policy search ({', '.join(PS_AGENTS)}) or teach it live"
            )

    @property
    def learning_agents(self) -> tuple[str, ...]:
        """Agents that learn (the 'teacher' reference line excluded)."""
        return tuple(a for a in self.agents if a != "teacher")

    def resolved_sigma0(self) -> float:
        """PS exploration std used."""
        if self.sigma0 is not None:
            return self.sigma0
        if self.task in PS_SIGMA0:
            return PS_SIGMA0[self.task]
        low, high = make(self.task).spec.action_bounds  # other tasks: half the action range
        return float(np.max(0.5 * (high - low)))

    def agent_config(self) -> AgentConfig:
        """The agents' configuration implied by this spec."""
        from coachlab.learners.coach import CoachConfig
        from coachlab.learners.credit import CreditAssigner
        from coachlab.learners.hybrid import SequentialConfig
        from coachlab.learners.teacher import TeacherConfig

        dt = make(self.task).spec.dt  # control period [s]
        low, high = self.delay - CREDIT_HALF_WIDTH, self.delay + CREDIT_HALF_WIDTH
        credit = (
            CreditAssigner.immediate()
            if self.delay == 0
            else CreditAssigner.uniform(max(0.0, low * dt), high * dt)
        )
        return AgentConfig(
            coach=CoachConfig(credit=credit),
            search=SearchConfig(sigma0=self.resolved_sigma0()),
            teacher=TeacherConfig(
                epsilon0=self.epsilon0,
                epsilon_decay=self.epsilon_decay,
                delay_steps=self.delay,
            ),
            sequential=SequentialConfig(n_coach_episodes=self.coach_episodes),
            robust=RobustConfig(n_sure=self.robust_sure, chance_until=self.robust_chance_until),
            advice_rollouts=self.advice_rollouts,
        )

    def key(self) -> str:
        """Hash of everything that determines the results (for resuming).

        Options added later are left out while unset, so a spec that does not use them keeps
        the key (and the finished blocks) it had before they existed.
        """
        spec = {k: v for k, v in asdict(self).items() if not (k in UNSET_UNKEYED and v is None)}
        payload = json.dumps(spec, sort_keys=True) + __version__
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Placement:
    """Where an experiment's blocks run (never changes the results)."""

    executor: str = option(
        "local",
        help="local worker processes, or a Ray cluster (pip install 'coachlab[ray]')",
        choices=("local", "ray"),
    )
    address: str | None = option(
        None,
        help="Ray cluster address (auto, host:6379, ray://host:10001); unset: a local Ray "
        "instance (the server: COACHLAB_RAY_ADDRESS)",
        max_len=200,
    )

    def __post_init__(self) -> None:
        """Check the fields; an address needs the Ray executor."""
        _validate(self)
        if self.address and self.executor != "ray":
            raise ValueError("address needs executor ray")


def spec_from_dict(data: Mapping[str, Any]) -> ExperimentSpec:
    """Inverse of ``dataclasses.asdict`` (JSON lists become tuples; old field names are read).

    Raises:
        ValueError: If the spec is invalid.
        TypeError: For an unknown field.
    """
    return ExperimentSpec(**{LEGACY_NAMES.get(k, k): v for k, v in data.items()})
