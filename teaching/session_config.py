"""What defines a live teaching session: its configuration and its task (sans-I/O, pure data)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, is_dataclass, replace
from typing import Any, Literal

from coachlab.learners.coach import StepAdaptation
from coachlab.learners.credit import CreditAssigner
from coachlab.learners.delay import credit_for_delay
from coachlab.learners.search import Method
from coachlab.sims.base import Task
from coachlab.sims.registry import make
from coachlab.teaching.events import Mode

Agent = Literal["coach", "sequential", "simultaneous", "robust"]
AGENTS: tuple[Agent, ...] = ("coach", "sequential", "simultaneous", "robust")
MODES: tuple[Mode, ...] = ("teach", "teleop")
#: Tasks whose new sessions adapt COACH's step sizes by default (``step_adaptation``): the
#: pendulum, where it lowered the live benchmark's median best episode cost (issue 14); the
#: other tasks were not measured with it.
STEP_ADAPTATION_TASKS = frozenset({"pendulum"})
#: The sign memory's rate of the sessions logged before ``step_memory`` existed (their replay).
OLD_STEP_MEMORY = 0.1


@dataclass(frozen=True)
class SessionConfig:
    """Everything that defines a teaching session (stored with it, so it can be replayed)."""

    task: str = "cartpole"
    """Task registry name."""
    agent: Agent = "coach"
    """coach, sequential or simultaneous."""
    mode: Mode = "teach"
    """Initial mode: teach (keys are corrections) or teleop (keys drive the actuator)."""
    seed: int = 0
    """Seed of the session's random generator (start noise, PS samples)."""
    beta: float = 0.3
    """COACH human-model learning rate (paper Alg. 3)."""
    error_magnitude: tuple[float, ...] | None = None
    """COACH e per action dimension [action units]; None = half the action range."""
    credit_low: float = 0.2
    """Shortest assumed human reaction delay [s of the person's wall-clock time; simulated
    time without ``credit_wall_clock``] (uniform credit window, Knox & Stone 2009)."""
    credit_high: float = 0.6
    """Longest assumed human reaction delay [s, as ``credit_low``]."""
    immediate_credit: bool = False
    """Credit corrections to the current step (for simulated teachers without delay)."""
    delay_median: float | None = None
    """A calibrated reaction delay's median [s of wall-clock time]; with ``delay_spread`` the
    credit is a normal over past steps (:func:`coachlab.learners.delay.credit_for_delay`),
    scaled by the session's speed (:meth:`credit`), instead of the uniform
    ``credit_low``-``credit_high`` window. None: not calibrated."""
    delay_spread: float | None = None
    """The calibrated delay's robust standard deviation (scaled MAD) [s of wall-clock time]."""
    calibration_id: str | None = None
    """The delay calibration ``delay_median`` and ``delay_spread`` come from (provenance)."""
    normalised_model: bool = True
    """COACH's human model moves beta of the way to each correction at the credited state
    (``CoachConfig.normalised_model``): at a person's few presses per second the paper's step
    leaves the learning rate near 0.1 (issue 14). False: the paper's Alg. 3 step."""
    keys_at_seen_state: bool = True
    """A key whose meaning depends on the state (the pendulum's "push the weight right") is read
    in the state the person pressed about: the frame on screen at the press (the key message's
    ``frame_id``), less the calibrated reaction delay when the session has one, not in the state
    when it arrives. False: the arrival state."""
    periodic_features: bool = True
    """The RBF grid wraps the task's periodic variables (``TaskSpec.feature_periods``: the
    pendulum's angle, whose goal sits on the wrap). False: the plain grid over the same edges,
    with which sessions logged before the option existed ran (and replay)."""
    credit_at_shown_frame: bool = True
    """A correction's credit window is counted back from the frame on screen at the press (the
    key message's ``frame_id``), not from the step at which the key arrived: the frame-to-screen
    and key-to-server latencies are then inside the window instead of added to the delay (a
    practice calibration measures press minus shown time on the page, without them). The
    arrival step when the frame is unknown, not of the running episode or older than
    ``TeachingSession``'s ring. False: the arrival step, with which sessions logged before the
    option existed ran (and replay)."""
    credit_wall_clock: bool = True
    """The uniform window ``credit_low``-``credit_high`` is a person's reaction in wall-clock
    seconds, so at speed S it spans S times as many simulated steps (:meth:`credit`), as a
    calibrated delay does. False: the window in simulated seconds whatever the speed, with
    which sessions logged before the option existed ran (and replay)."""
    step_adaptation: bool | None = None
    """COACH's policy steps shrink where corrections keep flipping and grow back where they agree
    (``CoachConfig.step_adaptation``, Rprop-style; Riedmiller & Braun 1993), so a delayed
    teacher's limit cycle about a held state damps itself. None: the task's default
    (:data:`STEP_ADAPTATION_TASKS`; the stored config holds the resolved value). False (what
    sessions logged before the option ran): the paper's Alg. 3 step."""
    step_memory: float = StepAdaptation.memory
    """Rate of step adaptation's sign memory (``StepAdaptation.memory``): 0.01 averages a
    weight's credited signs over ~100 corrections, so the runs of ~6 same-sign presses of a
    delayed teacher's limit cycle about the pendulum's top read as flipping, not agreeing
    (measured on the profile and the live benchmark, issue 14). 0.1: what sessions logged before
    the option ran with (and replay)."""
    n_coach_episodes: int = 30
    """Sequential: COACH episodes before policy search (paper: 30 for real users)."""
    search_method: Method = "pibb-cma"
    """Policy search of the hybrids: cem, pibb or pibb-cma."""
    n_samples: int = 10
    """Rollouts per PS update, M (paper: 10)."""
    sigma0: float | None = None
    """PS exploration std [action units]; None = the task's calibrated value."""
    max_episodes: int | None = None
    """Stop after this many episodes (None = teach for as long as the person likes)."""
    max_steps: int | None = None
    """Episode horizon override [steps] (None = the task's)."""
    sample_every: int = 10
    """Log one step sample every this many steps (10 = 5 Hz)."""
    task_params: Mapping[str, float] | None = None
    """Overrides of the task's parameter dataclass (e.g. ``{"start_noise": 0.05}``); None keeps the
    task's defaults (the same start distribution as the headless runner)."""

    def __post_init__(self) -> None:
        if self.step_adaptation is None:
            object.__setattr__(self, "step_adaptation", self.task in STEP_ADAPTATION_TASKS)
        if self.agent not in AGENTS:
            raise ValueError(f"agent must be one of {', '.join(AGENTS)}, got {self.agent!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not 0 <= self.credit_low <= self.credit_high:
            raise ValueError("need 0 <= credit_low <= credit_high")
        if (self.delay_median is None) != (self.delay_spread is None):
            raise ValueError("give delay_median and delay_spread together")
        if self.delay_median is not None and self.immediate_credit:
            raise ValueError("immediate_credit and a calibrated delay exclude each other")
        if self.delay_median is not None:
            credit_for_delay(self.delay_median, self.delay_spread or 0.0)  # raises if invalid
        if not 0.0 < self.step_memory <= 1.0:
            raise ValueError(f"step_memory must be in (0, 1], got {self.step_memory}")
        if self.n_coach_episodes < 0 or self.sample_every < 1:
            raise ValueError("n_coach_episodes must be >= 0 and sample_every >= 1")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ValueError(f"max_episodes must be >= 1, got {self.max_episodes}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")

    def credit(self, dt: float, speed: float = 1.0) -> CreditAssigner:
        """The credit assigner these settings give at control step ``dt`` and session ``speed``.

        A calibrated delay is a person's reaction time in wall-clock seconds; at speed S the
        session takes S simulated steps per wall-clock step, so a delay of d wall seconds spans
        S d simulated seconds and the credit is for N(S median, S spread) over simulated steps
        (e.g. 0.3 s at speed 4 centres it 60 steps back, not 15). The uniform window
        ``credit_low``-``credit_high`` is a reaction time too and scales the same way (0.2-0.6 s
        at speed 4: steps 40 ... 120 back), unless ``credit_wall_clock`` is off (stored sessions
        from before the option: the window over simulated seconds at any speed).

        Args:
            dt: Control step [s of simulated time].
            speed: Simulated seconds per wall-clock second (the session's speed control).
        """
        if self.immediate_credit:
            return CreditAssigner.immediate()
        if self.delay_median is not None and self.delay_spread is not None:
            return credit_for_delay(speed * self.delay_median, speed * self.delay_spread, dt)
        scale = speed if self.credit_wall_clock else 1.0
        return CreditAssigner.uniform(scale * self.credit_low, scale * self.credit_high, dt)

    @property
    def credit_follows_speed(self) -> bool:
        """Whether the credit window in steps depends on the session's speed (:meth:`credit`)."""
        if self.immediate_credit:
            return False
        return self.delay_median is not None or self.credit_wall_clock

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        out = asdict(self)
        if self.error_magnitude is not None:
            out["error_magnitude"] = list(self.error_magnitude)
        if self.task_params is not None:
            out["task_params"] = dict(self.task_params)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SessionConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error.

        Raises:
            ValueError: On unknown keys or invalid values.
        """
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown session config keys: {', '.join(sorted(unknown))}")
        values = dict(data)
        # Sessions stored before the field existed ran the paper's step: replay them with it.
        values.setdefault("normalised_model", False)
        values.setdefault("keys_at_seen_state", False)
        values.setdefault("periodic_features", False)
        values.setdefault("credit_wall_clock", False)
        values.setdefault("credit_at_shown_frame", False)
        values.setdefault("step_adaptation", False)
        values.setdefault("step_memory", OLD_STEP_MEMORY)
        if values.get("error_magnitude") is not None:
            values["error_magnitude"] = tuple(float(e) for e in values["error_magnitude"])
        return cls(**values)


def build_task(config: SessionConfig) -> Task:
    """The task of a session, with its parameter overrides applied.

    Raises:
        KeyError: For an unknown task.
        ValueError: For overrides the task's parameters do not have.
    """
    task = make(config.task)
    overrides = config.task_params or {}
    if not overrides:
        return task
    params = getattr(task, "params", None)
    if params is None or not is_dataclass(params) or isinstance(params, type):
        raise ValueError(f"task {config.task!r} has no parameter dataclass to override")
    names = {f.name for f in fields(params)}
    unknown = set(overrides) - names
    if unknown:
        raise ValueError(f"task {config.task!r} has no parameters {', '.join(sorted(unknown))}")
    rebuilt: Task = type(task)(replace(params, **overrides))  # type: ignore[call-arg]
    return rebuilt
