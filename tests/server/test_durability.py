"""Nothing is reported stored before it is, and nothing reported stored is lost to a kill -9.

The first test drives :class:`LiveSession` against a real writer held back on purpose; the
others run ``coachlab serve`` as a real process under load, kill it (and its writer) with
SIGKILL, and check every key the clients were told was stored against the database.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from websockets.sync.client import connect

from coachlab.server.manager import Connection, LiveSession
from coachlab.server.ports import bound_socket, start_process
from coachlab.storage.db import open_engine
from coachlab.storage.recorder import SessionRecorder
from coachlab.storage.writer import BatchWriter
from coachlab.teaching.events import KeyDown, KeyUp
from coachlab.teaching.session import SessionConfig


def test_stored_is_sent_only_after_the_writer_settles(tmp_path):
    engine = open_engine(str(tmp_path / "log.db"))
    writer = BatchWriter(engine, max_delay=3600.0)  # nothing is written until we flush
    live = LiveSession(
        "s" * 32,
        SessionConfig(task="cartpole", seed=1),
        recorder=SessionRecorder(writer, "s" * 32),
        view=None,
        pause_when_disconnected=False,
    )
    conn = Connection(ws=None)  # type: ignore[arg-type]
    live.connections.add(conn)
    live.handle(KeyDown("ArrowLeft", None, None, 1.0), origin=conn)
    live.handle(KeyUp("ArrowLeft", None, None, 1.1), origin=conn)
    acks = [json.loads(m) for m in conn.outbox]
    assert [a["type"] for a in acks] == ["feedback_ack", "feedback_ack"]
    conn.outbox.clear()
    live.confirm_stored(writer)
    assert not conn.outbox, "nothing may be reported stored before the writer wrote it"
    assert writer.flush(20)
    live.confirm_stored(writer)
    stored = [json.loads(m) for m in conn.outbox]
    assert stored == [{"type": "stored", "seq": acks[-1]["seq"], "failed": []}]
    assert live.hello().stored_seq == acks[-1]["seq"]
    writer.close()
    engine.dispose()


# ---------------------------------------------------------------------- a real server, killed


def _new_sessions(base: str, n: int) -> list[str]:
    """Start ``n`` cart-pole sessions on the server at ``base``; their ids."""
    return [
        httpx.post(f"{base}/api/sessions", json={"task": "cartpole"}).json()["session_id"]
        for _ in range(n)
    ]


@pytest.fixture
def server_socket() -> Iterator[socket.socket]:
    """The bound loopback socket the test's server processes serve on (``coachlab serve --fd``).

    This process holds it from start to end, restarts included: no other process can take the
    port between a server's start (or restart) and its bind.
    """
    with bound_socket() as sock:
        yield sock


def _healthy(base: str) -> bool:
    try:
        return httpx.get(f"{base}/api/health", timeout=1).status_code == 200
    except httpx.HTTPError:
        return False


def _serve(data: Path, sock: socket.socket) -> subprocess.Popen[bytes]:
    # More live sessions than the default capacity (max_sessions, measured with 3-D views watched):
    # the load test runs 30 sessions, without 3-D views.
    env = os.environ | {"COACHLAB_FREE_SESSIONS": "on", "COACHLAB_MAX_SESSIONS": "64"}
    cmd = [sys.executable, "-m", "coachlab.cli", "serve", "--fd", str(sock.fileno())]
    cmd += ["--data-dir", str(data), "--no-viser"]
    base = f"http://127.0.0.1:{sock.getsockname()[1]}"
    return start_process(
        cmd,
        env=env,
        pass_fds=[sock.fileno()],
        log=data / "serve.log",
        is_ready=lambda: _healthy(base),
        timeout_s=30,
        poll_s=0.1,
    )


class _Client(threading.Thread):
    """Presses keys on one session at about 20 messages/s; remembers acks and 'stored'."""

    def __init__(self, url: str, stop: threading.Event, *, drain: bool = False) -> None:
        super().__init__(daemon=True)
        self.url, self.stop, self.drain = url, stop, drain
        self.n_sent = 0
        self.acked: list[int] = []
        self.stored_seq = 0
        self.failed: set[int] = set()
        self.error: Exception | None = None

    def _receive(self, ws, left: float) -> bool:
        try:
            msg = json.loads(ws.recv(timeout=left))
        except TimeoutError:
            return False
        if msg["type"] == "feedback_ack":
            self.acked.append(msg["seq"])
        elif msg["type"] == "stored":
            self.stored_seq = msg["seq"]
            self.failed.update(msg["failed"])
        return True

    def run(self) -> None:
        keys = ("ArrowLeft", "ArrowRight")
        i = 0
        try:
            with connect(self.url, open_timeout=10) as ws:
                while not self.stop.is_set():
                    key, action = keys[(i // 2) % 2], "down" if i % 2 == 0 else "up"
                    ws.send(json.dumps({"type": "key", "key": key, "action": action}))
                    self.n_sent += 1
                    i += 1
                    deadline = time.monotonic() + 0.05
                    while (left := deadline - time.monotonic()) > 0:
                        if not self._receive(ws, left):
                            break
                # Wait until every key is acknowledged and stored (a clean end of the load).
                deadline = time.monotonic() + 15
                while (
                    self.drain
                    and time.monotonic() < deadline
                    and (
                        len(self.acked) < self.n_sent
                        or self.stored_seq < max(self.acked, default=0)
                    )
                ):
                    self._receive(ws, deadline - time.monotonic())
        except Exception as exc:  # noqa: BLE001 - the server was killed under it: that is the test
            self.error = exc


def _logged_seqs(db: Path, sid: str) -> set[int]:
    with sqlite3.connect(db) as con:
        rows = con.execute("SELECT seq FROM feedback_events WHERE session_id = ?", (sid,))
        return {r[0] for r in rows}


@pytest.mark.reliability
@pytest.mark.exclusive
@pytest.mark.timeout(180)
def test_load_30_sessions_every_key_sent_is_acked_and_stored(tmp_path, figures, server_socket):
    """Load: 30 live sessions through a real server process, each pressing about 20 keys/s
    for 5 s; at the end every key sent must be acknowledged, reported stored and in the log."""
    port = server_socket.getsockname()[1]
    proc = _serve(tmp_path, server_socket)
    base = f"http://127.0.0.1:{port}"
    try:
        sids = _new_sessions(base, 30)
        stop = threading.Event()
        clients = [
            _Client(f"ws://127.0.0.1:{port}/ws/teach/{sid}", stop, drain=True) for sid in sids
        ]
        for c in clients:
            c.start()
        time.sleep(5.0)
        stop.set()
        for c in clients:
            c.join(30)
        health = httpx.get(f"{base}/api/health").json()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
    assert health["status"] == "ok" and health["db_errors"] == 0
    db = tmp_path / "coachlab.db"
    n_sent = sum(c.n_sent for c in clients)
    n_acked = sum(len(c.acked) for c in clients)
    n_stored = sum(len({s for s in c.acked if s <= c.stored_seq} - c.failed) for c in clients)
    n_logged = sum(len(_logged_seqs(db, sid)) for sid in sids)
    figures(
        sessions=30,
        seconds=5.0,
        keys_sent=n_sent,
        keys_acked=n_acked,
        keys_reported_stored=n_stored,
        keys_in_database=n_logged,
        keys_lost=n_sent - n_logged,
    )
    assert [c.error for c in clients] == [None] * 30
    assert n_sent > 30 * 40, "the load really ran (about 20 keys/s per session)"
    assert n_sent == n_acked == n_stored == n_logged


@pytest.mark.reliability
@pytest.mark.exclusive
@pytest.mark.timeout(180)
@pytest.mark.parametrize("also_the_writer", [False, True], ids=["server", "server+writer"])
def test_kill_9_loses_no_key_that_was_reported_stored(
    tmp_path, also_the_writer, figures, server_socket
):
    """Crash: 10 sessions pressing keys, then SIGKILL of the server (and, in the second run,
    of its writer process too) mid-load. Every key reported stored must be in the database,
    the SQLite file must pass integrity_check, and the sessions must resume after a restart."""
    port = server_socket.getsockname()[1]
    proc = _serve(tmp_path, server_socket)
    base = f"http://127.0.0.1:{port}"
    try:
        sids = _new_sessions(base, 10)
        stop = threading.Event()
        clients = [_Client(f"ws://127.0.0.1:{port}/ws/teach/{sid}", stop) for sid in sids]
        for c in clients:
            c.start()
        time.sleep(3.0)
        writer_pids = [
            int(p)
            for p in subprocess.run(
                ["pgrep", "-P", str(proc.pid)], capture_output=True, text=True
            ).stdout.split()
        ]
        assert writer_pids, "the writer runs as a child process of the server"
        os.kill(proc.pid, signal.SIGKILL)
        if also_the_writer:
            for pid in writer_pids:
                os.kill(pid, signal.SIGKILL)
        proc.wait(10)
        stop.set()
        for c in clients:
            c.join(10)
        time.sleep(1.0)  # a surviving writer finishes what it had received
    finally:
        if proc.poll() is None:
            proc.kill()
    db = tmp_path / "coachlab.db"
    with sqlite3.connect(db) as con:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    n_stored = n_acked = n_lost = 0
    for sid, client in zip(sids, clients, strict=True):
        assert client.acked, "the load really ran"
        promised = {s for s in client.acked if s <= client.stored_seq} - client.failed
        n_lost += len(promised - _logged_seqs(db, sid))
        n_stored += len(promised)
        n_acked += len(client.acked)
    figures(
        sessions=10,
        killed="server + writer" if also_the_writer else "server",
        keys_acked=n_acked,
        keys_reported_stored=n_stored,
        keys_reported_stored_lost=n_lost,
        integrity_check="ok",
    )
    assert n_lost == 0, f"{n_lost} keys reported stored were lost"
    assert n_stored > 100
    # The sessions come back after a restart, from their logs.
    proc = _serve(tmp_path, server_socket)
    try:
        with connect(f"ws://127.0.0.1:{port}/ws/teach/{sids[0]}", open_timeout=20) as ws:
            hello = json.loads(ws.recv(timeout=20))
            assert hello["type"] == "hello" and hello["stored_seq"] >= clients[0].stored_seq
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(30)


def _storm(url: str, n_rounds: int, out: dict[str, object]) -> None:
    """Connect, press, drop the TCP connection without a close frame; again and again."""
    acked: list[int] = []
    n_sent = 0
    r = -1
    try:
        for r in range(n_rounds):
            ws = connect(url, open_timeout=10)
            json.loads(ws.recv(timeout=10))  # hello
            for i in range(6):
                key = "ArrowLeft" if (r + i // 2) % 2 else "ArrowRight"
                action = "down" if i % 2 == 0 else "up"
                ws.send(json.dumps({"type": "key", "key": key, "action": action}))
                n_sent += 1
            deadline = time.monotonic() + 10
            n_round = 0
            while n_round < 6 and time.monotonic() < deadline:
                msg = json.loads(ws.recv(timeout=deadline - time.monotonic()))
                if msg["type"] == "feedback_ack":
                    acked.append(msg["seq"])
                    n_round += 1
            if n_round < 6:  # say so now, not as the server's shutdown under a late round
                raise AssertionError(f"round {r}: {n_round} of 6 keys acked within 10 s")
            ws.socket.close()  # abrupt: no close handshake
        with connect(url, open_timeout=10) as ws:
            deadline = time.monotonic() + 15
            stored = json.loads(ws.recv(timeout=10))["stored_seq"]
            while stored < max(acked) and time.monotonic() < deadline:
                msg = json.loads(ws.recv(timeout=deadline - time.monotonic()))
                if msg["type"] == "stored":
                    stored = msg["seq"]
        out.update(n_sent=n_sent, acked=acked, stored=stored)
    except Exception as exc:  # noqa: BLE001 - reported by the test
        out["error"] = f"round {r} of {n_rounds}: {exc!r}, caused by {exc.__cause__!r}"


@pytest.mark.reliability
@pytest.mark.exclusive
@pytest.mark.timeout(180)
def test_reconnect_storm_loses_and_duplicates_nothing(tmp_path, figures, server_socket):
    """Reconnect storm: 10 sessions, each reconnecting 15 times and dropping the TCP
    connection without a close handshake right after 6 key messages; every key must be acked
    once, stored and logged exactly once."""
    port = server_socket.getsockname()[1]
    proc = _serve(tmp_path, server_socket)
    base = f"http://127.0.0.1:{port}"
    try:
        sids = _new_sessions(base, 10)
        results: list[dict[str, object]] = [{} for _ in sids]
        threads = [
            threading.Thread(target=_storm, args=(f"ws://127.0.0.1:{port}/ws/teach/{sid}", 15, out))
            for sid, out in zip(sids, results, strict=True)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
    db = tmp_path / "coachlab.db"
    figures(
        sessions=10,
        reconnects=10 * 15,
        keys_sent=sum(int(out.get("n_sent", 0)) for out in results),  # type: ignore[call-overload]
        keys_logged=sum(len(_logged_seqs(db, sid)) for sid in sids),
    )
    for sid, out in zip(sids, results, strict=True):
        assert "error" not in out, out.get("error")
        acked = out["acked"]
        assert isinstance(acked, list) and out["n_sent"] == len(acked) == 15 * 6
        assert len(set(acked)) == len(acked), "every input has its own seq"
        assert out["stored"] >= max(acked)
        with sqlite3.connect(db) as con:
            seqs = [
                r[0]
                for r in con.execute("SELECT seq FROM feedback_events WHERE session_id = ?", (sid,))
            ]
        assert sorted(seqs) == sorted(acked), "no key lost, none logged twice"
