"""The teach websocket over a real uvicorn server (in a thread) and a real SQLite file."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from coachlab import __version__
from coachlab.server.protocol import (
    PROTOCOL_VERSION,
    StateMsg,
    render_markdown,
    server_adapter,
)
from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.db import open_engine
from coachlab.storage.models import (
    ControlEventRow,
    EpisodeRow,
    FeedbackEventRow,
    StepSampleRow,
    TeachingSessionRow,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    settings = Settings(
        port=0,
        data_dir=data,
        viser=False,
        max_messages_per_second=200,
        flood_factor=3,
        # The module's tests share this server and leave their sessions live: more than the
        # free slots the default capacity (measured with 3-D views) leaves.
        max_sessions=64,
    )
    srv = ServerThread(settings).start()
    yield srv
    srv.stop()


def new_session(server, **body) -> str:
    r = httpx.post(server.url + "/api/sessions", json={"task": "cartpole", **body})
    assert r.status_code == 201, r.text
    data = r.json()
    assert data["ws_path"] == f"/ws/teach/{data['session_id']}"
    assert data["teach_url"].endswith(f"/teach/{data['session_id']}")
    return data["session_id"]


def recv_until(ws, kind: str, timeout: float = 15.0, pred=lambda m: True) -> dict:
    # The default bounds a wait on a loaded machine (the suite runs on parallel workers); the
    # tests that mean a deadline pass their own.
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = json.loads(ws.recv(timeout=deadline - time.monotonic()))
        server_adapter.validate_python(msg)  # every server frame is a valid protocol message
        if msg["type"] == kind and pred(msg):
            return msg
    raise AssertionError(f"no {kind} within {timeout} s")


def test_hello_then_states_at_the_tick_rate(server):
    sid = new_session(server, seed=1)
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        hello = json.loads(ws.recv(timeout=5))
        assert hello["type"] == "hello" and hello["protocol"] == PROTOCOL_VERSION
        assert hello["task"] == "cartpole" and hello["dt"] == 0.02
        assert [k["key"] for k in hello["keymap"]] == ["ArrowLeft", "ArrowRight"]
        assert hello["view_path"] is None  # viser disabled: the page draws the 2-D canvas
        first = recv_until(ws, "state")
        StateMsg.model_validate(first)
        assert set(first["poses"]) == {"/track", "/cart", "/pole"}
        t0 = time.monotonic()
        frames = [recv_until(ws, "state") for _ in range(25)]
        elapsed = time.monotonic() - t0
        assert frames[-1]["frame_id"] > frames[0]["frame_id"]
        assert 0.3 < elapsed < 1.5, f"25 frames at 50 Hz took {elapsed:.2f} s"


def test_keys_reach_the_policy_and_are_acknowledged(server):
    sid = new_session(server, seed=2)
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        recv_until(ws, "state", pred=lambda m: m["frame_id"] >= 35)
        ws.send(
            json.dumps(
                {
                    "type": "key",
                    "key": "ArrowRight",
                    "action": "down",
                    "client_time": 123.0,
                    "frame_id": 35,
                }
            )
        )
        ack = recv_until(ws, "feedback_ack")
        assert ack["applied"] and ack["h"] == [1.0] and ack["seen_frame_id"] == 35
        applied = recv_until(ws, "state", pred=lambda m: m["h"] == [1.0])
        assert applied["frame_id"] == ack["frame_id"] + 1, "the correction acts in the next tick"
        assert applied["n_corrections"] >= 1
        assert "ArrowRight" in applied["held"]
        ws.send(json.dumps({"type": "key", "key": "ArrowRight", "action": "up"}))
        assert recv_until(ws, "feedback_ack")["action"] == "up"
        ws.send(json.dumps({"type": "ping", "client_time": 5.0}))
        assert recv_until(ws, "pong")["client_time"] == 5.0


def test_a_key_is_reported_stored_only_once_it_is_in_the_database(server):
    sid = new_session(server, seed=12)
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        hello = json.loads(ws.recv(timeout=5))
        recv_until(ws, "state")
        acks = []
        for key in ("ArrowLeft", "ArrowRight", "ArrowLeft"):
            for action in ("down", "up"):
                ws.send(json.dumps({"type": "key", "key": key, "action": action}))
                acks.append(recv_until(ws, "feedback_ack"))
        first = acks[0]["seq"]
        assert first > hello["stored_seq"]  # (the server's own pause/resume controls came first)
        assert [a["seq"] for a in acks] == list(range(first, first + 6))
        stored = recv_until(ws, "stored", pred=lambda m: m["seq"] >= first + 5)
        assert stored["failed"] == []
        # What "stored" promised is in the database now, before any flush or shutdown.
        engine = open_engine(str(server.settings.data_dir / "coachlab.db"))
        with Session(engine) as db:
            seqs = db.scalars(
                select(FeedbackEventRow.seq).where(FeedbackEventRow.session_id == sid)
            ).all()
        engine.dispose()
        assert sorted(seqs) == list(range(first, first + 6))
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:  # a reconnect learns what is stored
        assert json.loads(ws.recv(timeout=5))["stored_seq"] >= first + 5


@pytest.mark.parametrize(
    "field,value",
    [("frame_id", 2**70), ("frame_id", -1), ("frame_id", 1.5), ("client_time", 1e300)],
)
def test_numbers_a_database_cannot_hold_are_refused_at_the_edge(server, field, value):
    """Defect: frame_id 2**70 was acked, then made SQLite raise OverflowError in the writer."""
    sid = new_session(server, seed=13)
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        recv_until(ws, "state")
        ws.send(json.dumps({"type": "key", "key": "ArrowLeft", "action": "down", field: value}))
        err = recv_until(ws, "error")
        assert err["code"] == "invalid" and field in err["message"]
    for frame in ('{"type":"ping","client_time":NaN}', '{"type":"ping","client_time":Infinity}'):
        with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
            recv_until(ws, "state")
            ws.send(frame)
            assert recv_until(ws, "error")["code"] == "invalid"


@pytest.mark.parametrize("seed", [2**64, 2**31, -1, True, 1.5, "7"])
def test_session_seeds_outside_the_logs_range_are_refused(server, seed):
    r = httpx.post(f"{server.url}/api/sessions", json={"task": "cartpole", "seed": seed})
    assert r.status_code == 422 and "seed" in r.text


def test_health_reports_the_log(server):
    health = httpx.get(f"{server.url}/api/health").json()
    assert health["status"] == "ok" and health["problems"] == []
    assert health["db_writer_alive"] and health["db_retrying"] is None


def test_malformed_frames_get_errors_and_the_session_carries_on(server):
    sid = new_session(server, seed=3)
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        recv_until(ws, "state")
        bad = {
            "not json {": "bad_json",
            "[1, 2]": "unknown_type",
            json.dumps({"type": "teleport"}): "unknown_type",
            json.dumps({"type": "key", "key": "ArrowLeft"}): "invalid",
            json.dumps({"type": "key", "key": "ArrowLeft", "action": "sideways"}): "invalid",
            json.dumps({"type": "control", "action": "speed", "value": 99}): "bad_value",
            json.dumps({"type": "key", "key": "KeyZ", "action": "down"}): "unknown_key",
        }
        for frame, code in bad.items():
            ws.send(frame)
            err = recv_until(ws, "error")
            assert err["code"] == code, (frame, err)
        ws.send(b"\x00\x01")
        assert recv_until(ws, "error")["code"] == "binary"
        before = recv_until(ws, "state")["frame_id"]
        after = recv_until(ws, "state", pred=lambda m: m["frame_id"] > before + 5)
        assert not after["paused"]


def test_oversized_frame_closes_with_1009_and_the_session_survives(server):
    sid = new_session(server, seed=4)
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        recv_until(ws, "state")
        ws.send(json.dumps({"type": "ping", "client_time": 1.0, "pad": "x" * 10_000}))
        with pytest.raises(ConnectionClosed) as info:
            while True:
                ws.recv(timeout=5)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1009
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        assert json.loads(ws.recv(timeout=5))["type"] == "hello"
        recv_until(ws, "state")


def test_flood_closes_with_1008(server):
    sid = new_session(server, seed=5)
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        recv_until(ws, "state")
        ping = json.dumps({"type": "ping", "client_time": 1.0})
        with pytest.raises(ConnectionClosed) as info:
            for _ in range(5000):
                ws.send(ping)
            while True:
                ws.recv(timeout=5)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1008
    r = httpx.get(f"{server.url}/api/sessions/{sid}")
    assert r.status_code == 200 and r.json()["is_live"]


def test_unknown_session_closes_with_4404(server):
    with connect(f"{server.ws_url}/ws/teach/doesnotexist") as ws:
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=5)
        assert info.value.rcvd.code == 4404
    assert httpx.get(f"{server.url}/api/sessions/doesnotexist").status_code == 404


def test_reconnect_continues_the_session_and_pauses_while_away(server):
    sid = new_session(server, seed=6, max_steps=40)
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        recv_until(ws, "episode_end", timeout=5)
        last = recv_until(ws, "state")
    time.sleep(0.3)
    status = httpx.get(f"{server.url}/api/sessions/{sid}").json()
    assert status["is_paused"] and status["n_connections"] == 0
    assert len(status["costs"]) >= 1
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        hello = json.loads(ws.recv(timeout=5))
        assert hello["costs"] == status["costs"]
        state = recv_until(ws, "state")
        assert state["frame_id"] >= last["frame_id"]
        later = recv_until(ws, "state", pred=lambda m: m["frame_id"] > state["frame_id"] + 3)
        assert not later["paused"]


def test_controls_pause_speed_and_end_episode(server):
    sid = new_session(server, seed=7)
    with connect(f"{server.ws_url}/ws/teach/{sid}") as ws:
        recv_until(ws, "state")
        ws.send(json.dumps({"type": "control", "action": "pause"}))
        paused = recv_until(ws, "state", pred=lambda m: m["paused"])
        time.sleep(0.2)
        ws.send(json.dumps({"type": "control", "action": "speed", "value": 4}))
        fast = recv_until(ws, "state", pred=lambda m: m["speed"] == 4)
        assert fast["frame_id"] == paused["frame_id"], "no steps while paused"
        ws.send(json.dumps({"type": "control", "action": "resume"}))
        a = recv_until(ws, "state", pred=lambda m: not m["paused"])
        b = recv_until(ws, "state", pred=lambda m: m["frame_id"] > a["frame_id"])
        assert (b["frame_id"] - a["frame_id"]) % 4 == 0
        ws.send(json.dumps({"type": "control", "action": "end_episode"}))
        end = recv_until(ws, "episode_end")
        assert end["reason"] == "ended"


def test_episode_logging_to_sqlite_and_replay_cli(tmp_path):
    db = tmp_path / "log.db"
    settings = Settings(port=0, database_url=f"sqlite:///{db}", viser=False, sample_every=5)
    with ServerThread(settings) as srv:
        sid = new_session(srv, seed=42, max_steps=60, agent="simultaneous")
        with connect(f"{srv.ws_url}/ws/teach/{sid}") as ws:
            recv_until(ws, "state", pred=lambda m: m["frame_id"] >= 35)
            for key in ("ArrowRight", "ArrowLeft", "ArrowRight"):
                ws.send(
                    json.dumps(
                        {
                            "type": "key",
                            "key": key,
                            "action": "down",
                            "client_time": 1.0,
                            "frame_id": 1,
                        }
                    )
                )
                ws.send(json.dumps({"type": "key", "key": key, "action": "up"}))
                time.sleep(0.05)
            ws.send(json.dumps({"type": "control", "action": "speed", "value": 4}))
            for _ in range(3):
                recv_until(ws, "episode_end", timeout=5)
    # The server has shut down gracefully: everything must be on disk.
    engine = open_engine(str(db))
    with Session(engine) as s:
        row = s.get(TeachingSessionRow, sid)
        assert row is not None and row.seed == 42 and row.status == "closed"
        episodes = s.scalars(select(EpisodeRow).where(EpisodeRow.session_id == sid)).all()
        assert len(episodes) >= 3 and row.n_episodes == len(episodes)
        assert len(episodes[0].theta) == 256
        feedback = s.scalars(select(FeedbackEventRow).where(FeedbackEventRow.session_id == sid))
        feedback = feedback.all()
        assert len(feedback) == 6
        down = [f for f in feedback if f.kind == "down"]
        assert all(f.server_time and f.client_time == 1.0 and f.seen_frame_id == 1 for f in down)
        assert all(f.frame_id >= 35 for f in down)
        n_controls = s.scalar(select(func.count()).select_from(ControlEventRow))
        assert n_controls >= 2  # the auto pause/resume and the speed change
        n_samples = s.scalar(select(func.count()).select_from(StepSampleRow))
        # One sample every 5 steps (sample_every) of every logged episode's steps.
        assert n_samples >= sum(ep.n_steps for ep in episodes) // 5 - len(episodes)
    engine.dispose()

    def replay_cli() -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "coachlab.cli", "replay", sid, "--db", str(db)],
            capture_output=True,
            text=True,
            timeout=120,
        )

    out = replay_cli()
    assert out.returncode == 0, out.stdout + out.stderr
    assert "reproduced" in out.stdout
    assert f"recorded with coachlab {__version__}" in out.stdout

    # A session another version recorded, whose costs this one does not give: said so, exit 1.
    with Session(engine) as s, s.begin():
        s.get(TeachingSessionRow, sid).code_version = "0.0.9"  # type: ignore[union-attr]
        first = s.scalars(select(EpisodeRow).where(EpisodeRow.session_id == sid)).first()
        first.cost += 1.0  # type: ignore[union-attr]
    engine.dispose()
    out = replay_cli()
    assert out.returncode == 1, out.stdout + out.stderr
    assert "1 episodes differ" in out.stdout
    assert f"recorded with coachlab 0.0.9 and replayed with {__version__}" in out.stdout
    assert "replay it with coachlab 0.0.9" in out.stdout


def test_free_sessions_setting(tmp_path):
    settings = Settings(
        port=0, data_dir=tmp_path, viser=False, free_sessions="token", admin_token="s3cret"
    )
    with ServerThread(settings) as srv:
        assert httpx.post(srv.url + "/api/sessions", json={}).status_code == 401
        r = httpx.post(srv.url + "/api/sessions", json={}, headers={"x-admin-token": "s3cret"})
        assert r.status_code == 201
        assert httpx.get(srv.url + "/").status_code == 200
        assert "teach.js" in httpx.get(srv.url + f"/teach/{r.json()['session_id']}").text


def test_protocol_doc_is_current():
    doc = (REPO / "docs" / "protocol.md").read_text()
    assert doc == render_markdown(), "run: python -m coachlab.server.protocol > docs/protocol.md"


def test_every_message_round_trips():
    from coachlab.server import protocol as p

    samples = [
        p.KeyMsg(key="ArrowLeft", action="down", client_time=1.5, frame_id=3),
        p.ControlMsg(action="speed", value=2.0),
        p.PingMsg(client_time=1.0),
    ]
    for m in samples:
        assert p.client_adapter.validate_json(m.model_dump_json()) == m
    err = p.ErrorMsg(code="bad_json", message="x")
    ack = p.FeedbackAckMsg(
        seq=4,
        key="k",
        action="up",
        frame_id=1,
        seen_frame_id=None,
        h=[0.0],
        applied=True,
        reason=None,
    )
    stored = p.StoredMsg(seq=4, failed=[2])
    for m in (err, ack, stored, p.PongMsg(client_time=1.0, server_time=2.0)):
        assert p.server_adapter.validate_json(m.model_dump_json()) == m


def test_session_credit_window_is_configurable_and_validated(server):
    r = httpx.post(
        f"{server.url}/api/sessions",
        json={"task": "cartpole", "credit_low": 0.1, "credit_high": 0.3},
    )
    assert r.status_code == 201
    config = httpx.get(f"{server.url}/api/sessions/{r.json()['session_id']}").json()["config"]
    assert (config["credit_low"], config["credit_high"]) == (0.1, 0.3)
    r = httpx.post(f"{server.url}/api/sessions", json={"credit_low": 0.5, "credit_high": 0.2})
    assert r.status_code == 422 and "credit_low" in r.text
    r = httpx.post(f"{server.url}/api/sessions", json={"immediate_credit": True})
    assert r.status_code == 201


def test_the_human_model_step_and_key_reading_are_chosen_per_session(server):
    """A free session may take the paper's Alg. 3 step and read keys on arrival (the live
    defaults are the normalised step and the seen frame's state, issue 14)."""
    sessions = f"{server.url}/api/sessions"
    legacy = (
        "normalised_model", "keys_at_seen_state", "credit_wall_clock", "credit_at_shown_frame",
    )  # fmt: skip
    r = httpx.post(sessions, json=dict.fromkeys(legacy, False))
    assert r.status_code == 201, r.text
    config = httpx.get(f"{sessions}/{r.json()['session_id']}").json()["config"]
    assert [config[name] for name in legacy] == [False] * 4
    default = httpx.get(f"{sessions}/{httpx.post(sessions, json={}).json()['session_id']}")
    assert [default.json()["config"][name] for name in legacy] == [True] * 4
    assert httpx.post(sessions, json={"normalised_model": "no"}).status_code == 422
    # Step adaptation: the task's default (pendulum only) unless the body says otherwise.
    for body, on in (
        ({"task": "pendulum"}, True),
        ({"task": "cartpole"}, False),
        ({"task": "pendulum", "step_adaptation": False}, False),
        ({"task": "cartpole", "step_adaptation": True}, True),
    ):
        r = httpx.post(sessions, json=body)
        assert r.status_code == 201, r.text
        config = httpx.get(f"{sessions}/{r.json()['session_id']}").json()["config"]
        assert config["step_adaptation"] is on, body
    assert httpx.post(sessions, json={"step_adaptation": 1}).status_code == 422
