"""The sans-I/O live teaching session: events in (ticks, keys, controls), effects out.

One :class:`TeachingSession` is one person (or simulated teacher) teaching one task with one
agent, run as ``n_runs = 1`` of the batched task and learner code:

- ``coach``: COACH (paper Alg. 3) learns from every correction; each episode continues from the
  corrected policy.
- ``sequential``: COACH for the first ``n_coach_episodes`` taught episodes, then episodic policy
  search (PI^BB-CMA by default) from the COACH result; corrections are ignored in that phase.
- ``simultaneous``: Simultaneous COACH+PS (paper Alg. 4); COACH runs inside every rollout and
  the PS update (ask / tell) runs between rollouts.

The agents run through :mod:`coachlab.learners.agent`, the protocol the headless runner uses,
and every step is :class:`~coachlab.teaching.episodes.RowStepper`'s one-row step of the headless
kernel.

In ``teleop`` mode the keys drive the actuator directly and the learner is left alone, for the
paper's Table 2 comparison. Time only passes through :class:`~coachlab.teaching.events.Tick`
events; a correction that arrives between ticks is applied in the next step, to the credited
features of the 0.2-0.6 s of the person's wall-clock time (the default uniform human-delay
window, or a calibrated delay; either follows the speed control) before the frame that was on
screen at the press (``credit_at_shown_frame``; so the display and network latency are not
added to the delay), or before the arrival step when that frame is unknown. A key whose meaning
depends on the state (the pendulum's effector-space keys) is read in the state the person
pressed about (``keys_at_seen_state``): the frame on screen at the press, less the calibrated
reaction delay when there is one. Given the seed, the
session is a deterministic function of the order of its inputs and the step each arrived at, which
:mod:`coachlab.teaching.replay` uses to re-run a logged session (its names are re-exported here,
as are the configuration's from :mod:`coachlab.teaching.session_config`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from coachlab.learners.agent import AgentState, advised, after, next_thetas, start
from coachlab.learners.coach import Coach, CoachConfig, StepAdaptation
from coachlab.learners.credit import CreditAssigner
from coachlab.learners.features import RBFGrid
from coachlab.learners.hybrid import SequentialConfig
from coachlab.learners.policy import act
from coachlab.learners.search import SearchConfig
from coachlab.sims.base import FloatArray, Task
from coachlab.teaching.agents import AgentConfig, plan_for
from coachlab.teaching.defaults import PS_SIGMA0
from coachlab.teaching.episodes import Rollout, RowStepper, finish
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
from coachlab.teaching.replay import LoggedInput, ReplayResult, rebuild, replay
from coachlab.teaching.session_config import (
    AGENTS,
    MODES,
    Agent,
    SessionConfig,
    build_task,
)

#: Steps of past states kept to read a key in the state its person saw (2.56 s at 50 Hz: a
#: 0.6 s reaction delay at speed 4 is 120 steps).
SEEN_STEPS = 128
#: Most steps from a key's shown frame back to its arrival that its credit is counted back
#: across (``credit_at_shown_frame``): the feature history is this much longer than the
#: credit window. Older shown frames (a latency of 2.56 s at speed 1, 0.64 s at speed 4) are
#: taken for broken and credited from the arrival step.
SHOWN_LAG_STEPS = SEEN_STEPS

__all__ = [
    "AGENTS", "MODES", "Agent", "LoggedInput", "ReplayResult",
    "SessionConfig", "TeachingSession", "build_task", "rebuild", "replay",
]  # fmt: skip


@dataclass
class _Episode:
    """Mutable state of the running episode: a one-row rollout of the headless kernel."""

    rollout: Rollout
    theta_start: FloatArray
    psi_start: FloatArray
    gain_start: FloatArray
    """COACH's step factors at the start (``Coach.gain``; ones without step adaptation)."""
    sign_start: FloatArray
    """COACH's sign memories at the start (``Coach.sign``)."""
    n_feedback: int = 0

    @property
    def state(self) -> FloatArray:
        """The current state ``(n_state,)`` (a view)."""
        return self.rollout.states[0]

    @property
    def step(self) -> int:
        """Steps taken."""
        return int(self.rollout.n_steps[0])

    @property
    def action(self) -> FloatArray:
        """The last step's action ``(n_action,)`` (zeros before the first step)."""
        return self.rollout.last_action[0]


