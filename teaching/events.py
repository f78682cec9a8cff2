"""Events into and effects out of a :class:`~coachlab.teaching.session.TeachingSession`.

The session is sans-I/O: a transport (the websocket server, a replay, a simulated teacher) turns
what happens into these events, and carries out the effects the session returns. Times are stamped
by the transport (``server_time``) and by the browser (``client_time``); the session itself never
reads a clock, so it is deterministic given its seed and the order of its events.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from coachlab.sims.base import FloatArray

ControlAction = Literal["pause", "resume", "reset", "speed", "mode", "end_episode"]
"""What a :class:`Control` event asks for."""

Mode = Literal["teach", "teleop"]
"""teach: keys are corrections h for the learner; teleop: keys drive the actuator directly."""

CONTROL_ACTIONS: tuple[ControlAction, ...] = (
    "pause",
    "resume",
    "reset",
    "speed",
    "mode",
    "end_episode",
)

#: Allowed simulation speeds (multiples of real time).
SPEED_MIN, SPEED_MAX = 0.25, 4.0


# --------------------------------------------------------------------------- events (inputs)


@dataclass(frozen=True)
class Tick:
    """One control period of wall-clock time has passed (dt = 0.02 s at speed x1)."""


@dataclass(frozen=True)
class KeyDown:
    """A key was pressed.

    Attributes:
        key: Browser key name ("ArrowLeft", "ArrowRight", "1", ...).
        client_time: Browser timestamp of the press [ms since the page's time origin].
        frame_id: Id of the last state frame the person had seen when pressing.
        server_time: Server wall-clock time the message arrived [s since the epoch].
    """

    key: str
    client_time: float | None = None
    frame_id: int | None = None
    server_time: float | None = None


@dataclass(frozen=True)
class KeyUp:
    """A key was released (fields as :class:`KeyDown`)."""

    key: str
    client_time: float | None = None
    frame_id: int | None = None
    server_time: float | None = None


@dataclass(frozen=True)
class Control:
    """A session control.

    Attributes:
        action: pause, resume, reset (restart the current episode, undoing its corrections),
            speed (``value`` = 0.25 ... 4), mode (``value`` = "teach" / "teleop"), end_episode
            (finish the current episode now; it counts).
        value: The argument of speed and mode.
        server_time: Server wall-clock time [s since the epoch].
        source: "client" (a person) or "server" (e.g. auto-pause when nobody is connected).
    """

    action: ControlAction
    value: float | str | None = None
    server_time: float | None = None
    source: Literal["client", "server"] = "client"


Event = Tick | KeyDown | KeyUp | Control
"""Everything a session accepts."""


# --------------------------------------------------------------------------- effects (outputs)


@dataclass(frozen=True)
class Frame:
    """What the person sees: one snapshot of the session.

    Attributes:
        frame_id: Steps taken since the session started (identifies the state shown).
        i_episode: Episode index (0-based).
        step: Steps taken in this episode.
        state: Task state ``(n_state,)`` after ``step`` steps.
        action: The last action applied ``(n_action,)`` [action units].
        h: Sum of the corrections applied since the previous frame ``(n_action,)``.
        cost_so_far: The episode cost up to now (summed or averaged per the task).
        held: Keys currently held down.
        mode: teach or teleop.
        phase: What the learner is doing: "coach", "ps" (sequential's policy-search phase,
            corrections ignored) or "simultaneous".
        is_paused: Whether time is stopped.
        is_finished: Whether the session reached its episode limit.
        speed: Simulation speed (multiple of real time).
        selection: Selected action dimension (joint) for multi-joint key maps.
        n_corrections: Corrections applied in this episode.
        n_applied: Corrections applied since the previous frame.
    """

    frame_id: int
    i_episode: int
    step: int
    state: tuple[float, ...]
    action: tuple[float, ...]
    h: tuple[float, ...]
    cost_so_far: float
    held: tuple[str, ...]
    mode: Mode
    phase: str
    is_paused: bool
    is_finished: bool
    speed: float
    selection: int
    n_corrections: int
    n_applied: int


@dataclass(frozen=True)
class PublishState:
    """Send this frame to whoever is watching (high rate; a transport may coalesce)."""

    frame: Frame


@dataclass(frozen=True, eq=False)
class EpisodeEnded:
    """An episode finished.

    Attributes:
        i_episode: Its index.
        cost: Episode cost (the paper's C; lower is better).
        n_steps: Steps it lasted.
        reason: "failed", "max_steps", "ended" (end_episode control) or "mode" (mode switch).
        mode: The mode it ran in.
        phase: The learner's phase during it.
        n_feedback: Corrections applied during it.
        theta: Policy weights at its end ``(n_features, n_action)`` (the checkpoint).
        frame_id: Session step count at its end.
    """

    i_episode: int
    cost: float
    n_steps: int
    reason: str
    mode: Mode
    phase: str
    n_feedback: int
    theta: FloatArray
    frame_id: int


@dataclass(frozen=True)
class FeedbackLogged:
    """A key event, stamped for the log (and acknowledged to the client).

    Attributes:
        seq: Order of this input among all logged inputs (keys and controls) of the session.
        frame_id: Session step count when it arrived: it takes effect in the next step.
        i_episode: Episode it arrived in.
        step: Episode step it arrived at.
        key: Browser key name.
        kind: "down" or "up".
        h: The correction ``(n_action,)`` it means (zeros for key-up and selection keys).
        is_applied: Whether it reaches the learner / actuator.
        reason: Why it was not applied (paused, ps_phase, repeat, finished), or what it did
            (select, teleop); None for a plain correction.
        client_time: Browser timestamp [ms].
        seen_frame_id: The frame the person had seen.
        server_time: Arrival time [s since the epoch].
    """

    seq: int
    frame_id: int
    i_episode: int
    step: int
    key: str
    kind: Literal["down", "up"]
    h: tuple[float, ...]
    is_applied: bool
    reason: str | None
    client_time: float | None
    seen_frame_id: int | None
    server_time: float | None


@dataclass(frozen=True)
class ControlLogged:
    """A control that took effect, stamped for the log (fields as :class:`FeedbackLogged`)."""

    seq: int
    frame_id: int
    i_episode: int
    step: int
    action: ControlAction
    value: float | str | None
    source: str
    server_time: float | None


@dataclass(frozen=True)
class StepSampled:
    """A decimated step sample for the log.

    Attributes:
        frame_id: Session step count after the step.
        i_episode: Episode index.
        step: Episode step after the step.
        state: State after the step ``(n_state,)``.
        action: Action applied ``(n_action,)``.
        h: Corrections applied in this step ``(n_action,)``.
        cost_so_far: Episode cost so far.
    """

    frame_id: int
    i_episode: int
    step: int
    state: tuple[float, ...]
    action: tuple[float, ...]
    h: tuple[float, ...]
    cost_so_far: float


@dataclass(frozen=True)
class SessionFinished:
    """The session reached its episode limit; further ticks do nothing."""

    n_episodes: int


@dataclass(frozen=True)
class ErrorRaised:
    """An input was refused (the session is unchanged).

    Attributes:
        code: Machine-readable reason ("unknown_key", "bad_value", ...).
        message: Human-readable explanation.
    """

    code: str
    message: str


Effect = (
    PublishState
    | EpisodeEnded
    | FeedbackLogged
    | ControlLogged
    | StepSampled
    | SessionFinished
    | ErrorRaised
)
"""Everything a session asks its transport to do."""
