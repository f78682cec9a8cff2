"""The simulated teacher of eq. 12-13 for live sessions: state frames in, key presses out.

Sans-I/O, like :class:`~coachlab.teaching.session.TeachingSession`: the transport
(``coachlab teacher``, :mod:`coachlab.client`) feeds it every ``state`` message the server sends
and sends the key messages it returns when they are due, exactly as a browser would. It knows
nothing of sockets or clocks; the caller passes ``now``.

For each step the server took since the previous frame the teacher gives advice with probability
epsilon (epsilon0 x decay^episode, paper Sect. 4.1): h = sign(P_teacher(s) - P(s)) per action
dimension, flipped with probability eta (eq. 13). ``s`` is the state the learner's latest action
was taken in (the previous frame's state when frames are consecutive) and ``P(s)`` is that
action, read from the frame. Like a person it reacts after a delay (``delay_ms`` ± ``jitter_ms``)
and presses at most ``max_rate`` keys per second; advice it cannot give in time is dropped.
A press is a key-down followed ``hold_ms`` later by its key-up. The key comes from the task's key
map (for the pendulum's effector-space map, the key whose correction in the current state is h;
for multi-joint maps, a joint-selection key first).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from coachlab.learners.features import RBFGrid
from coachlab.learners.teacher import advice
from coachlab.sims.base import FloatArray, Task
from coachlab.sims.registry import make
from coachlab.teaching.episodes import TeacherPolicy
from coachlab.teaching.keymaps import KeyMap, keymap_for
from coachlab.teaching.teachers import load_teacher


@dataclass(frozen=True)
class LiveTeacherConfig:
    """Parameters of a live simulated teacher (paper eq. 12-13 plus human-like timing)."""

    eta: float = 0.0
    """Probability that an advice is wrong (flipped); paper: 0, 0.2, 0.4."""
    epsilon0: float = 0.6
    """Probability of advice per step in the first episode."""
    epsilon_decay: float = 0.95
    """Factor on epsilon per episode (paper Sect. 4.1)."""
    delay_ms: float = 300.0
    """Reaction delay from seeing a frame to pressing [ms] (people: 200-600 ms)."""
    jitter_ms: float = 50.0
    """Uniform jitter of the delay, +- this much [ms]."""
    max_rate: float = 10.0
    """Most key presses per second (a person manages about 5-10)."""
    hold_ms: float = 40.0
    """How long a key is held before its key-up [ms]."""
    teacher: str = "auto"
    """Teacher policy: auto, rbf or expert (see ``coachlab.teaching.teachers.load_teacher``)."""
    tolerance: float = 0.0
    """Perception tolerance [action units]: no press on an action dimension where
    |P_teacher(s) - P(s)| <= this (a person cannot see a tiny difference). 0 is the paper's
    teacher (eq. 12), which presses on any difference; not part of the benchmark's teacher."""

    def __post_init__(self) -> None:
        for name in ("eta", "epsilon0"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0 < self.epsilon_decay <= 1:
            raise ValueError(f"epsilon_decay must be in (0, 1], got {self.epsilon_decay}")
        if self.delay_ms < 0 or self.jitter_ms < 0 or self.jitter_ms > self.delay_ms:
            raise ValueError("need 0 <= jitter_ms <= delay_ms")
        if self.max_rate <= 0:
            raise ValueError(f"max_rate must be positive, got {self.max_rate}")
        if self.tolerance < 0:
            raise ValueError(f"tolerance must be >= 0, got {self.tolerance}")
        if not 0 < self.hold_ms * 1e-3 < 1 / self.max_rate:
            raise ValueError("hold_ms must be positive and shorter than 1 / max_rate")

    def epsilon(self, i_episode: int) -> float:
        """Advice probability per step in episode ``i_episode`` (0-based)."""
        return float(self.epsilon0 * self.epsilon_decay**i_episode)


def reaction_delay(
    config: LiveTeacherConfig, rng: np.random.Generator, size: int | None = None
) -> Any:
    """The teacher's reaction delay [s]: ``delay_ms`` plus a uniform +- ``jitter_ms`` jitter.

    The one law of its timing: the delay of each press, and of each trial of a reaction-time
    calibration (the teaching benchmark's practice calibration).

    Args:
        config: The teacher.
        rng: Random source (one uniform draw per delay).
        size: None for one delay (a float), else this many ``(size,)``.
    """
    return (config.delay_ms + rng.uniform(-config.jitter_ms, config.jitter_ms, size)) * 1e-3


@dataclass(frozen=True)
class KeyPress:
    """A key message to send at ``at`` (the caller's clock) [s].

    Attributes:
        at: When to send it.
        key: Browser key name.
        action: "down" or "up".
        seen_frame_id: The frame the teacher judged (sent as the key message's ``frame_id``).
        h: The correction meant (for the teacher's own statistics).
    """

    at: float
    key: str
    action: Literal["down", "up"]
    seen_frame_id: int
    h: tuple[float, ...]


class LiveTeacher:
    """Decides key presses from state frames (see the module docstring).

    Attributes:
        config: The teacher's parameters.
        task: The task (from the registry; only its spec, observation and key map are used).
        n_advice: Advice decided so far (pressed or dropped).
        n_dropped: Advice dropped by the rate limit.
        n_mistakes: Advice flipped on purpose (eta).
    """

    def __init__(
        self,
        task_name: str,
        config: LiveTeacherConfig,
        *,
        rng: np.random.Generator,
        policy: TeacherPolicy | None = None,
    ) -> None:
        """Load the task's teacher policy (or use ``policy``).

        Raises:
            KeyError: For an unknown task.
            ValueError: If the teacher policy kind is not available for the task.
        """
        self.config = config
        self.task: Task = make(task_name)
        self.policy: TeacherPolicy = (
            policy if policy is not None else load_teacher(task_name, config.teacher)[0]
        )
        self.keymap: KeyMap = keymap_for(self.task)
        self._grid = RBFGrid.for_task(self.task.spec)
        self._rng = rng
        self._prev: tuple[int, int, FloatArray] | None = None
        self._next_free = -np.inf
        self.n_advice = 0
        self.n_dropped = 0
        self.n_mistakes = 0

    def teacher_action(self, state: FloatArray) -> FloatArray:
        """What the teacher policy does in ``state`` ``(n_state,)`` -> ``(n_action,)``."""
        obs = self.task.observe(np.asarray(state, float)[None])
        return np.asarray(self.policy(obs, self._grid(obs))[0], float)

    def on_state(self, frame: Mapping[str, Any], now: float) -> list[KeyPress]:
        """Key messages (to send when due) for one ``state`` message received at ``now`` [s]."""
        frame_id = int(frame["frame_id"])
        episode = int(frame["episode"])
        state = np.asarray(frame["state"], float)
        prev, self._prev = self._prev, (frame_id, episode, state)
        if frame.get("paused") or frame.get("finished") or frame.get("mode") != "teach":
            return []
        if frame.get("phase") == "ps":
            return []  # the sequential hybrid ignores corrections in its policy-search phase
        if int(frame["step"]) == 0:
            return []  # nothing acted yet in this episode
        n_steps = 1
        judged = state
        if prev is not None and prev[1] == episode and prev[0] < frame_id:
            n_steps = frame_id - prev[0]
            if n_steps == 1:
                judged = prev[2]
        # At least one advice in the n_steps steps since the last frame: 1 - (1 - eps)^n.
        eps = self.config.epsilon(episode)
        if self._rng.random() >= 1.0 - (1.0 - eps) ** n_steps:
            return []
        self.n_advice += 1
        teacher = self.teacher_action(judged)[None]
        learner = np.asarray(frame["action"], float)[None]
        flip_u = self._rng.random(teacher.shape)
        given = np.zeros(1)  # the advice is given (decided above); eq. 12-13 give h and its flip
        h = advice(teacher, learner, 1.0, self.config.eta, given, flip_u)[0]
        truthful = advice(teacher, learner, 1.0, 0.0, given, flip_u)[0]
        if self.config.tolerance > 0.0:
            seen = np.abs(teacher - learner)[0] > self.config.tolerance
            h, truthful = np.where(seen, h, 0.0), np.where(seen, truthful, 0.0)
        self.n_mistakes += int(np.count_nonzero(h != truthful))
        if not np.any(h):
            return []
        at = now + reaction_delay(self.config, self._rng)
        if at < self._next_free:
            self.n_dropped += 1
            return []
        presses = self._presses(h, state, int(frame.get("selection", 0)), at, frame_id)
        if presses:
            self._next_free = (
                presses[-1].at + 1.0 / self.config.max_rate - self.config.hold_ms * 1e-3
            )
        return presses

    def _presses(
        self, h: FloatArray, state: FloatArray, selection: int, at: float, frame_id: int
    ) -> list[KeyPress]:
        """Key-down / key-up pairs meaning ``h`` (selection keys first where needed)."""
        hold = self.config.hold_ms * 1e-3
        out: list[KeyPress] = []
        hh = tuple(float(v) for v in h)
        for dim in np.flatnonzero(h):
            keys: list[str] = []
            if self.keymap.n_action > 1 and int(dim) != selection:
                select = self._select_key(int(dim), selection)
                if select is None:
                    continue
                keys.append(select)
                selection = int(dim)
            key = self._key_for(int(dim), float(h[dim]), state, selection)
            if key is None:
                continue
            keys.append(key)
            for k in keys:
                out.append(KeyPress(at, k, "down", frame_id, hh))
                out.append(KeyPress(at + hold, k, "up", frame_id, hh))
                at += hold + 0.005
        return out

    def _select_key(self, dim: int, selection: int) -> str | None:
        for key in self.keymap.keys:
            if self.keymap.select(key, selection) == dim:
                return key
        return None

    def _key_for(self, dim: int, sign: float, state: FloatArray, selection: int) -> str | None:
        """The key whose correction on ``dim`` in ``state`` has this sign."""
        for key in self.keymap.keys:
            if self.keymap.select(key, selection) is not None:
                continue
            h = self.keymap.correction(key, state, selection)
            if h[dim] == sign:
                return key
        return None
