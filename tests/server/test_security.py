"""Security of the edge over a real uvicorn server on loopback (issue 11 items 3-7, 10-11, 13-14).

Remote clients are simulated with ``X-Forwarded-For``: uvicorn trusts it from 127.0.0.1 (its
default ``forwarded_allow_ips``), exactly as behind a reverse proxy on the same machine.
"""

from __future__ import annotations

import hashlib
import json
import logging
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from coachlab.server.runner import ServerThread
from coachlab.server.security import redact_url
from coachlab.server.settings import Settings

ADMIN = "security-test-admin-token"
AUTH = {"Authorization": f"Bearer {ADMIN}"}
REMOTE = {"X-Forwarded-For": "203.0.113.7"}
STUDY_YAML = """
name: {name}
consent: ok
counterbalance: balanced
conditions:
  - {{name: a, agent: coach, episodes: 5, params: {{max_steps: 50}}}}
"""


def settings(tmp_path, **extra) -> Settings:
    values = {"port": 0, "data_dir": tmp_path, "viser": False, "admin_token": ADMIN}
    return Settings(**{**values, **extra})


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    # The module's tests share this server and leave their sessions live: more than the free
    # slots the default capacity (measured with 3-D views) leaves.
    srv = ServerThread(settings(tmp_path_factory.mktemp("data"), max_sessions=64)).start()
    yield srv
    srv.stop()


def new_session(srv, headers=None, **body) -> httpx.Response:
    return httpx.post(srv.url + "/api/sessions", json=body, headers=headers or {}, timeout=30)


def study_session(srv, name: str) -> tuple[str, str]:
    """(participant token, session id) of a participant who started their first condition."""
    r = httpx.post(
        srv.url + "/api/studies",
        content=STUDY_YAML.format(name=name),
        headers={**AUTH, "content-type": "application/yaml"},
    )
    assert r.status_code == 201, r.text
    study_id = r.json()["id"]
    r = httpx.post(f"{srv.url}/api/studies/{study_id}/participants", json={"n": 1}, headers=AUTH)
    token = r.json()["participants"][0]["token"]
    p = {"X-Participant-Token": token}
    r = httpx.post(srv.url + "/api/participant/consent", json={"agree": True}, headers=p)
    assert r.status_code == 200, r.text
    r = httpx.post(srv.url + "/api/participant/start", headers=p, timeout=30)
    assert r.status_code == 200, r.text
    return token, r.json()["session_id"]


# --------------------------------------------------------------------------- item 3


def test_free_sessions_local_by_default_and_token_gated_for_remote_clients(server):
    assert server.settings.free_sessions == "local"
    assert new_session(server).status_code == 201  # make run: the local user just starts
    r = new_session(server, REMOTE)
    assert r.status_code == 401, r.text
    assert new_session(server, {**REMOTE, **AUTH}).status_code == 201
    # The admin token is never accepted in the URL.
    r = httpx.post(server.url + f"/api/sessions?token={ADMIN}", json={}, headers=REMOTE)
    assert r.status_code == 401


@pytest.mark.reliability
def test_free_sessions_per_client_cap_and_slots_kept_for_studies(tmp_path, figures):
    """Anonymous clients fill the free sessions (6 slots, 2 kept for studies, 2 per address):
    the third per address gets 429, the fifth overall 503, and a participant still starts."""
    s = settings(
        tmp_path,
        free_sessions="on",
        max_sessions=6,
        reserved_study_sessions=2,
        max_free_sessions_per_client=2,
    )
    with ServerThread(s) as srv:
        codes: list[int] = []

        def ask(headers: dict) -> int:
            codes.append(new_session(srv, headers).status_code)
            return codes[-1]

        a = {"X-Forwarded-For": "198.51.100.1"}
        assert [ask(a) for _ in range(3)] == [201, 201, 429]
        b = {"X-Forwarded-For": "198.51.100.2"}
        assert [ask(b) for _ in range(2)] == [201, 201]
        # 4 live = 6 - 2 reserved: free sessions are full even for a new client ...
        r = new_session(srv, {"X-Forwarded-For": "198.51.100.3"})
        codes.append(r.status_code)
        assert r.status_code == 503 and "study" in r.json()["detail"]
        # ... and a researcher, but a study participant still gets a session.
        assert ask(AUTH) == 503
        _, sid = study_session(srv, "reserved")
        assert srv.app.state.manager.get(sid) is not None
        assert len(srv.app.state.manager.sessions) == 5
        figures(
            free_sessions_made=codes.count(201),
            refused_429=codes.count(429),
            refused_503=codes.count(503),
            live_sessions_at_end=len(srv.app.state.manager.sessions),
        )


