"""The background writer: everything flushed on close, death of its process detected and healed."""

from __future__ import annotations

import os
import signal
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sqlalchemy import create_engine, func, select
from sqlalchemy.orm import Session
from sqlalchemy.pool import StaticPool

from coachlab.storage.db import open_engine
from coachlab.storage.models import (
    Base,
    EpisodeRow,
    FeedbackEventRow,
    StepSampleRow,
    TeachingSessionRow,
)
from coachlab.storage.writer import BatchWriter, write_ops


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


def feedback_row(sid: str, seq: int, frame_id: int) -> dict:
    return {
        "session_id": sid,
        "seq": seq,
        "frame_id": frame_id,
        "i_episode": 0,
        "step": seq,
        "server_time": 1.0,
        "client_time": None,
        "seen_frame_id": None,
        "key": "ArrowLeft",
        "kind": "down",
        "h": [-1.0],
        "is_applied": True,
        "reason": None,
    }


@pytest.mark.reliability
def test_a_poison_row_costs_no_other_sessions_row_and_is_reported(engine, figures):
    """Poison row: three sessions' rows share one batch; one row holds 2**70, which SQLite
    cannot bind (it once made the writer drop the whole batch). Only that row may be refused;
    every other session's rows must be stored, and the refusal reported."""
    writer = BatchWriter(engine, max_delay=10.0)  # everything below goes in one batch
    seqs: dict[str, list[int]] = {}
    for sid in ("good1", "bad", "good2"):
        seqs[sid] = [writer.insert(TeachingSessionRow, session_row(sid))]
        for i in range(50):
            frame = 2**70 if (sid == "bad" and i == 7) else i
            seqs[sid].append(writer.insert(FeedbackEventRow, feedback_row(sid, i, frame)))
    writer.update_session("good1", status="closed")
    assert not writer.flush(30)  # one row was refused: flush must not say "all written"
    figures(
        rows_in_batch=3 * 51 + 1,
        rows_refused=writer.n_errors,
        other_sessions_rows_lost=100
        - count(engine, FeedbackEventRow, "good1")
        - count(engine, FeedbackEventRow, "good2"),
    )
    # By hand: 2 good sessions x (1 session row + 50 feedback rows) + 1 update are written,
    # the bad session's 50 good rows too; exactly one row (frame 2**70) is refused.
    assert writer.n_errors == 1 and writer.n_written == 2 * 51 + 1 + 50
    for sid in ("good1", "good2"):
        assert count(engine, FeedbackEventRow, sid) == 50
        assert all(writer.is_stored(s) for s in seqs[sid])
    assert count(engine, FeedbackEventRow, "bad") == 49
    assert [writer.is_stored(s) for s in seqs["bad"]].count(False) == 1
    assert writer.is_stored(seqs["bad"][8]) is False  # position 0 is the session row
    with Session(engine) as db:
        assert db.get(TeachingSessionRow, "good1").status == "closed"
    writer.close()


def test_a_refused_parent_fails_only_its_own_children(engine):
    writer = BatchWriter(engine, max_delay=10.0)
    bad = session_row("bad") | {"seed": 2**70}
    writer.insert(TeachingSessionRow, bad)
    for i in range(5):
        writer.insert(StepSampleRow, sample_row("bad", i))  # foreign key to the refused row
    writer.insert(TeachingSessionRow, session_row("ok"))
    for i in range(7):
        writer.insert(StepSampleRow, sample_row("ok", i))
    writer.close()
    assert writer.n_errors == 6 and writer.n_written == 8
    assert count(engine, StepSampleRow, "ok") == 7 and count(engine, StepSampleRow, "bad") == 0


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 300), data=st.data())
def test_bisection_refuses_exactly_the_bad_rows(n, data):
    bad = data.draw(st.sets(st.integers(0, n - 1), max_size=min(n, 8)))
    engine = create_engine(
        "sqlite://", poolclass=StaticPool, connect_args={"check_same_thread": False}
    )
    Base.metadata.create_all(engine)
    ops = [("i", TeachingSessionRow, session_row("s1"))]
    ops += [("i", StepSampleRow, sample_row("s1", 2**70 if i in bad else i)) for i in range(n)]
    n_ok, failed = write_ops(engine, ops)
    assert failed == sorted(1 + i for i in bad) and n_ok == 1 + n - len(bad)
    assert count(engine, StepSampleRow) == n - len(bad)


