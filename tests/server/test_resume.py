"""A session survives a server restart: it is rebuilt from its log and goes on where it ended."""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.db import open_engine
from coachlab.storage.models import FeedbackEventRow
from coachlab.storage.recorder import load_session
from coachlab.teaching.session import rebuild


def _teach(srv: ServerThread, sid: str, n_episodes: int) -> list[dict]:
    """Connect, press keys now and then, return the episode_end messages of n episodes."""
    ended: list[dict] = []
    with connect(f"{srv.ws_url}/ws/teach/{sid}") as ws:
        deadline = time.monotonic() + 30
        while len(ended) < n_episodes and time.monotonic() < deadline:
            msg = json.loads(ws.recv(timeout=5))
            if msg["type"] == "state" and msg["step"] % 7 == 3:
                key = "ArrowRight" if msg["state"][2] > 0 else "ArrowLeft"
                frame = {"type": "key", "key": key, "action": "down",
                         "client_time": time.time(), "frame_id": msg["frame_id"]}  # fmt: skip
                ws.send(json.dumps(frame))
            if msg["type"] == "episode_end":
                ended.append(msg)
    assert len(ended) == n_episodes
    return ended


def test_session_resumes_after_restart_from_its_log(tmp_path):
    settings = Settings(port=0, data_dir=tmp_path, viser=False)
    srv = ServerThread(settings).start()
    try:
        r = httpx.post(f"{srv.url}/api/sessions", json={"task": "cartpole", "seed": 7,
                                                        "max_steps": 60})  # fmt: skip
        sid = r.json()["session_id"]
        before = _teach(srv, sid, 3)
    finally:
        srv.stop()

    engine = open_engine(settings.resolved_database_url())
    logged = load_session(engine, sid)
    assert logged is not None and logged.status == "closed" and len(logged.episodes) == 3
    with Session(engine) as db:
        n_feedback_before = db.scalar(
            select(func.count()).where(FeedbackEventRow.session_id == sid)
        )
        max_seq_before = db.scalar(select(func.max(FeedbackEventRow.seq)))
    assert n_feedback_before > 0
    # The rebuilt learner is the logged checkpoint, bit for bit.
    session, rerun = rebuild(logged.config, logged.inputs, len(logged.episodes))
    assert rerun.costs == tuple(c for _, c, _ in logged.episodes)
    np.testing.assert_array_equal(rerun.thetas[-1], np.asarray(logged.episodes[-1][2]))
    assert session.i_episode == 3

    srv2 = ServerThread(settings).start()
    try:
        assert httpx.get(f"{srv2.url}/api/sessions/{sid}").json()["is_live"] is False
        after = _teach(srv2, sid, 2)
        state = httpx.get(f"{srv2.url}/api/sessions/{sid}").json()
        assert state["is_live"] is True
        assert state["costs"][:3] == [m["cost"] for m in before]
    finally:
        srv2.stop()
    assert [m["episode"] for m in before + after] == list(range(5))
    logged = load_session(engine, sid)
    assert len(logged.episodes) == 5 and logged.status == "closed"
    with Session(engine) as db:
        seqs = db.scalars(select(FeedbackEventRow.seq).where(FeedbackEventRow.session_id == sid))
        seqs = list(seqs)
    assert len(seqs) == len(set(seqs)) > n_feedback_before  # new inputs, no duplicates
    assert max(seqs) > max_seq_before
    # And the whole resumed log still replays to its logged costs.
    _, rerun = rebuild(logged.config, logged.inputs, len(logged.episodes))
    assert rerun.costs == tuple(c for _, c, _ in logged.episodes)
    engine.dispose()


def test_finished_and_unknown_sessions_are_not_resumed(tmp_path):
    settings = Settings(port=0, data_dir=tmp_path, viser=False)
    with ServerThread(settings) as srv:
        r = httpx.post(f"{srv.url}/api/sessions", json={"seed": 1, "max_steps": 20,
                                                        "max_episodes": 1})  # fmt: skip
        sid = r.json()["session_id"]
        _teach(srv, sid, 1)
    with ServerThread(settings) as srv:
        for target in (sid, "0" * 32):
            with connect(f"{srv.ws_url}/ws/teach/{target}") as ws:
                with pytest.raises(ConnectionClosed) as info:
                    ws.recv(timeout=5)
                assert info.value.rcvd.code == 4404