def test_per_client_cap_holds_for_parallel_requests(tmp_path):
    s = settings(tmp_path, free_sessions="on", max_free_sessions_per_client=2)
    with ServerThread(s) as srv:
        who = {"X-Forwarded-For": "198.51.100.9"}
        with ThreadPoolExecutor(8) as pool:
            codes = sorted(pool.map(lambda _: new_session(srv, who).status_code, range(8)))
        assert codes == [201, 201] + [429] * 6


def test_production_mode_refuses_default_secrets_and_turns_free_sessions_off(tmp_path):
    for token in (None, "", "change-me", "short"):
        with pytest.raises(ValueError, match="COACHLAB_ADMIN_TOKEN"):
            Settings(env="production", admin_token=token, public_url="https://x.example")
    with pytest.raises(ValueError, match="COACHLAB_PUBLIC_URL"):
        Settings(env="production", admin_token="x" * 32)
    s = Settings(
        env="production", admin_token="x" * 32, public_url="https://x.example", free_sessions="on"
    )
    assert s.free_sessions == "off"


def test_free_sessions_close_sooner_without_a_viewer(server):
    sid = new_session(server).json()["session_id"]
    live = server.app.state.manager.get(sid)
    assert live.idle_timeout == server.settings.free_idle_timeout < server.settings.idle_timeout


# --------------------------------------------------------------------------- item 4


