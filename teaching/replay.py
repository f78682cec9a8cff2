"""Replaying a logged teaching session: the same config (seed) and inputs give the same episodes.

Given the seed, a :class:`~coachlab.teaching.session.TeachingSession` is a deterministic function
of the order of its inputs and the step each arrived at (speed changes are inputs too: they move
a calibrated delay's credit window), so a replay reproduces the episodes bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from coachlab.sims.base import FloatArray, Task
from coachlab.teaching.events import Control, Effect, EpisodeEnded, KeyDown, KeyUp
from coachlab.teaching.session_config import SessionConfig

if TYPE_CHECKING:
    from coachlab.teaching.session import TeachingSession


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

    Each input is handled after exactly as many steps as when it arrived live (speed changes
    included), so the episodes come out bit-for-bit the same.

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
    from coachlab.teaching.session import TeachingSession  # the session re-exports this module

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
