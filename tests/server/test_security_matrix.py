"""The access matrix: every operation of /openapi.json (and the teach websocket) x no / wrong /
participant / other participant's / expired credentials (invite and researcher login), over a
real server on loopback.

Every operation is classified by who may use it; an operation the table does not know fails the
test, so a new endpoint has to be placed in the matrix.
"""

from __future__ import annotations

import json
import time

import httpx
import pytest
from sqlalchemy import update
from sqlalchemy.orm import Session
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from coachlab.server.auth import ADMIN_TOKEN_ACCOUNT
from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage import users
from coachlab.storage.db import open_engine
from coachlab.storage.models import ParticipantRow

ADMIN = "matrix-admin-token"
AUTH = {"Authorization": f"Bearer {ADMIN}"}
STUDY = """
name: {name}
consent: ok
conditions:
  - {{name: a, agent: coach, episodes: 3, params: {{max_steps: 30}}}}
"""

#: Who may use an operation: by its path (first matching prefix wins).
CLASSES = [
    ("/api/health", "public"),
    ("/api/tasks", "public"),
    ("/api/auth/", "public"),
    ("/api/participant", "participant"),
    ("/api/studies", "researcher"),
    ("/api/experiments", "researcher"),
    ("/api/sessions/{session_id}", "session"),
    ("/api/sessions", "public"),  # POST: free sessions ("on" here; see test_security)
]


def kind_of(path: str) -> str:
    for prefix, kind in CLASSES:
        if path.startswith(prefix):
            return kind
    raise AssertionError(f"{path} is not in the access matrix")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    settings = Settings(
        port=0,
        data_dir=data,
        viser=False,
        admin_token=ADMIN,
        free_sessions="on",
        auth_failures_per_minute=1_000_000,
        max_sessions=64,  # every operation x credential starts sessions: more than the default
    )
    srv = ServerThread(settings).start()
    ids: dict[str, str] = {}
    tokens: dict[str, str] = {}
    for who, name in (("p1", "matrix-a"), ("p2", "matrix-b")):
        r = httpx.post(
            srv.url + "/api/studies",
            content=STUDY.format(name=name),
            headers={**AUTH, "content-type": "application/yaml"},
        )
        study = r.json()["id"]
        r = httpx.post(f"{srv.url}/api/studies/{study}/participants", json={"n": 2}, headers=AUTH)
        (p, spare) = r.json()["participants"]
        tokens[who] = p["token"]
        h = {"X-Participant-Token": p["token"]}
        assert httpx.post(srv.url + "/api/participant/consent", json={"agree": True}, headers=h)
        r = httpx.post(srv.url + "/api/participant/start", headers=h, timeout=30)
        if who == "p1":
            ids.update(study_id=study, participant_id=p["id"], session_id=r.json()["session_id"])
            tokens["expired"] = spare["token"]
            expired_id = spare["id"]
            r = httpx.post(
                f"{srv.url}/api/sessions/{ids['session_id']}/simulated-teacher",
                json={"eta": 0.0},
                headers=AUTH,  # a researcher pilots it (participants are blinded)
            )
            assert r.status_code == 201, r.text
    engine = open_engine(settings.resolved_database_url())
    with Session(engine) as db:
        db.execute(
            update(ParticipantRow)
            .where(ParticipantRow.id == expired_id)
            .values(expires_at=time.time() - 60)
        )
        db.commit()
    # A researcher login that has expired (its row is still in login_sessions).
    tokens["expired-login"] = users.new_login(engine, ADMIN_TOKEN_ACCOUNT, lifetime=-60.0)
    body = {"task": "cartpole", "agents": ["coach"], "runs": 1, "rollouts": 1}
    ids["experiment_id"] = httpx.post(srv.url + "/api/experiments", json=body, headers=AUTH).json()[
        "id"
    ]
    ids["name"] = "x"
    yield srv, ids, tokens
    srv.stop()
    engine.dispose()