def test_an_unreachable_database_is_retried_not_dropped(engine):
    """A locked database (busy) is a reason to wait, never to drop rows."""
    writer = BatchWriter(engine, max_delay=0.05)
    writer.insert(TeachingSessionRow, session_row("s1"))
    assert writer.flush(20)
    locker = engine.raw_connection()
    locker.execute("BEGIN EXCLUSIVE")  # holds off every writer past its 5 s busy timeout
    try:
        seqs = [writer.insert(StepSampleRow, sample_row("s1", i)) for i in range(20)]
        deadline = time.monotonic() + 20
        while writer.retrying is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert writer.retrying is not None and "locked" in writer.retrying
        assert writer.is_stored(seqs[-1]) is None  # not settled, and certainly not "stored"
    finally:
        locker.rollback()
        locker.close()
    assert writer.flush(30)
    assert writer.retrying is None and writer.n_errors == 0
    assert all(writer.is_stored(s) for s in seqs) and count(engine, StepSampleRow) == 20
    writer.close()


def test_a_resent_batch_is_written_once_and_counts_as_stored(engine):
    """A writer that died after its commit, before its ack, gets the batch again."""
    ops = [("i", TeachingSessionRow, session_row("s1"))]
    ops += [("i", FeedbackEventRow, feedback_row("s1", i, i)) for i in range(1, 11)]
    assert write_ops(engine, ops) == (11, [])
    assert write_ops(engine, ops, is_resend=True) == (11, [])
    assert count(engine, FeedbackEventRow) == 10  # (session_id, seq) is unique: no duplicate
    # In a first send the same conflict is an error, isolated and reported row by row.
    n_ok, failed = write_ops(engine, ops)
    assert n_ok == 0 and failed == list(range(11))
    assert count(engine, FeedbackEventRow) == 10


@pytest.mark.reliability
@pytest.mark.timeout(120)
def test_postgres_stopped_and_started_under_load_loses_nothing(pg_cluster, figures):
    """Database outage: rows keep arriving while PostgreSQL is stopped for 3 s and started
    again; the writer retries (health says so) and every row is written once, none lost."""
    engine = open_engine(pg_cluster.url)
    writer = BatchWriter(engine, max_delay=0.05)
    writer.insert(TeachingSessionRow, session_row("s1"))
    assert writer.flush(30)
    seqs = []
    was_retrying = False
    t_end = time.monotonic() + 1.0
    i = 0
    while time.monotonic() < t_end:  # 1 s of load before the outage
        seqs.append(writer.insert(FeedbackEventRow, feedback_row("s1", i + 1, i)))
        i += 1
        time.sleep(0.002)
    pg_cluster.stop()
    t_end = time.monotonic() + 3.0
    while time.monotonic() < t_end:  # 3 s of load while the database is down
        seqs.append(writer.insert(FeedbackEventRow, feedback_row("s1", i + 1, i)))
        i += 1
        was_retrying = was_retrying or writer.retrying is not None
        time.sleep(0.002)
    assert was_retrying, "the writer noticed the outage"
    assert writer.is_stored(seqs[-1]) is None  # nothing claimed stored while it is down
    pg_cluster.start()
    assert writer.flush(60)
    n_logged = count(engine, FeedbackEventRow)
    figures(
        rows_sent=len(seqs),
        outage_seconds=3.0,
        rows_in_database=n_logged,
        rows_lost=len(seqs) - n_logged,
        rows_refused=writer.n_errors,
    )
    assert n_logged == len(seqs) and writer.n_errors == 0
    assert all(writer.is_stored(s) for s in seqs)
    writer.close()
    engine.dispose()