def test_simulated_teacher_endpoints_check_study_access(server):
    token, sid = study_session(server, "simulated")
    body = {"eta": 0.1}
    unknown = "0" * 32
    for who in ({}, {"X-Participant-Token": "wrong"}, REMOTE):
        for session in (sid, unknown):
            url = f"{server.url}/api/sessions/{session}/simulated-teacher"
            r = httpx.post(url, json=body, headers=who)
            assert r.status_code == 404, (who, session, r.text)
            assert httpx.get(url, headers=who).status_code == 404
        # the answers do not tell a study session from an unknown one
        for method in ("POST", "GET"):
            a, b = (
                httpx.request(
                    method,
                    f"{server.url}/api/sessions/{s}/simulated-teacher",
                    json=body if method == "POST" else None,
                    headers=who,
                ).json()["detail"]
                for s in (sid, unknown)
            )
            assert a.replace(sid, unknown) == b
    url = f"{server.url}/api/sessions/{sid}/simulated-teacher"
    # Marking a study session simulated is the researcher's (a pilot): not even its participant.
    r = httpx.post(url, json=body, headers={"X-Participant-Token": token})
    assert r.status_code == 404, r.text
    r = httpx.post(url, json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    assert httpx.get(url, headers=AUTH).status_code == 200


# --------------------------------------------------------------------------- item 5


def test_teach_websocket_checks_origin(server):
    sid = new_session(server).json()["session_id"]
    url = f"{server.ws_url}/ws/teach/{sid}"
    for bad in ("http://127.0.0.1:1", "http://evil.example", "null"):
        with pytest.raises(InvalidStatus) as err:
            connect(url, origin=bad, open_timeout=10)
        assert err.value.response.status_code == 403
    for good in (server.url, None):
        with connect(url, origin=good, open_timeout=10) as ws:
            assert json.loads(ws.recv(10))["type"] == "hello"


# --------------------------------------------------------------------------- item 7


def test_redact_url_hides_tokens_ids_and_secret_params():
    token = "Zm9vYmFyYmF6cXV4cXV1eA"
    sid = "0123456789abcdef0123456789abcdef"
    stand_in = "~" + hashlib.sha256(sid.encode()).hexdigest()[:8]
    assert redact_url(f"/teach/{sid}") == f"/teach/{stand_in}"
    out = redact_url(f"/p/{token}")
    assert token not in out and out.startswith("/p/~") and len(out) == len("/p/~") + 8
    assert "abc" not in redact_url("/p/abc")  # short tokens too, after /p/
    out = redact_url(f"/api/sessions?token={ADMIN}&format=csv")
    assert ADMIN not in out and "format=csv" in out
    assert redact_url("/api/tasks?limit=5") == "/api/tasks?limit=5"


def test_access_log_has_no_secrets(tmp_path):
    lines: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record):
            lines.append(record.getMessage())

    handler = Keep()
    try:
        with ServerThread(settings(tmp_path), log_level="info") as srv:
            # (uvicorn configures its loggers when it starts)
            for name in ("uvicorn.access", "uvicorn.error"):
                logging.getLogger(name).addHandler(handler)
            token, sid = study_session(srv, "logs")
            httpx.get(f"{srv.url}/p/{token}")
            httpx.get(f"{srv.url}/api/sessions/{sid}", headers=AUTH)
            httpx.post(f"{srv.url}/api/sessions?token={ADMIN}", json={})
            with connect(f"{srv.ws_url}/ws/teach/{sid}", additional_headers=AUTH) as ws:
                ws.recv(10)
    finally:
        for name in ("uvicorn.access", "uvicorn.error"):
            logging.getLogger(name).removeHandler(handler)
    text = "\n".join(lines)
    assert "/p/~" in text and "/api/sessions/~" in text, text  # the requests were logged
    assert '"WebSocket /ws/teach/~' in text, text
    for secret in (token, sid, ADMIN):
        assert secret not in text


# --------------------------------------------------------------------------- items 10, 11


def test_bad_seeds_are_422_not_500(server):
    for seed in (-1, 2**64, 2**31, False, True, "1", 1.5):  # the log keeps 32-bit integers
        r = new_session(server, task="cartpole", seed=seed)
        assert r.status_code == 422, (seed, r.text)
    assert new_session(server, seed=2**31 - 1).status_code == 201
    assert new_session(server, seed=7.0).status_code == 201  # an integer, as JSON Schema says


def test_invite_path_that_is_not_a_token_sets_no_cookie(server):
    r = httpx.get(server.url + "/p/%F0%9F%92%A9")
    assert r.status_code == 200 and "set-cookie" not in r.headers
    r = httpx.get(server.url + "/p/abc_DEF-123")
    assert "coachlab_participant=abc_DEF-123" in r.headers["set-cookie"]


def test_deeply_nested_frame_gets_an_error_and_the_connection_lives(server):
    sid = new_session(server).json()["session_id"]
    with connect(f"{server.ws_url}/ws/teach/{sid}", open_timeout=10) as ws:
        ws.send("[" * 4000)
        ws.send(json.dumps({"type": "ping", "client_time": 1.0}))
        seen = []
        while "pong" not in seen:
            msg = json.loads(ws.recv(10))
            seen.append(msg["type"])
            if msg["type"] == "error":
                assert msg["code"] == "bad_json"
        assert "error" in seen


def test_withdrawing_while_connected_closes_with_a_code(server):
    token, sid = study_session(server, "withdraw-close")
    cookie = f"coachlab_participant={token}"
    with connect(
        f"{server.ws_url}/ws/teach/{sid}", additional_headers={"Cookie": cookie}, open_timeout=10
    ) as ws:
        assert json.loads(ws.recv(10))["type"] == "hello"
        r = httpx.post(
            server.url + "/api/participant/withdraw",
            json={"confirm": True},
            headers={"X-Participant-Token": token},
            timeout=30,
        )
        assert r.status_code == 200, r.text
        with pytest.raises(ConnectionClosed) as err:
            while True:
                ws.recv(10)
        assert err.value.rcvd is not None, "closed without a close frame (1006)"
        assert err.value.rcvd.code == 4410


