"""Hypothesis fuzzing of teach-websocket frames against a real server on loopback.

Every frame must get a proper answer: the connection lives on (a ping after it gets its pong),
or it is closed with a close frame and a policy code (1008 flood, 1009 too big), never dropped
(1006) and never a server error; the server stays healthy and the session keeps its log.
"""

from __future__ import annotations

import json

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings

#: Close codes a frame may legitimately end the connection with.
POLICY_CODES = {1008, 1009}

json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**80), max_value=2**80),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=40),
)
json_value = st.recursive(
    json_leaf,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=20,
)
message = st.fixed_dictionaries(
    {"type": st.sampled_from(["key", "control", "ping", "hello", "", "KEY"])},
    optional={
        "key": st.one_of(st.sampled_from(["ArrowLeft", "ArrowRight", "a"]), json_value),
        "action": st.one_of(
            st.sampled_from(["down", "up", "pause", "resume", "speed", "mode"]), json_value
        ),
        "value": json_value,
        "frame_id": json_value,
        "client_time": json_value,
    },
)


def _dumps(value) -> str:
    return json.dumps(value)  # NaN/Infinity pass as the non-standard tokens on purpose


frames = st.one_of(
    message.map(_dumps),
    json_value.map(_dumps),
    st.text(max_size=200),
    st.integers(min_value=1, max_value=6000).map(lambda n: "[" * n),
    st.integers(min_value=1, max_value=3000).map(lambda n: '{"a":' * n),
    st.binary(max_size=300),
    st.integers(min_value=4000, max_value=9000).map(lambda n: "x" * n),
)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Settings(
        port=0,
        data_dir=tmp_path_factory.mktemp("data"),
        viser=False,
        max_messages_per_second=10_000,
    )
    srv = ServerThread(s).start()
    yield srv
    srv.stop()


class Client:
    """One viewer that reconnects after a legitimate close."""

    def __init__(self, srv, session_id: str) -> None:
        self.url = f"{srv.ws_url}/ws/teach/{session_id}"
        self.ws: ClientConnection | None = None
        self.n_closed = 0
        self.n_ping = 0
        self.n_sent = 0

    def socket(self) -> ClientConnection:
        if self.ws is None:
            self.ws = connect(self.url, open_timeout=10, max_size=2**22)
        return self.ws

    def check_alive(self) -> None:
        ws = self.socket()
        self.n_ping += 1
        ws.send(json.dumps({"type": "ping", "client_time": float(self.n_ping)}))
        while True:
            msg = json.loads(ws.recv(10))
            if msg["type"] == "pong" and msg["client_time"] == float(self.n_ping):
                return


@pytest.mark.slow
@pytest.mark.reliability
def test_fuzzed_frames_never_break_the_connection_or_the_server(server, figures):
    """Hypothesis frames (random JSON messages, huge numbers, NaN, 6000-deep nesting, binary,
    oversized text) on one teach websocket: each answered, or closed with 1008/1009 and a close
    frame; never dropped; the server healthy and the session live afterwards."""
    r = httpx.post(server.url + "/api/sessions", json={"max_steps": 50}, timeout=30)
    session_id = r.json()["session_id"]
    client = Client(server, session_id)
    client.check_alive()

    @settings(
        max_examples=150,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    )
    @given(frame=frames)
    def one(frame) -> None:
        ws = client.socket()
        try:
            ws.send(frame)
            client.n_sent += 1
            client.check_alive()
        except ConnectionClosed as exc:
            client.ws = None
            client.n_closed += 1
            assert exc.rcvd is not None, f"closed without a close frame after {frame[:80]!r}"
            assert exc.rcvd.code in POLICY_CODES, (exc.rcvd.code, frame[:80])
            client.check_alive()  # a fresh connection to the same session works

    one()
    health = httpx.get(server.url + "/api/health").json()
    assert health["db_errors"] == 0 and health["db_writer_alive"]
    assert httpx.get(f"{server.url}/api/sessions/{session_id}").json()["status"] == "live"
    figures(
        frames_sent=client.n_sent,
        closed_by_policy=client.n_closed,
        closed_without_frame=0,
        db_errors=health["db_errors"],
    )
