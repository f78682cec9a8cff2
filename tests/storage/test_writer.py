"""The background writer: everything flushed on close, death of its process detected and healed."""

from __future__ import annotations

import os
import signal
import time

import pytest
from sqlalchemy import create_engine, func, select
from sqlalchemy.orm import Session
from sqlalchemy.pool import StaticPool

from coachlab.storage.db import open_engine
from coachlab.storage.models import Base, EpisodeRow, StepSampleRow, TeachingSessionRow
from coachlab.storage.writer import BatchWriter


def session_row(sid: str) -> dict:
    return {
        "id": sid,
        "created_at": 0.0,
        "task": "cartpole",
        "agent": "coach",
        "mode": "teach",
        "seed": 1,
        "config": {},
        "code_version": "test",
        "status": "live",
        "n_episodes": 0,
    }


def sample_row(sid: str, i: int) -> dict:
    return {
        "session_id": sid,
        "frame_id": i,
        "i_episode": 0,
        "step": i,
        "state": [0.0, 0.1, 0.2, 0.3],
        "action": [1.0],
        "h": [0.0],
        "cost_so_far": float(i),
    }


def count(engine, table, sid: str = "s1") -> int:
    with Session(engine) as db:
        return db.scalar(select(func.count()).select_from(table).where(table.session_id == sid))


@pytest.fixture
def engine(tmp_path):
    engine = open_engine(str(tmp_path / "log.db"))
    yield engine
    engine.dispose()


def test_writes_in_a_separate_process_and_close_flushes_everything(engine):
    writer = BatchWriter(engine, max_delay=10.0)  # nothing would be sent before close
    assert not writer.is_in_process and writer.pid not in (None, os.getpid())
    writer.insert(TeachingSessionRow, session_row("s1"))
    for i in range(5000):
        writer.insert(StepSampleRow, sample_row("s1", i))
    writer.update_session("s1", status="closed", n_episodes=3)
    writer.close()
    assert writer.n_written == 5002 and writer.n_errors == 0 and writer.backlog == 0
    assert count(engine, StepSampleRow) == 5000
    with Session(engine) as db:
        row = db.get(TeachingSessionRow, "s1")
        assert row is not None and row.status == "closed" and row.n_episodes == 3
    with pytest.raises(RuntimeError):
        writer.insert(StepSampleRow, sample_row("s1", 0))


def test_flush_means_on_disk_and_later_mutation_is_not_logged(engine):
    writer = BatchWriter(engine)
    writer.insert(TeachingSessionRow, session_row("s1"))
    row = sample_row("s1", 7)
    writer.insert(StepSampleRow, row)
    row["frame_id"] = 999  # the row was serialised when queued
    assert writer.flush(20)
    with Session(engine) as db:
        assert db.scalars(select(StepSampleRow.frame_id)).all() == [7]
    writer.close()


def test_children_are_inserted_after_their_session_within_a_batch(engine):
    writer = BatchWriter(engine)
    episode = {
        "session_id": "s1",
        "i_episode": 0,
        "cost": 1.0,
        "n_steps": 3,
        "reason": "fell",
        "mode": "teach",
        "phase": "coach",
        "n_feedback": 0,
        "frame_id": 3,
        "ended_at": 0.0,
        "theta": [[0.0]],
    }
    writer.insert(EpisodeRow, episode)  # queued before its parent on purpose
    writer.insert(TeachingSessionRow, session_row("s1"))
    writer.close()
    assert writer.n_errors == 0 and count(engine, EpisodeRow) == 1


def test_killed_writer_process_is_reported_restarted_and_nothing_is_lost(engine, caplog):
    writer = BatchWriter(engine, max_delay=0.05)
    writer.insert(TeachingSessionRow, session_row("s1"))
    assert writer.flush(20)
    first_pid = writer.pid
    assert first_pid is not None
    os.kill(first_pid, signal.SIGKILL)
    for i in range(100):
        writer.insert(StepSampleRow, sample_row("s1", i))
    assert writer.flush(30)
    assert writer.n_deaths == 1 and writer.pid != first_pid and writer.is_alive
    assert any("writer process died" in r.getMessage() for r in caplog.records)
    writer.close()
    assert count(engine, StepSampleRow) == 100


def test_a_writer_that_keeps_dying_gives_up_and_says_so(engine):
    writer = BatchWriter(engine, max_delay=0.05, max_restarts=0)
    writer.insert(TeachingSessionRow, session_row("s1"))
    assert writer.flush(20)
    assert writer.pid is not None
    os.kill(writer.pid, signal.SIGKILL)
    deadline = time.monotonic() + 10
    while writer.error is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert writer.error is not None and "died" in writer.error and not writer.is_alive
    writer.insert(StepSampleRow, sample_row("s1", 0))
    assert not writer.flush(5)  # reported, not silently "written"
    writer.close(5)
    assert writer.n_errors >= 1


def test_a_failed_batch_is_counted_and_the_writer_carries_on(engine):
    writer = BatchWriter(engine)
    writer.insert(TeachingSessionRow, session_row("s1"))
    writer.insert(TeachingSessionRow, session_row("s1"))  # duplicate primary key
    writer.insert(StepSampleRow, sample_row("s1", 1))
    writer.close()
    assert writer.n_errors == 1 and writer.n_written == 2
    assert count(engine, StepSampleRow) == 1


def test_in_memory_sqlite_is_written_in_process():
    engine = create_engine(
        "sqlite://", poolclass=StaticPool, connect_args={"check_same_thread": False}
    )
    Base.metadata.create_all(engine)
    writer = BatchWriter(engine)
    assert writer.is_in_process and writer.pid is None
    writer.insert(TeachingSessionRow, session_row("s1"))
    writer.close()
    assert writer.n_written == 1
