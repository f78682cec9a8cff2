"""The whole live path against a real PostgreSQL server (``pg_url``: tests/conftest.py)."""

from __future__ import annotations

import glob
import io
import json
import time

import httpx
import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from websockets.sync.client import connect

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.db import open_engine
from coachlab.storage.export import export_session, read_table
from coachlab.storage.models import EpisodeRow, FeedbackEventRow, TeachingSessionRow

pytest.importorskip("psycopg", reason="the psycopg driver is not installed (coachlab[postgres])")
BINARIES = sorted(glob.glob("/usr/lib/postgresql/*/bin"))
pytestmark = pytest.mark.skipif(not BINARIES, reason="PostgreSQL is not installed (apt postgresql)")


def test_live_session_logs_and_exports_on_postgres(pg_url, tmp_path):
    settings = Settings(port=0, data_dir=tmp_path, database_url=pg_url, viser=False)
    srv = ServerThread(settings).start()
    try:
        r = httpx.post(f"{srv.url}/api/sessions", json={"task": "cartpole", "seed": 3,
                                                        "max_steps": 40})  # fmt: skip
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
        with connect(f"{srv.ws_url}/ws/teach/{sid}") as ws:
            n_end = 0
            deadline = time.monotonic() + 20
            while n_end < 2 and time.monotonic() < deadline:
                msg = json.loads(ws.recv(timeout=5))
                if msg["type"] == "state" and msg["step"] % 5 == 1:
                    key = "ArrowRight" if msg["step"] % 10 == 1 else "ArrowLeft"
                    frame = {"type": "key", "key": key, "action": "down",
                             "client_time": time.time(), "frame_id": msg["frame_id"]}  # fmt: skip
                    ws.send(json.dumps(frame))
                n_end += msg["type"] == "episode_end"
            assert n_end == 2
    finally:
        srv.stop()  # graceful: the writer flushes everything
    engine = open_engine(pg_url)
    with Session(engine) as db:
        assert db.get(TeachingSessionRow, sid) is not None
        n_episodes = db.scalar(select(func.count()).where(EpisodeRow.session_id == sid))
        n_feedback = db.scalar(select(func.count()).where(FeedbackEventRow.session_id == sid))
    assert n_episodes >= 2 and n_feedback >= 4
    buffer = io.BytesIO()
    manifest = export_session(engine, sid, buffer)
    assert read_table(buffer, "episodes.csv").decode().count("\n") == n_episodes + 1
    assert manifest["session_id"] == sid
    engine.dispose()


def test_parallel_participants_get_distinct_indices_on_postgres(pg_url):
    """10 concurrent additions: the unique index makes the losers retry with fresh indices."""
    import threading  # noqa: PLC0415

    from coachlab.storage import studies as st  # noqa: PLC0415

    engine = open_engine(pg_url)
    d = st.parse_definition({"name": "pg-race", "consent": "ok", "conditions": [
        {"name": "a", "episodes": 1}, {"name": "b", "episodes": 1}]})  # fmt: skip
    study = st.create_study(engine, d)
    barrier = threading.Barrier(10)
    errors: list[Exception] = []

    def add() -> None:
        barrier.wait()
        try:
            st.add_participants(engine, study.id, 1)
        except Exception as exc:  # noqa: BLE001 - collected and asserted below
            errors.append(exc)

    threads = [threading.Thread(target=add) for _ in range(10)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    indices = sorted(p.i_participant for p in st.list_participants(engine, study.id))
    assert indices == list(range(10))
    engine.dispose()


def test_a_cluster_whose_port_was_taken_starts_on_another(monkeypatch):
    """The first port the cluster is given is held by this test (as another worker would have
    taken it after it was found free): PostgreSQL says so, and the start moves on."""
    import socket

    from coachlab.bench import pgcluster
    from coachlab.server.ports import free_port

    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        taken = held.getsockname()[1]
        given = [taken]
        monkeypatch.setattr(pgcluster, "free_port", lambda: given.pop() if given else free_port())
        cluster = pgcluster.PgCluster(fsync=False)
        try:
            cluster.start()
            assert cluster.port != taken
            assert "Address already in use" in (cluster.root / "log").read_text()
            engine = open_engine(cluster.url)
            with engine.connect() as conn:
                assert conn.exec_driver_sql("SELECT 1").scalar() == 1
            engine.dispose()
        finally:
            cluster.remove()