# --------------------------------------------------------------------------- items 13, 14


def test_forged_host_is_refused_and_links_use_the_public_url(server, tmp_path):
    r = new_session(server, {"Host": "evil.example"})
    assert r.status_code == 400
    with ServerThread(settings(tmp_path, public_url="https://study.example.org/cl")) as srv:
        r = new_session(srv)
        assert r.json()["teach_url"].startswith("https://study.example.org/cl/teach/")


def test_security_headers_on_pages_and_api(server):
    for path in ("/", "/api/tasks", "/admin/login", "/static/teach.js"):
        h = httpx.get(server.url + path).headers
        assert h["x-content-type-options"] == "nosniff", path
        assert h["x-frame-options"] == "SAMEORIGIN", path
        csp = h["content-security-policy"]
        assert "frame-ancestors 'self'" in csp and "default-src 'self'" in csp
        assert "'unsafe-inline'" not in csp
    # FastAPI's Swagger UI (CDN assets, inline start script) keeps working under its own CSP.
    docs_csp = httpx.get(server.url + "/docs").headers["content-security-policy"]
    assert "https://cdn.jsdelivr.net" in docs_csp and "frame-ancestors 'self'" in docs_csp
    assert (
        "https://cdn.jsdelivr.net"
        not in httpx.get(server.url + "/").headers["content-security-policy"]
    )


# --------------------------------------------------------------------------- item 6


@pytest.mark.reliability
def test_failed_credentials_are_throttled_per_client(tmp_path, figures):
    """Distinct wrong logins, Bearer tokens and invite tokens from one address: after 5 a
    minute, 429 for that address even with the right credential; another address is
    unaffected; one stale link polled 20 times counts once (a lab shares one address)."""
    with ServerThread(settings(tmp_path, auth_failures_per_minute=5)) as srv:
        token, _ = study_session(srv, "throttle")
        me = {"X-Forwarded-For": "192.0.2.10"}
        other = {"X-Forwarded-For": "192.0.2.11"}
        lab = {"X-Forwarded-For": "192.0.2.12"}
        login = srv.url + "/api/auth/login"
        codes = [
            httpx.post(login, json={"token": f"no{i}"}, headers=me).status_code for i in range(6)
        ]
        assert codes == [401] * 5 + [429]
        assert httpx.post(login, json={"token": ADMIN}, headers=me).status_code == 429
        assert httpx.post(login, json={"token": ADMIN}, headers=other).status_code == 200

        studies = srv.url + "/api/studies"
        codes = [
            httpx.get(studies, headers={**me, "Authorization": f"Bearer no{i}"}).status_code
            for i in range(6)
        ]
        assert codes == [401] * 5 + [429]
        assert httpx.get(studies, headers={**me, **AUTH}).status_code == 429
        assert httpx.get(studies, headers={**other, **AUTH}).status_code == 200

        state = srv.url + "/api/participant"
        codes = [
            httpx.get(state, headers={**me, "X-Participant-Token": f"no{i}"}).status_code
            for i in range(6)
        ]
        assert codes == [404] * 5 + [429]
        assert httpx.get(state, headers={**me, "X-Participant-Token": token}).status_code == 429
        assert httpx.get(state, headers={**other, "X-Participant-Token": token}).status_code == 200

        stale = {**lab, "X-Participant-Token": "withdrawn-link"}
        polled = [httpx.get(state, headers=stale).status_code for _ in range(20)]
        assert polled == [404] * 20
        assert httpx.get(state, headers={**lab, "X-Participant-Token": token}).status_code == 200
        figures(limit_per_minute=srv.settings.auth_failures_per_minute, kinds_tested=3)
