"""Session logging through the writer process: no loss on disconnect, shutdown, writer death."""

from __future__ import annotations

import json
import os
import signal
import socket
import time

import httpx
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from websockets.sync.client import connect

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.db import open_engine
from coachlab.storage.models import ControlEventRow, FeedbackEventRow, TeachingSessionRow


def new_session(srv: ServerThread, **body) -> str:
    r = httpx.post(srv.url + "/api/sessions", json={"task": "cartpole", **body})
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def key_frames(n: int) -> list[str]:
    frames = []
    for i in range(n):
        key = "ArrowLeft" if i % 2 else "ArrowRight"
        frames.append(json.dumps({"type": "key", "key": key, "action": "down", "client_time": i}))
        frames.append(json.dumps({"type": "key", "key": key, "action": "up", "client_time": i}))
    return frames


def n_rows(engine, table, sid: str) -> int:
    with Session(engine) as db:
        return db.scalar(select(func.count()).select_from(table).where(table.session_id == sid))


def test_keys_sent_just_before_an_abrupt_disconnect_are_all_logged(tmp_path):
    db = tmp_path / "log.db"
    settings = Settings(port=0, database_url=f"sqlite:///{db}", viser=False)
    with ServerThread(settings) as srv:
        sid = new_session(srv, seed=3)
        ws = connect(f"{srv.ws_url}/ws/teach/{sid}")
        ws.recv(timeout=5)  # hello
        for frame in key_frames(20):
            ws.send(frame)
        # The tab dies: the connection ends without a closing handshake. (A FIN, not a close()
        # with unread data, whose RST would make the kernel drop bytes already received.)
        ws.socket.shutdown(socket.SHUT_WR)
        live = srv.app.state.manager.get(sid)
        deadline = time.monotonic() + 5
        while live.connections and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not live.connections and live.session.is_paused  # paused while nobody watches
        assert live.n_feedback == 40
        ws.socket.close()
    engine = open_engine(str(db))
    assert n_rows(engine, FeedbackEventRow, sid) == 40
    assert n_rows(engine, ControlEventRow, sid) >= 2  # auto resume on connect, pause on leave
    engine.dispose()


def test_graceful_shutdown_flushes_every_row_of_every_session(tmp_path):
    db = tmp_path / "log.db"
    settings = Settings(port=0, database_url=f"sqlite:///{db}", viser=False)
    with ServerThread(settings) as srv:
        sids = [new_session(srv, seed=i) for i in range(3)]
        for sid in sids:
            with connect(f"{srv.ws_url}/ws/teach/{sid}") as ws:
                ws.recv(timeout=5)
                for frame in key_frames(5):
                    ws.send(frame)
                ws.recv(timeout=5)
        writer = srv.app.state.writer
        assert writer.pid is not None and writer.pid != os.getpid()
    # The lifespan closed the writer: nothing may remain queued.
    assert writer.backlog == 0 and writer.n_errors == 0
    engine = open_engine(str(db))
    for sid in sids:
        assert n_rows(engine, FeedbackEventRow, sid) == 10
        with Session(engine) as s:
            row = s.get(TeachingSessionRow, sid)
            assert row is not None and row.status == "closed" and row.ended_at is not None
    engine.dispose()


def test_a_killed_writer_process_is_reported_and_logging_carries_on(tmp_path):
    db = tmp_path / "log.db"
    settings = Settings(port=0, database_url=f"sqlite:///{db}", viser=False)
    with ServerThread(settings) as srv:
        sid = new_session(srv, seed=5)
        writer = srv.app.state.writer
        assert writer.flush(20)
        os.kill(writer.pid, signal.SIGKILL)
        with connect(f"{srv.ws_url}/ws/teach/{sid}") as ws:
            ws.recv(timeout=5)
            for frame in key_frames(4):
                ws.send(frame)
            ws.recv(timeout=5)
        assert writer.flush(30)
        health = httpx.get(srv.url + "/api/health").json()
        assert health["db_writer_deaths"] == 1 and health["db_writer_alive"] is True
    engine = open_engine(str(db))
    assert n_rows(engine, FeedbackEventRow, sid) == 8
    engine.dispose()