def credentials(tokens: dict[str, str]) -> dict[str, dict[str, str]]:
    """The denied credentials: none, wrong ones, participants', an expired one."""
    return {
        "none": {},
        "wrong-bearer": {"Authorization": "Bearer wrong"},
        "wrong-admin-header": {"X-Admin-Token": "wrong"},
        "wrong-cookie": {"Cookie": "coachlab_admin=wrong; coachlab_participant=wrong"},
        "wrong-participant": {"X-Participant-Token": "wrong"},
        "participant": {"X-Participant-Token": tokens["p1"]},
        "other-participant": {"X-Participant-Token": tokens["p2"]},
        "expired": {"X-Participant-Token": tokens["expired"]},
        "expired-login": {"Cookie": f"coachlab_admin={tokens['expired-login']}"},
    }


def allowed(kind: str, who: str, status: int, path: str = "") -> bool:
    """Whether ``status`` is the right answer for ``who`` on an operation of ``kind``."""
    if status >= 500:
        return False
    if path.endswith("/withdraw") and who == "expired":
        return status not in (401, 403, 404, 410)  # an expired link may still withdraw
    if kind == "public":
        return True
    if kind == "researcher":  # any participant token: 403; anything else: 401
        return status == (403 if who.endswith("participant") or who == "expired" else 401)
    if kind == "participant":
        expected = {
            "none": {401},
            "wrong-bearer": {401},
            "wrong-admin-header": {401},
            "expired-login": {401},
            "wrong-cookie": {404},
            "wrong-participant": {404},
            "expired": {410},
        }.get(who)
        # p1 and p2 are who they say: any answer of their own flow but an auth error
        return status not in (401, 403, 404, 410) if expected is None else status in expected
    if kind == "session":  # a study session's REST names the condition: researchers only
        return status == 404  # (p1 reaches the session by the teach websocket, tested below)
    raise AssertionError(kind)


@pytest.mark.reliability
def test_every_operation_against_every_credential(world, figures):
    """Every operation of /openapi.json x 9 credentials (none, wrong Bearer / X-Admin-Token /
    cookies / invite token, a participant's, another participant's, an expired invite, an
    expired researcher login): researcher endpoints 401/403, another's study session 404 like
    an unknown one, expired invite 410."""
    srv, ids, tokens = world
    spec = httpx.get(srv.url + "/openapi.json").json()
    n_checked = n_ops = 0
    failures = []
    for template, item in sorted(spec["paths"].items()):
        kind = kind_of(template)
        path = template.format(**ids)
        for method in sorted(item):
            n_ops += 1
            for who, headers in credentials(tokens).items():
                destructive = method in ("delete",) or path.endswith("/withdraw")
                if kind in ("public", "participant") and who == "participant" and destructive:
                    continue  # p1 may withdraw themselves; the matrix needs them
                r = httpx.request(
                    method.upper(), srv.url + path, json={}, headers=headers, timeout=30
                )
                n_checked += 1
                if not allowed(kind, who, r.status_code, path):
                    failures.append((method.upper(), path, who, r.status_code, r.text[:120]))
    assert not failures, "\n".join(map(str, failures))
    assert n_checked >= 40 * 9 - 10
    figures(operations=n_ops, requests=n_checked, wrong_answers=len(failures))
    # Researcher credentials do reach the researcher and session operations (a control).
    for path in (f"/api/studies/{ids['study_id']}", f"/api/sessions/{ids['session_id']}"):
        assert httpx.get(srv.url + path, headers=AUTH).status_code == 200


def test_teach_websocket_against_every_credential(world):
    srv, ids, tokens = world
    url = f"{srv.ws_url}/ws/teach/{ids['session_id']}"
    for who, headers in credentials(tokens).items():
        cookie = {"Cookie": f"coachlab_participant={tokens[who]}"} if who in tokens else {}
        for extra in (headers, cookie):
            if who == "participant":
                continue
            with connect(url, additional_headers=extra, open_timeout=10) as ws:
                with pytest.raises(ConnectionClosed) as err:
                    ws.recv(10)
                assert err.value.rcvd.code == 4404, who
    for extra in (
        {"X-Participant-Token": tokens["p1"]},
        {"Cookie": f"coachlab_participant={tokens['p1']}"},
        AUTH,
    ):
        with connect(url, additional_headers=extra, open_timeout=10) as ws:
            assert json.loads(ws.recv(10))["type"] == "hello"
