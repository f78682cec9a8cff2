"""One viser server for every session: each relayed browser sees its own session's scene only.

Real websocket clients through the app's relay (``/view/{session}``), reading viser's own wire
format (a 16-byte header, zstd-compressed msgpack; ``viser/infra/_infra.py``'s producer): the
scene messages a client receives name the bodies of its session's task and never another's,
and their poses follow its own session (a paused session's view stops moving while another
runs); closing a session closes its browsers' view sockets; a view failure leaves the app and
the other sessions running.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import msgspec
import pytest
import viser
import zstandard
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.server.view import CLOSE_NO_VIEW, camera_message

VISER = [f"viser-v{viser.__version__}"]
#: The scene node names of each task's bodies (sims/cartpole.py, sims/pendulum.py Scene bodies,
#: as server/view.py names them: "/bodies" + the body's name with "/" -> "_").
CARTPOLE = {"/bodies_track", "/bodies_cart", "/bodies_pole"}
PENDULUM = {"/bodies_motor", "/bodies_rod", "/bodies_weight"}
POSE_TYPES = {"SetPositionMessage", "SetOrientationMessage"}


def _poses(messages: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The pose updates of session bodies."""
    return [m for m in messages if m["type"] in POSE_TYPES and m["name"].startswith("/bodies")]


def _messages(frame: bytes) -> list[dict[str, Any]]:
    """The viser messages of one websocket frame (header: decompressed, compressed sizes)."""
    size = int.from_bytes(frame[:8], "little")
    n_packed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + n_packed], max_output_size=size)
    return list(msgspec.msgpack.decode(inner)["messages"])


def _read(ws: ClientConnection, seconds: float) -> list[dict[str, Any]]:
    """Every viser message received in ``seconds``."""
    out: list[dict[str, Any]] = []
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        try:
            frame = ws.recv(timeout=left)
        except TimeoutError:
            break
        assert isinstance(frame, bytes)
        out += _messages(frame)
    return out


def _bodies(messages: list[dict[str, Any]]) -> set[str]:
    """The session bodies named (viser's own nodes and the shared grid are everyone's)."""
    names = {m.get("name") for m in messages}
    return {n for n in names if isinstance(n, str) and n.startswith("/bodies")}


def _session(srv: ServerThread, task: str) -> str:
    r = httpx.post(srv.url + "/api/sessions", json={"task": task, "seed": 3}, timeout=30)
    assert r.status_code == 201, r.text
    return str(r.json()["session_id"])


def _view(srv: ServerThread, sid: str) -> ClientConnection:
    # max_queue=None: a test client that stops reading would otherwise stop reading the socket
    # too (websockets backpressure) and wait its 10 s close timeout for the close frame.
    ws = connect(f"{srv.ws_url}/view/{sid}", subprotocols=VISER, max_size=2**24, max_queue=None)
    ws.send(camera_message())  # as a browser's viser client does
    return ws


def _serve(data_dir: Path) -> Iterator[ServerThread]:
    # Sessions run without a teach socket (by default they pause until a page connects).
    settings = Settings(port=0, data_dir=data_dir, viser=True, pause_when_disconnected=False)
    with ServerThread(settings) as srv:
        yield srv


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """One app for the tests that leave it whole (each test makes sessions of its own)."""
    yield from _serve(tmp_path_factory.mktemp("data"))


@pytest.fixture()
def own_server(tmp_path):
    """An app of the test's own (it kills the view process)."""
    yield from _serve(tmp_path)


def _run_on_app_loop(srv: ServerThread, coro: Any) -> Any:
    loop = srv.app.state.view._loop  # the loop the relays run on (set by the first relay)
    return asyncio.run_coroutine_threadsafe(coro, loop).result(20)


def test_each_relayed_client_receives_only_its_own_sessions_scene_and_poses(server):
    cart, pend = _session(server, "cartpole"), _session(server, "pendulum")
    with _view(server, cart) as a, _view(server, pend) as b:
        got_a, got_b = _read(a, 2.0), _read(b, 2.0)
        hub = server.app.state.view
        assert hub.n_clients(cart) == 1 and hub.n_clients(pend) == 1
        assert _bodies(got_a) == CARTPOLE  # drawn and moved: its own bodies, and nothing else
        assert _bodies(got_b) == PENDULUM
        # Both are live: each client keeps receiving its own session's moving bodies.
        assert len(_poses(got_a)) > 20 and len(_poses(got_b)) > 20


def test_a_paused_sessions_view_stands_still_while_another_of_the_same_task_moves(server):
    still, moving = _session(server, "cartpole"), _session(server, "cartpole")
    with connect(f"{server.ws_url}/ws/teach/{still}") as teach:
        teach.send(json.dumps({"type": "control", "action": "pause"}))
        deadline = time.monotonic() + 10
        while not httpx.get(f"{server.url}/api/sessions/{still}").json()["is_paused"]:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        with _view(server, still) as s, _view(server, moving) as m:
            _read(s, 0.5), _read(m, 0.5)  # the scene as drawn at connect
            poses_still, poses_moving = _poses(_read(s, 1.5)), _poses(_read(m, 1.5))
    # The same body names in both: a client receiving the other session's frames would see the
    # paused one move. At 50 frames/s, 1.5 s of a live cart-pole is dozens of pose messages.
    assert poses_still == []
    assert len(poses_moving) > 20


def test_closing_a_session_closes_its_view_sockets_and_not_the_others(server):
    gone, stays = _session(server, "cartpole"), _session(server, "cartpole")
    with _view(server, gone) as g, _view(server, stays) as s:
        _read(g, 0.5), _read(s, 0.5)
        _run_on_app_loop(server, server.app.state.manager.close(gone))
        with pytest.raises(ConnectionClosed) as info:
            _read(g, 5.0)
        assert info.value.rcvd is not None and info.value.rcvd.code == CLOSE_NO_VIEW
        assert _poses(_read(s, 1.0))  # the other goes on
    assert server.app.state.view.n_clients(gone) == 0


def test_a_client_connecting_to_viser_directly_gets_no_sessions_bodies(server):
    sid = _session(server, "cartpole")
    port = server.app.state.view.port(sid)
    with _view(server, sid) as relayed:
        _read(relayed, 0.3)
        with connect(f"ws://127.0.0.1:{port}", subprotocols=VISER, max_size=2**24) as direct:
            direct.send(camera_message())
            assert _bodies(_read(direct, 1.5)) == set()  # only what every view shares
        assert server.app.state.view.n_clients(sid) == 1


def test_a_dead_view_process_closes_the_view_sockets_and_the_sessions_go_on(own_server):
    server = own_server
    sid = _session(server, "cartpole")
    with _view(server, sid) as view, connect(f"{server.ws_url}/ws/teach/{sid}") as teach:
        _read(view, 0.3)
        hub = server.app.state.view
        hub._proc.kill()
        hub._proc.wait(10)
        with pytest.raises(ConnectionClosed):
            _read(view, 5.0)
        frames = [json.loads(teach.recv(timeout=5)) for _ in range(20)]
        assert frames[-1]["type"] == "state"
    with connect(f"{server.ws_url}/view/{sid}", subprotocols=VISER) as again:
        with pytest.raises(ConnectionClosed) as info:
            again.recv(timeout=10)
        assert info.value.rcvd is not None and info.value.rcvd.code == CLOSE_NO_VIEW