class TeachingSession:
    """A live teaching session (see the module docstring). Not thread-safe: one owner drives it.

    Attributes:
        config: The session's configuration.
        task: The task being taught.
        keymap: The task's key map.
        costs: Costs of the finished episodes, in order.
    """

    def __init__(
        self, config: SessionConfig, task: Task | None = None, *, backend: str | None = None
    ) -> None:
        """Build the task, features and learner and start the first episode.

        Args:
            config: The session's configuration.
            task: Task instance override (defaults to the registry's, with the overrides).
            backend: Kernel of the steps (see :func:`coachlab.teaching.episodes.advance`); both
                give the same bits. None: the compiled one once it is compiled in this process
                (:func:`~coachlab.teaching.episodes.warm_kernel`), numpy until then, so no tick
                waits for a compiler.
        """
        self.config = config
        self.task = task if task is not None else build_task(config)
        spec = self.task.spec
        self.keymap: KeyMap = keymap_for(self.task)
        self._rng = np.random.default_rng(config.seed)
        self._grid = RBFGrid.for_task(spec, periodic=config.periodic_features)
        self._low, self._high = spec.action_bounds
        self._horizon = config.max_steps or spec.max_steps
        n_features, n_action = self._grid.n_features, spec.n_action
        self._shape = (n_features, n_action)
        coach_config = CoachConfig(
            config.beta,
            config.error_magnitude,
            self._credit(1.0),
            config.normalised_model,
            StepAdaptation(memory=config.step_memory) if config.step_adaptation else None,
        )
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
        # The agent protocol (coachlab.learners.agent) and plans the headless runner uses too.
        self._plan = plan_for(
            config.agent,
            AgentConfig(search=self._search, sequential=SequentialConfig(config.n_coach_episodes)),
        )
        self._agent: AgentState = start(self._plan, np.zeros((1, n_features * n_action)), self._rng)
        self.mode: Mode = config.mode
        self.costs: list[float] = []
        self.is_paused = False
        self.is_finished = False
        self.speed = 1.0
        self._budget = 0.0
        self._selection = 0
        self._held: dict[str, None] = {}
        #: Corrections since the last step: h (n_action,) and its credit shift (_credit_shift).
        self._pending: list[tuple[FloatArray, int]] = []
        self._h_recent = np.zeros(n_action)
        self._n_applied_recent = 0
        self._seq = 0
        self.frame_id = 0
        self.i_episode = 0
        # States by frame id (ring), from the running episode's first frame on.
        self._seen = np.zeros((SEEN_STEPS, spec.n_state))
        self._first_frame = 0
        self._stepper = RowStepper(self.task, self._grid, self._coach, backend)
        self._lag = self._key_lag(self.speed)
        self._episode = self._new_episode(self._coach.theta[0])

    # ------------------------------------------------------------------ public API

    @property
    def phase(self) -> str:
        """coach, ps (corrections are ignored) or simultaneous.

        ps: Sequential after its COACH phase, and the robust hybrid in its policy-search
        stream's blocks (``learners/robust.py``); simultaneous: Alg. 4, and the robust hybrid in
        its taught stream's blocks.
        """
        if self.config.agent == "robust":
            return "simultaneous" if bool(advised(self._agent)[0]) else "ps"
        if self.config.agent == "simultaneous":
            return "simultaneous"
        if self._agent.phase == "ps":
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
            state=tuple(ep.state.tolist()),
            action=tuple(ep.action.tolist()),
            h=tuple(self._h_recent.tolist()),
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
        episode = _Episode(
            rollout=Rollout.start(self.task, 1, self._rng),
            theta_start=np.array(theta),
            psi_start=np.array(self._coach.psi[0]),
            gain_start=np.array(self._coach.gain[0]),
            sign_start=np.array(self._coach.sign[0]),
        )
        self._first_frame = self.frame_id
        self._seen[self.frame_id % SEEN_STEPS] = episode.state
        return episode

    def _key_lag(self, speed: float) -> int:
        """Steps from the frame shown at a press back to the state the person reacted to.

        A key message carries the frame on screen when the key went down; the person decided
        a reaction time before. With a calibrated delay (wall-clock seconds, so x ``speed``
        in steps) that state is known; without one the shown frame is the best guess (0).
        """
        if self.config.delay_median is None:
            return 0
        return int(round(speed * self.config.delay_median / self.task.spec.dt))

    def _credit(self, speed: float) -> CreditAssigner:
        """The credit at ``speed``, with room to count it back from a shown frame.

        With ``credit_at_shown_frame`` the weights are padded with :data:`SHOWN_LAG_STEPS`
        zeros (the same f_cred; a longer feature history), so a window that starts up to that
        many steps before the current one still fits in the ring.
        """
        credit = self.config.credit(self.task.spec.dt, speed)
        if not self.config.credit_at_shown_frame:
            return credit
        return credit.padded(credit.n_taps + SHOWN_LAG_STEPS)

    def _credit_shift(self, frame_id: int | None) -> int:
        """Steps from the frame shown at a press back from the step its correction is applied at.

        The next step observes the state of frame :attr:`frame_id`, so a key about the shown
        frame ``frame_id`` is credited ``frame_id``'s distance before it. 0 (the arrival step)
        without ``credit_at_shown_frame``, without a frame id, for a frame not of the running
        episode or not shown yet, and for one more than :data:`SHOWN_LAG_STEPS` old.
        """
        if not self.config.credit_at_shown_frame or frame_id is None:
            return 0
        lag = self.frame_id - frame_id
        if frame_id < self._first_frame or not 0 <= lag <= SHOWN_LAG_STEPS:
            return 0
        return lag

    def _seen_state(self, frame_id: int | None) -> FloatArray:
        """The state the person pressed about, from the key's shown frame ``frame_id``.

        That frame of the running episode less the calibrated reaction delay (not before the
        episode's first frame); the current state when the frame is not of the running
        episode, is older than the ring, or ``keys_at_seen_state`` is off.
        """
        if (
            self.config.keys_at_seen_state
            and frame_id is not None
            and self._first_frame <= frame_id <= self.frame_id
        ):
            reacted = max(self._first_frame, frame_id - self._lag)
            if self.frame_id - reacted < SEEN_STEPS:
                return self._seen[reacted % SEEN_STEPS]
        return self._episode.state

    def _cost(self, is_failed: bool) -> float:
        """The episode's cost so far (and at its end), by the headless kernel's aggregation."""
        ro = self._episode.rollout
        failed = np.array([is_failed])
        batch = finish(
            self.task, ro.totals, ro.states, ro.n_steps, failed, ro.n_feedback, self._horizon
        )
        return float(batch.costs[0])

    def _cost_so_far(self) -> float:
        return self._cost(False)

    def _finish_episode(self, reason: str) -> list[Effect]:
        """End the running episode, update the learner, start the next one."""
        ep = self._episode
        cost = self._cost(reason == "failed")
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
        self._agent = after(
            self._plan,
            self._agent,
            theta_start.reshape(1, 1, -1),
            theta_end.reshape(1, 1, -1),
            np.array([[cost]]),
            rng=self._rng,
        )
        return next_thetas(self._agent)[0, 0].reshape(self._shape)

    def _advance(self) -> list[Effect]:
        """One step of the headless kernel on this session's one row.

        The corrections that arrived since the previous step are applied after the policy acted
        in this step, one after another, as a simulated teacher's are (so they move the policy
        from the next step on); in tele-op the held keys give the action.
        """
        ep = self._episode
        n_action = self.task.spec.n_action
        pending = self._pending
        h: FloatArray | None = None
        shifts: NDArray[np.int64] | None = None
        if pending:
            h = np.asarray([hp for hp, _ in pending], dtype=np.float64).reshape(-1, n_action)
            shifts = np.asarray([shift for _, shift in pending], dtype=np.int64)
        action = None
        if self.mode == "teleop":
            action = self.keymap.teleop_action(
                tuple(self._held), ep.state, self._selection, self._low, self._high
            )
        self._stepper.step(ep.rollout, h, action, shifts)
        h_step = None
        if h is not None:
            h_step = h.sum(axis=0)
            ep.n_feedback += len(pending)
            self._n_applied_recent += len(pending)
            pending.clear()
            self._h_recent += h_step
        self.frame_id += 1
        self._seen[self.frame_id % SEEN_STEPS] = ep.state
        effects: list[Effect] = []
        rollout = ep.rollout
        step = int(rollout.n_steps[0])
        if step % self.config.sample_every == 0:
            effects.append(
                StepSampled(
                    frame_id=self.frame_id,
                    i_episode=self.i_episode,
                    step=step,
                    state=tuple(ep.state.tolist()),
                    action=tuple(ep.action.tolist()),
                    h=(0.0,) * n_action if h_step is None else tuple(h_step.tolist()),
                    cost_so_far=self._cost_so_far(),
                )
            )
        if rollout.failed[0]:
            effects.extend(self._finish_episode("failed"))
        elif step >= self._horizon:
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
        self._h_recent.fill(0.0)  # the frame holds a copy (a tuple)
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
        idle = self._idle_reason()
        if self.mode == "teleop":
            h = self.keymap.correction(event.key, self._episode.state, self._selection)
            return [self._key_effect(event, h, idle is None, idle or "teleop"), self._publish()]
        # A correction is about what the person saw (a reaction time ago), tele-op about now.
        h = self.keymap.correction(event.key, self._seen_state(event.frame_id), self._selection)
        reason = idle
        if reason is None and self.phase == "ps":
            reason = "ps_phase"
        elif reason is None and not np.any(h):
            reason = "no_effect"
        if reason is None:
            self._pending.append((h, self._credit_shift(event.frame_id)))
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
            if float(value) != self.speed and self.config.credit_follows_speed:
                # A reaction delay is in wall-clock time: its window in steps scales with speed.
                self._coach.set_credit(self._credit(float(value)))
            self.speed = float(value)
            self._lag = self._key_lag(self.speed)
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
            self._coach.gain[0] = ep.gain_start
            self._coach.sign[0] = ep.sign_start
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
