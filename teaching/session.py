"""The sans-I/O live teaching session: events in (ticks, keys, controls), effects out.

One :class:`TeachingSession` is one person (or simulated teacher) teaching one task with one
agent, run as ``n_runs = 1`` of the batched task and learner code:

- ``coach``: COACH (paper Alg. 3) learns from every correction; each episode continues from the
  corrected policy.
- ``sequential``: COACH for the first ``n_coach_episodes`` taught episodes, then episodic policy
  search (PI^BB-CMA by default) from the COACH result; corrections are ignored in that phase.
- ``simultaneous``: Simultaneous COACH+PS (paper Alg. 4) via
  :class:`~coachlab.learners.hybrid.Simultaneous`; COACH runs inside every rollout and the PS
  update (ask / tell) runs between rollouts.

In ``teleop`` mode the keys drive the actuator directly and the learner is left alone, for the
paper's Table 2 comparison. Time only passes through :class:`~coachlab.teaching.events.Tick`
events; a correction that arrives between ticks is applied in the next step, to the credited
features of the last 0.2-0.6 s (the default uniform human-delay window). Given the seed, the
session is a deterministic function of the order of its inputs and the step each arrived at, which
:func:`replay` uses to re-run a logged session.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from typing import Any, Literal

import numpy as np

from coachlab.learners.coach import Coach, CoachConfig
from coachlab.learners.credit import CreditAssigner
from coachlab.learners.features import RBFGrid
from coachlab.learners.hybrid import SequentialConfig, Simultaneous, SimultaneousConfig
from coachlab.learners.policy import act
from coachlab.learners.search import Gaussian, Method, SearchConfig, ask, tell
from coachlab.sims.base import FloatArray, Task
from coachlab.sims.registry import make
from coachlab.teaching.defaults import PS_SIGMA0
from coachlab.teaching.events import (
    CONTROL_ACTIONS,
    SPEED_MAX,
    SPEED_MIN,
    Control,
    ControlLogged,
    Effect,
    EpisodeEnded,
    ErrorRaised,
    Event,
    FeedbackLogged,
    Frame,
    KeyDown,
    KeyUp,
    Mode,
    PublishState,
    SessionFinished,
    StepSampled,
    Tick,
)
from coachlab.teaching.keymaps import KeyMap, keymap_for

Agent = Literal["coach", "sequential", "simultaneous"]
AGENTS: tuple[Agent, ...] = ("coach", "sequential", "simultaneous")
MODES: tuple[Mode, ...] = ("teach", "teleop")

#: Task parameter overrides for live sessions: the cart-pole starts exactly balanced, where a
#: zero policy never falls and there is nothing to teach, so live sessions add start noise.
LIVE_TASK_PARAMS: dict[str, dict[str, float]] = {"cartpole": {"start_noise": 0.02}}

#: Policy-search exploration std per task [action units] (DESIGN.md calibration); other tasks use
#: half their action range.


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
    """Shortest assumed human reaction delay [s] (uniform credit window, Knox & Stone 2009)."""
    credit_high: float = 0.6
    """Longest assumed human reaction delay [s]."""
    immediate_credit: bool = False
    """Credit corrections to the current step (for simulated teachers without delay)."""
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
    """Overrides of the task's parameter dataclass (e.g. ``{"start_noise": 0.05}``); None uses
    :data:`LIVE_TASK_PARAMS` for the task."""

    def __post_init__(self) -> None:
        if self.agent not in AGENTS:
            raise ValueError(f"agent must be one of {', '.join(AGENTS)}, got {self.agent!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not 0 <= self.credit_low <= self.credit_high:
            raise ValueError("need 0 <= credit_low <= credit_high")
        if self.n_coach_episodes < 0 or self.sample_every < 1:
            raise ValueError("n_coach_episodes must be >= 0 and sample_every >= 1")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ValueError(f"max_episodes must be >= 1, got {self.max_episodes}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")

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
    overrides = (
        LIVE_TASK_PARAMS.get(config.task, {}) if config.task_params is None else config.task_params
    )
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


@dataclass
class _Episode:
    """Mutable state of the running episode."""

    state: FloatArray
    theta_start: FloatArray
    psi_start: FloatArray
    step: int = 0
    total_cost: float = 0.0
    n_feedback: int = 0
    action: FloatArray = field(default_factory=lambda: np.zeros(0))


class TeachingSession:
    """A live teaching session (see the module docstring). Not thread-safe: one owner drives it.

    Attributes:
        config: The session's configuration.
        task: The task being taught.
        keymap: The task's key map.
        costs: Costs of the finished episodes, in order.
    """

    def __init__(self, config: SessionConfig, task: Task | None = None) -> None:
        """Build the task, features and learner and start the first episode."""
        self.config = config
        self.task = task if task is not None else build_task(config)
        spec = self.task.spec
        self.keymap: KeyMap = keymap_for(self.task)
        self._rng = np.random.default_rng(config.seed)
        self._grid = RBFGrid.for_task(spec)
        self._low, self._high = spec.action_bounds
        self._horizon = config.max_steps or spec.max_steps
        n_features, n_action = self._grid.n_features, spec.n_action
        self._shape = (n_features, n_action)
        credit = (
            CreditAssigner.immediate()
            if config.immediate_credit
            else CreditAssigner.uniform(config.credit_low, config.credit_high, spec.dt)
        )
        coach_config = CoachConfig(config.beta, config.error_magnitude, credit)
        self._coach = Coach(
            coach_config, np.zeros((1, n_features, n_action)), self._low, self._high
        )
        sigma0 = config.sigma0
        if sigma0 is None:
            sigma0 = PS_SIGMA0.get(spec.name, float(np.max(0.5 * (self._high - self._low))))
        self._search = SearchConfig.for_method(
            config.search_method,
            sigma0=sigma0,
            n_samples=config.n_samples,
            n_elite=max(1, min(5, config.n_samples // 2)),
        )
        self._hybrid: Simultaneous | None = None
        if config.agent == "simultaneous":
            start = Gaussian.isotropic(np.zeros((1, n_features * n_action)), sigma0)
            self._hybrid = Simultaneous(SimultaneousConfig().search(self._search), start)
        # Sequential's PS phase refines the taught policy: it explores with a fraction of sigma0.
        self._phase_search = SequentialConfig(config.n_coach_episodes).search(self._search)
        self._ps_dist: Gaussian | None = None
        self._ps_samples = np.zeros((0, n_features * n_action))
        self._ps_costs: list[float] = []
        self._n_taught = 0
        self.mode: Mode = config.mode
        self.costs: list[float] = []
        self.is_paused = False
        self.is_finished = False
        self.speed = 1.0
        self._budget = 0.0
        self._selection = 0
        self._held: dict[str, None] = {}
        self._pending: list[FloatArray] = []
        self._h_recent = np.zeros(n_action)
        self._n_applied_recent = 0
        self._seq = 0
        self.frame_id = 0
        self.i_episode = 0
        self._episode = self._new_episode(self._coach.theta[0])

    # ------------------------------------------------------------------ public API

    @property
    def phase(self) -> str:
        """coach, ps (sequential after its COACH phase) or simultaneous."""
        if self.config.agent == "simultaneous":
            return "simultaneous"
        if self._ps_dist is not None:
            return "ps"
        return "coach"

    @property
    def theta(self) -> FloatArray:
        """Current policy weights ``(n_features, n_action)`` (a copy)."""
        return np.array(self._coach.theta[0])

    @property
    def state(self) -> FloatArray:
        """Current task state ``(n_state,)`` (a copy)."""
        return np.array(self._episode.state)

    @property
    def step(self) -> int:
        """Steps taken in the current episode."""
        return self._episode.step

    def policy_action(self) -> FloatArray:
        """What the current policy does in the current state ``(n_action,)``."""
        feats = self._grid(self.task.observe(self._episode.state[None]))
        return act(feats, self._coach.theta[0], self._low, self._high)[0]

    def frame(self) -> Frame:
        """The current snapshot (what a newly connected viewer should see)."""
        ep = self._episode
        return Frame(
            frame_id=self.frame_id,
            i_episode=self.i_episode,
            step=ep.step,
            state=tuple(float(v) for v in ep.state),
            action=tuple(float(v) for v in ep.action),
            h=tuple(float(v) for v in self._h_recent),
            cost_so_far=self._cost_so_far(),
            held=tuple(self._held),
            mode=self.mode,
            phase=self.phase,
            is_paused=self.is_paused,
            is_finished=self.is_finished,
            speed=self.speed,
            selection=self._selection,
            n_corrections=ep.n_feedback,
            n_applied=self._n_applied_recent,
        )

    def handle(self, event: Event) -> list[Effect]:
        """Process one event and return what the transport should do."""
        if isinstance(event, Tick):
            return self._on_tick()
        if isinstance(event, KeyDown):
            return self._on_key_down(event)
        if isinstance(event, KeyUp):
            return self._on_key_up(event)
        if isinstance(event, Control):
            return self._on_control(event)
        return [ErrorRaised("unknown_event", f"unknown event {type(event).__name__}")]

    def advance_to(self, frame_id: int) -> list[Effect]:
        """Take steps, ignoring pause and speed, until ``frame_id`` steps are done (for replay).

        Raises:
            ValueError: If ``frame_id`` is in the past.
        """
        if frame_id < self.frame_id:
            raise ValueError(f"cannot go back from step {self.frame_id} to {frame_id}")
        effects: list[Effect] = []
        while self.frame_id < frame_id and not self.is_finished:
            effects.extend(self._advance())
        return effects

    # ------------------------------------------------------------------ episodes

    def _new_episode(self, theta: FloatArray) -> _Episode:
        self._coach.theta[0] = theta
        self._coach.reset_history()
        state = self.task.reset(1, rng=self._rng)[0]
        return _Episode(
            state=state,
            theta_start=np.array(theta),
            psi_start=np.array(self._coach.psi[0]),
            action=np.zeros(self.task.spec.n_action),
        )

    def _cost_so_far(self) -> float:
        ep = self._episode
        if self.task.spec.aggregate == "mean":
            return ep.total_cost / max(ep.step, 1)
        return ep.total_cost

    def _episode_cost(self, is_failed: bool) -> float:
        ep = self._episode
        states = ep.state[None]
        extra = float(self.task.fail_cost(states, np.array([ep.step]))[0]) if is_failed else 0.0
        if self.task.spec.aggregate == "mean":
            steps = self._horizon if is_failed else max(ep.step, 1)
            return (ep.total_cost + extra) / steps
        return ep.total_cost + extra

    def _finish_episode(self, reason: str) -> list[Effect]:
        """End the running episode, update the learner, start the next one."""
        ep = self._episode
        cost = self._episode_cost(reason == "failed")
        theta_end = np.array(self._coach.theta[0])
        phase = self.phase
        effects: list[Effect] = [
            EpisodeEnded(
                i_episode=self.i_episode,
                cost=cost,
                n_steps=ep.step,
                reason=reason,
                mode=self.mode,
                phase=phase,
                n_feedback=ep.n_feedback,
                theta=theta_end,
                frame_id=self.frame_id,
            )
        ]
        self.costs.append(cost)
        next_theta = theta_end
        if self.mode == "teach":
            next_theta = self._learn(ep.theta_start, theta_end, cost)
        self.i_episode += 1
        self._pending.clear()
        if self.config.max_episodes is not None and self.i_episode >= self.config.max_episodes:
            self.is_finished = True
            effects.append(SessionFinished(self.i_episode))
        self._episode = self._new_episode(next_theta)
        return effects

    def _learn(self, theta_start: FloatArray, theta_end: FloatArray, cost: float) -> FloatArray:
        """The agent's between-rollouts update; returns the next rollout's weights."""
        if self._hybrid is not None:
            nxt = self._hybrid.after_rollout(
                theta_start.reshape(1, -1),
                theta_end.reshape(1, -1),
                np.array([cost]),
                rng=self._rng,
            )
            return nxt[0].reshape(self._shape)
        if self.config.agent == "coach":
            return theta_end
        # Sequential: COACH for n_coach_episodes taught episodes, then PS from its result.
        if self._ps_dist is None:
            self._n_taught += 1
            if self._n_taught < self.config.n_coach_episodes:
                return theta_end
            self._ps_dist = Gaussian.isotropic(theta_end.reshape(1, -1), self._phase_search.sigma0)
            self._ps_samples = ask(self._ps_dist, self._phase_search.n_samples, rng=self._rng)[0]
            self._ps_costs = []
            return self._ps_samples[0].reshape(self._shape)
        self._ps_costs.append(cost)
        if len(self._ps_costs) == self._phase_search.n_samples:
            costs = np.array(self._ps_costs)[None]
            self._ps_dist = tell(self._phase_search, self._ps_dist, self._ps_samples[None], costs)
            self._ps_samples = ask(self._ps_dist, self._phase_search.n_samples, rng=self._rng)[0]
            self._ps_costs = []
        return self._ps_samples[len(self._ps_costs)].reshape(self._shape)

    def _advance(self) -> list[Effect]:
        """One simulation step (with the corrections that arrived since the previous one)."""
        ep = self._episode
        states = ep.state[None]
        feats = self._grid(self.task.observe(states))
        self._coach.observe(feats)
        h_step = np.zeros(self.task.spec.n_action)
        if self._pending:
            for h in self._pending:
                self._coach.correct(h[None])
                h_step += h
            ep.n_feedback += len(self._pending)
            self._n_applied_recent += len(self._pending)
            self._pending.clear()
        self._h_recent += h_step
        if self.mode == "teleop":
            action = self.keymap.teleop_action(
                tuple(self._held), ep.state, self._selection, self._low, self._high
            )
        else:
            action = act(feats, self._coach.theta[0], self._low, self._high)[0]
        ep.total_cost += float(self.task.step_cost(states, action[None])[0])
        ep.state = self.task.step(states, action[None])[0]
        ep.action = action
        ep.step += 1
        self.frame_id += 1
        effects: list[Effect] = []
        if ep.step % self.config.sample_every == 0:
            effects.append(
                StepSampled(
                    frame_id=self.frame_id,
                    i_episode=self.i_episode,
                    step=ep.step,
                    state=tuple(float(v) for v in ep.state),
                    action=tuple(float(v) for v in action),
                    h=tuple(float(v) for v in h_step),
                    cost_so_far=self._cost_so_far(),
                )
            )
        if bool(self.task.is_failed(ep.state[None])[0]):
            effects.extend(self._finish_episode("failed"))
        elif ep.step >= self._horizon:
            effects.extend(self._finish_episode("max_steps"))
        return effects

    # ------------------------------------------------------------------ event handlers

    def _on_tick(self) -> list[Effect]:
        if self.is_paused or self.is_finished:
            return []
        self._budget += self.speed
        effects: list[Effect] = []
        while self._budget >= 1.0 and not self.is_finished:
            self._budget -= 1.0
            effects.extend(self._advance())
        if self._budget < 1.0 and not effects and self.speed < 1.0:
            return []  # slow motion: nothing moved this tick
        effects.append(self._publish())
        return effects

    def _publish(self) -> PublishState:
        frame = self.frame()
        self._h_recent = np.zeros_like(self._h_recent)
        self._n_applied_recent = 0
        return PublishState(frame)

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _key_effect(
        self,
        event: KeyDown | KeyUp,
        h: FloatArray,
        is_applied: bool,
        reason: str | None,
    ) -> FeedbackLogged:
        return FeedbackLogged(
            seq=self._next_seq(),
            frame_id=self.frame_id,
            i_episode=self.i_episode,
            step=self._episode.step,
            key=event.key,
            kind="down" if isinstance(event, KeyDown) else "up",
            h=tuple(float(v) for v in h),
            is_applied=is_applied,
            reason=reason,
            client_time=event.client_time,
            seen_frame_id=event.frame_id,
            server_time=event.server_time,
        )

    def _idle_reason(self) -> str | None:
        """Why no episode is running ("finished", "paused"), or None while one runs."""
        if self.is_finished:
            return "finished"
        if self.is_paused:
            return "paused"
        return None

    def _on_key_down(self, event: KeyDown) -> list[Effect]:
        if event.key not in self.keymap.keys:
            known = ", ".join(self.keymap.keys)
            return [
                ErrorRaised("unknown_key", f"key {event.key!r} not in this task's map: {known}")
            ]
        zeros = np.zeros(self.task.spec.n_action)
        if event.key in self._held:
            return [self._key_effect(event, zeros, False, "repeat")]
        self._held[event.key] = None
        selection = self.keymap.select(event.key, self._selection)
        if selection is not None:
            self._selection = selection
            return [self._key_effect(event, zeros, True, "select"), self._publish()]
        h = self.keymap.correction(event.key, self._episode.state, self._selection)
        idle = self._idle_reason()
        if self.mode == "teleop":
            return [self._key_effect(event, h, idle is None, idle or "teleop"), self._publish()]
        reason = idle
        if reason is None and self.phase == "ps":
            reason = "ps_phase"
        elif reason is None and not np.any(h):
            reason = "no_effect"
        if reason is None:
            self._pending.append(h)
        return [self._key_effect(event, h, reason is None, reason)]

    def _on_key_up(self, event: KeyUp) -> list[Effect]:
        if event.key not in self.keymap.keys:
            return [ErrorRaised("unknown_key", f"key {event.key!r} not in this task's map")]
        was_held = event.key in self._held
        self._held.pop(event.key, None)
        # Outside a running episode (paused, finished) nothing is applied, releases included.
        idle = self._idle_reason()
        effects: list[Effect] = [
            self._key_effect(event, np.zeros(self.task.spec.n_action), was_held and not idle, idle)
        ]
        if self.mode == "teleop":
            effects.append(self._publish())
        return effects

    def _on_control(self, event: Control) -> list[Effect]:
        action, value = event.action, event.value
        if action not in CONTROL_ACTIONS:
            return [ErrorRaised("bad_control", f"unknown control {action!r}")]
        effects: list[Effect] = []
        if action == "pause":
            self.is_paused = True
        elif action == "resume":
            self.is_paused = False
        elif action == "speed":
            if not isinstance(value, int | float) or not SPEED_MIN <= float(value) <= SPEED_MAX:
                return [ErrorRaised("bad_value", f"speed must be {SPEED_MIN}...{SPEED_MAX}")]
            self.speed = float(value)
        elif action == "mode":
            if value not in MODES:
                return [ErrorRaised("bad_value", f"mode must be one of {', '.join(MODES)}")]
            if value != self.mode:
                if self._episode.step > 0 and not self.is_finished:
                    effects.extend(self._finish_episode("mode"))
                self.mode = "teach" if value == "teach" else "teleop"
        elif action == "end_episode":
            if self.is_finished:
                return [ErrorRaised("finished", "the session has finished")]
            effects.extend(self._finish_episode("ended"))
        elif action == "reset":
            # Restart the current episode as if it never happened: same weights, no corrections.
            ep = self._episode
            self._coach.psi[0] = ep.psi_start
            self._pending.clear()
            self._episode = self._new_episode(ep.theta_start)
        logged = ControlLogged(
            seq=self._next_seq(),
            frame_id=self.frame_id,
            i_episode=self.i_episode,
            step=self._episode.step,
            action=action,
            value=value,
            source=event.source,
            server_time=event.server_time,
        )
        return [logged, *effects, self._publish()]


# ---------------------------------------------------------------------- replay


@dataclass(frozen=True)
class LoggedInput:
    """One logged input, for replay.

    Attributes:
        seq: Its order among the session's inputs.
        frame_id: Session step count when it arrived.
        event: The key or control event.
    """

    seq: int
    frame_id: int
    event: KeyDown | KeyUp | Control


@dataclass(frozen=True)
class ReplayResult:
    """What a replay produced.

    Attributes:
        costs: Costs of the episodes it re-ran, in order.
        thetas: Their end-of-episode weights ``(n_features, n_action)``.
    """

    costs: tuple[float, ...]
    thetas: tuple[FloatArray, ...]


def replay(
    config: SessionConfig,
    inputs: Iterable[LoggedInput],
    n_episodes: int,
    *,
    task: Task | None = None,
) -> ReplayResult:
    """Re-run a session from its config (seed) and logged inputs until ``n_episodes`` ended.

    Each input is handled after exactly as many steps as when it arrived live; pause and speed
    only change wall-clock timing, so the episodes come out bit-for-bit the same.

    Args:
        config: The logged session config.
        inputs: The logged key and control events (any order; sorted by ``seq``).
        n_episodes: How many episodes to reproduce.
        task: Task instance override (defaults to the registry's).
    """
    return _rerun(config, inputs, n_episodes, task, stop_at_last_episode=True)[1]


def rebuild(
    config: SessionConfig,
    inputs: Iterable[LoggedInput],
    n_episodes: int,
    *,
    task: Task | None = None,
) -> tuple[TeachingSession, ReplayResult]:
    """Re-create a session's exact state from its log, to resume it after a restart.

    Unlike :func:`replay` (which stops once it has reproduced ``n_episodes``), this handles
    *every* logged input at the step it arrived and runs on until the ``n_episodes`` logged
    episodes have ended, so the session continues after the last thing the log knows of: its
    learner, episode, step, pause state and input counter are those of the original there.

    Args:
        config: The logged session config.
        inputs: The logged key and control events (any order; sorted by ``seq``).
        n_episodes: How many episodes the log holds.
        task: Task instance override (defaults to the registry's).

    Returns:
        The session, and the episodes it re-ran (to check against the log).
    """
    return _rerun(config, inputs, n_episodes, task, stop_at_last_episode=False)


def _rerun(
    config: SessionConfig,
    inputs: Iterable[LoggedInput],
    n_episodes: int,
    task: Task | None,
    *,
    stop_at_last_episode: bool,
) -> tuple[TeachingSession, ReplayResult]:
    session = TeachingSession(config, task)
    ended: list[EpisodeEnded] = []

    def collect(effects: Sequence[Effect]) -> None:
        ended.extend(e for e in effects if isinstance(e, EpisodeEnded))

    for item in sorted(inputs, key=lambda i: i.seq):
        if stop_at_last_episode and len(ended) >= n_episodes:
            break
        collect(session.advance_to(item.frame_id))
        if stop_at_last_episode and len(ended) >= n_episodes:
            break
        collect(session.handle(item.event))
    while len(ended) < n_episodes and not session.is_finished:
        collect(session.advance_to(session.frame_id + 1))
    ended = ended[:n_episodes]
    return session, ReplayResult(tuple(e.cost for e in ended), tuple(e.theta for e in ended))
