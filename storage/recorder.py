"""Turn a teaching session's effects into log rows, and read a logged session back for replay."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from coachlab import __version__
from coachlab.storage.models import (
    ControlEventRow,
    EpisodeRow,
    FeedbackEventRow,
    StepSampleRow,
    TeachingSessionRow,
)
from coachlab.storage.writer import BatchWriter
from coachlab.teaching.events import (
    Control,
    ControlLogged,
    Effect,
    EpisodeEnded,
    FeedbackLogged,
    KeyDown,
    KeyUp,
    SessionFinished,
    StepSampled,
)
from coachlab.teaching.session import LoggedInput, SessionConfig


class SessionRecorder:
    """Writes one teaching session's log through a :class:`BatchWriter` (never blocks)."""

    def __init__(self, writer: BatchWriter, session_id: str) -> None:
        self.writer = writer
        self.session_id = session_id

    def start(self, config: SessionConfig, *, created_at: float | None = None) -> None:
        """Queue the session row."""
        self.writer.insert(
            TeachingSessionRow,
            {
                "id": self.session_id,
                "created_at": time.time() if created_at is None else created_at,
                "task": config.task,
                "agent": config.agent,
                "mode": config.mode,
                "seed": config.seed,
                "config": config.to_dict(),
                "code_version": __version__,
                "status": "live",
                "n_episodes": 0,
            },
        )

    def record(self, effect: Effect) -> int | None:
        """Queue the rows an effect means (effects that are not logged are ignored).

        Returns:
            The writer's sequence number of a logged input's row (key or control), so the
            caller can tell when it is stored (:meth:`BatchWriter.is_stored`); else None.
        """
        sid = self.session_id
        if isinstance(effect, FeedbackLogged):
            return self.writer.insert(
                FeedbackEventRow,
                {
                    "session_id": sid,
                    "seq": effect.seq,
                    "frame_id": effect.frame_id,
                    "i_episode": effect.i_episode,
                    "step": effect.step,
                    "server_time": effect.server_time,
                    "client_time": effect.client_time,
                    "seen_frame_id": effect.seen_frame_id,
                    "key": effect.key,
                    "kind": effect.kind,
                    "h": list(effect.h),
                    "is_applied": effect.is_applied,
                    "reason": effect.reason,
                },
            )
        if isinstance(effect, ControlLogged):
            return self.writer.insert(
                ControlEventRow,
                {
                    "session_id": sid,
                    "seq": effect.seq,
                    "frame_id": effect.frame_id,
                    "i_episode": effect.i_episode,
                    "step": effect.step,
                    "action": effect.action,
                    "value": None if effect.value is None else json.dumps(effect.value),
                    "source": effect.source,
                    "server_time": effect.server_time,
                },
            )
        if isinstance(effect, EpisodeEnded):
            self.writer.insert(
                EpisodeRow,
                {
                    "session_id": sid,
                    "i_episode": effect.i_episode,
                    "cost": effect.cost,
                    "n_steps": effect.n_steps,
                    "reason": effect.reason,
                    "mode": effect.mode,
                    "phase": effect.phase,
                    "n_feedback": effect.n_feedback,
                    "frame_id": effect.frame_id,
                    "ended_at": time.time(),
                    "theta": effect.theta.tolist(),
                },
            )
            self.writer.update_session(sid, n_episodes=effect.i_episode + 1)
        elif isinstance(effect, StepSampled):
            self.writer.insert(
                StepSampleRow,
                {
                    "session_id": sid,
                    "frame_id": effect.frame_id,
                    "i_episode": effect.i_episode,
                    "step": effect.step,
                    "state": list(effect.state),
                    "action": list(effect.action),
                    "h": list(effect.h),
                    "cost_so_far": effect.cost_so_far,
                },
            )
        elif isinstance(effect, SessionFinished):
            self.writer.update_session(sid, status="finished", ended_at=time.time())
        return None

    def resume(self) -> None:
        """Mark a session that is being resumed from its log as live again."""
        self.writer.update_session(self.session_id, status="live", ended_at=None)

    def close(self, status: str = "closed") -> None:
        """Mark the session as no longer live (unless it finished)."""
        self.writer.update_session(self.session_id, status=status, ended_at=time.time())


@dataclass(frozen=True)
class LoggedSession:
    """A session as read back from the database.

    Attributes:
        session_id: Its id.
        config: Its configuration (seed included).
        status: live, finished or closed.
        inputs: Its key and control events, in order.
        episodes: ``(i_episode, cost, theta)`` of its logged episodes, in order.
        meta: The session row's other columns.
    """

    session_id: str
    config: SessionConfig
    status: str
    inputs: tuple[LoggedInput, ...]
    episodes: tuple[tuple[int, float, list[Any]], ...]
    meta: dict[str, Any]


def load_session(engine: Engine, session_id: str) -> LoggedSession | None:
    """Read a session's config, inputs and episodes (None if there is no such session)."""
    with Session(engine) as db:
        row = db.get(TeachingSessionRow, session_id)
        if row is None:
            return None
        inputs: list[LoggedInput] = []
        for fb in db.scalars(
            select(FeedbackEventRow).where(FeedbackEventRow.session_id == session_id)
        ):
            cls = KeyDown if fb.kind == "down" else KeyUp
            event = cls(fb.key, fb.client_time, fb.seen_frame_id, fb.server_time)
            inputs.append(LoggedInput(fb.seq, fb.frame_id, event))
        for ctl in db.scalars(
            select(ControlEventRow).where(ControlEventRow.session_id == session_id)
        ):
            value = None if ctl.value is None else json.loads(ctl.value)
            source = "server" if ctl.source == "server" else "client"
            control = Control(ctl.action, value, ctl.server_time, source)  # type: ignore[arg-type]
            inputs.append(LoggedInput(ctl.seq, ctl.frame_id, control))
        episodes = tuple(
            (ep.i_episode, ep.cost, ep.theta)
            for ep in db.scalars(
                select(EpisodeRow)
                .where(EpisodeRow.session_id == session_id)
                .order_by(EpisodeRow.i_episode)
            )
        )
        meta = {
            "created_at": row.created_at,
            "ended_at": row.ended_at,
            "code_version": row.code_version,
            "task": row.task,
            "agent": row.agent,
            "mode": row.mode,
            "seed": row.seed,
            "study_id": row.study_id,
        }
        return LoggedSession(
            session_id=row.id,
            config=SessionConfig.from_dict(row.config),
            status=row.status,
            inputs=tuple(sorted(inputs, key=lambda i: i.seq)),
            episodes=episodes,
            meta=meta,
        )
