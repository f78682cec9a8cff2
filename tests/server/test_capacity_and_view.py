"""Capacity (503 + Retry-After past ``max_sessions``) and the forwarded 3-D view's edges."""

from __future__ import annotations

import json

import httpx
import pytest
import viser
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from coachlab.server.manager import CAPACITY_RETRY_AFTER
from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.server.view import HIDE_PANEL_CSS

VISER = [f"viser-v{viser.__version__}"]


def _create(srv: ServerThread) -> httpx.Response:
    return httpx.post(srv.url + "/api/sessions", json={"task": "cartpole"}, timeout=30)


def test_the_session_past_capacity_gets_503_with_retry_after_and_the_others_run(tmp_path):
    settings = Settings(
        port=0, data_dir=tmp_path, viser=False, max_sessions=2, reserved_study_sessions=0
    )
    with ServerThread(settings) as srv:
        first, second = _create(srv), _create(srv)
        assert first.status_code == second.status_code == 201
        third = _create(srv)
        assert third.status_code == 503
        assert third.headers["retry-after"] == str(CAPACITY_RETRY_AFTER)
        assert "the server is full" in third.json()["detail"]
        assert "2 live sessions" in third.json()["detail"]
        sid = first.json()["session_id"]
        with connect(f"{srv.ws_url}/ws/teach/{sid}") as ws:
            hello = json.loads(ws.recv(timeout=5))
            # `stored` comes whenever the log reaches the disk (docs/protocol.md), also between
            # the first states when the writer is slow; every other frame is a state.
            kinds: list[str] = []
            while len(kinds) < 4:
                if (kind := json.loads(ws.recv(timeout=5))["type"]) != "stored":
                    kinds.append(kind)
        assert hello["type"] == "hello"
        assert kinds == ["state"] * 4
        assert srv.app.state.manager.get(sid).n_ticks > 0


@pytest.fixture(scope="module")
def view_server(tmp_path_factory):
    settings = Settings(port=0, data_dir=tmp_path_factory.mktemp("v"), viser=True)
    with ServerThread(settings) as srv:
        yield srv


def test_view_page_hides_the_developer_panel_and_unknown_views_are_404(view_server):
    sid = _create(view_server).json()["session_id"]
    page = httpx.get(f"{view_server.url}/view/{sid}/")
    assert page.status_code == 200
    assert HIDE_PANEL_CSS in page.text
    assert httpx.get(f"{view_server.url}/view/{'0' * 32}/").status_code == 404


def test_view_socket_for_an_unknown_session_or_without_viser_protocol_is_closed(view_server):
    sid = _create(view_server).json()["session_id"]
    for url, protocols in ((f"/view/{'0' * 32}", VISER), (f"/view/{sid}", None)):
        with connect(view_server.ws_url + url, subprotocols=protocols) as ws:
            with pytest.raises(ConnectionClosed) as info:
                ws.recv(timeout=5)
        assert info.value.rcvd.code == 4404


def test_developer_panel_shown_when_configured(tmp_path):
    settings = Settings(port=0, data_dir=tmp_path, viser=True, view_panel=True)
    with ServerThread(settings) as srv:
        sid = _create(srv).json()["session_id"]
        page = httpx.get(f"{srv.url}/view/{sid}/")
        assert page.status_code == 200 and HIDE_PANEL_CSS not in page.text


def test_sessions_go_on_without_3d_view_when_the_view_process_dies(view_server):
    hub = view_server.app.state.view
    hub._proc.kill()
    hub._proc.wait(10)
    r = _create(view_server)
    assert r.status_code == 201
    sid = r.json()["session_id"]
    with connect(f"{view_server.ws_url}/ws/teach/{sid}") as ws:
        hello = json.loads(ws.recv(timeout=5))
        assert hello["view_path"] is None  # the page draws its 2-D canvas
        assert json.loads(ws.recv(timeout=5))["type"] == "state"
    assert "view process" in hub.error
