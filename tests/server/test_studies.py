"""Study REST over a real uvicorn server and a real SQLite file: every endpoint, bad input, auth."""

from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.db import open_engine
from coachlab.storage.export import manifest_of, read_table, verify
from coachlab.storage.models import (
    EpisodeRow,
    ParticipantRow,
    QuestionnaireAnswerRow,
    StepSampleRow,
    StudyRunRow,
    TeachingSessionRow,
)
from coachlab.storage.studies import hash_token

ADMIN = "admin-secret-token"
DOCS = (Path(__file__).parents[2] / "docs" / "studies.md").read_text()
AUTH = {"Authorization": f"Bearer {ADMIN}"}

STUDY_YAML = """
name: {name}
description: REST test
consent: |
  You agree to teach a cart-pole.
counterbalance: balanced
conditions:
  - name: coach
    agent: coach
    episodes: 2
    params: {{max_steps: 15}}
  - name: seq
    agent: sequential
    episodes: 2
    params: {{max_steps: 15, n_coach_episodes: 1}}
questionnaires:
  - {{name: tlx, kind: nasa_tlx}}
  - name: final
    kind: custom
    when: end
    items:
      - {{id: liked, text: "I liked it", type: likert, scale: 7}}
      - {{id: comment, text: "Comments", type: text, max_length: 50, is_required: false}}
"""

TLX = {"mental": 50, "physical": 10, "temporal": 30, "performance": 20, "effort": 60,
       "frustration": 40}  # fmt: skip


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    # These tests send many wrong credentials on purpose: no throttle (tested in test_security).
    settings = Settings(
        port=0, data_dir=data, viser=False, admin_token=ADMIN, auth_failures_per_minute=100_000
    )
    srv = ServerThread(settings).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def engine(server):
    return open_engine(server.settings.resolved_database_url())


def create(server, name: str, **kw) -> dict:
    r = httpx.post(
        server.url + "/api/studies",
        content=STUDY_YAML.format(name=name),
        headers={**AUTH, "content-type": "application/yaml"},
        **kw,
    )
    assert r.status_code == 201, r.text
    return r.json()


def invite(server, study_id: str, n: int = 1) -> list[dict]:
    r = httpx.post(f"{server.url}/api/studies/{study_id}/participants", json={"n": n}, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()["participants"]


def pclient(server, token: str) -> httpx.Client:
    return httpx.Client(base_url=server.url, headers={"X-Participant-Token": token}, timeout=10)


def run_episodes(server, session_id: str, token: str, n: int) -> None:
    """Connect as the participant; start each episode (as Space does) until n episodes ended."""
    headers = {"X-Participant-Token": token}
    with connect(f"{server.ws_url}/ws/teach/{session_id}", additional_headers=headers) as ws:
        seen = 0
        deadline = time.monotonic() + 10
        is_waiting = False
        while seen < n and time.monotonic() < deadline:
            msg = json.loads(ws.recv(timeout=5))
            if msg["type"] == "episode_end":
                seen += 1
            if msg["type"] == "state" and msg["paused"] and not msg["finished"] and not is_waiting:
                ws.send(json.dumps({"type": "control", "action": "resume"}))  # the Ready gate
                is_waiting = True
            elif msg["type"] == "state" and not msg["paused"]:
                is_waiting = False
            if msg["type"] == "state" and msg["step"] == 3 and not msg["paused"]:
                ws.send(json.dumps({"type": "key", "key": "ArrowRight", "action": "down"}))
                ws.send(json.dumps({"type": "key", "key": "ArrowRight", "action": "up"}))
        assert seen >= n


# --------------------------------------------------------------------------- auth


def test_every_researcher_endpoint_needs_the_admin_token(server):
    study = create(server, "auth-check")
    sid = study["id"]
    endpoints = [
        ("GET", "/api/studies"),
        ("POST", "/api/studies"),
        ("POST", "/api/studies/validate"),
        ("GET", f"/api/studies/{sid}"),
        ("PUT", f"/api/studies/{sid}"),
        ("PATCH", f"/api/studies/{sid}"),
        ("DELETE", f"/api/studies/{sid}"),
        ("GET", f"/api/studies/{sid}/participants"),
        ("POST", f"/api/studies/{sid}/participants"),
        ("GET", f"/api/studies/{sid}/participants/x"),
        ("DELETE", f"/api/studies/{sid}/participants/x"),
        ("POST", f"/api/studies/{sid}/participants/x/link"),
        ("GET", f"/api/studies/{sid}/export"),
        ("GET", f"/api/studies/{sid}/sessions/x/export"),
        ("GET", f"/api/studies/{sid}/dashboard"),
        ("GET", f"/api/studies/{sid}/curves"),
        ("GET", f"/api/studies/{sid}/curves.png"),
    ]
    token = invite(server, sid)[0]["token"]
    for method, path in endpoints:
        for fake in (sid, "0" * 32):  # real and unknown ids answer the same
            p = path.replace(sid, fake)
            r = httpx.request(method, server.url + p)
            assert r.status_code == 401, (method, p, r.text)
            r = httpx.request(method, server.url + p, headers={"Authorization": "Bearer nope"})
            assert r.status_code == 401, (method, p)
            r = httpx.request(method, server.url + p, headers={"X-Participant-Token": token})
            assert r.status_code == 403, (method, p)
    # Unknown ids only after authentication, and without telling which part is unknown.
    r = httpx.get(f"{server.url}/api/studies/{'0' * 32}", headers=AUTH)
    assert r.status_code == 404 and r.json()["detail"] == "no such study"
    r = httpx.get(f"{server.url}/api/studies/{sid}/participants/{'0' * 32}", headers=AUTH)
    assert r.status_code == 404


def test_login_cookie_logout_and_pages(server):
    with httpx.Client(base_url=server.url) as c:
        r = c.get("/admin", follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"].startswith("/admin/login")
        assert c.post("/api/auth/login", json={"token": "wrong"}).status_code == 401
        r = c.post("/api/auth/login", json={"token": ADMIN})
        assert r.status_code == 200
        cookie = r.cookies.get("coachlab_admin")
        assert cookie and cookie != ADMIN, "the cookie is a login id, not the token"
        assert "httponly" in r.headers["set-cookie"].lower()
        assert c.get("/api/auth/status").json()["is_admin"] is True
        assert c.get("/api/studies").status_code == 200
        assert c.get("/admin").status_code == 200
        c.post("/api/auth/logout")
        c.cookies.set("coachlab_admin", cookie)  # a stolen old cookie no longer works
        assert c.get("/api/studies").status_code == 401
    assert httpx.get(server.url + "/admin/login").status_code == 200


# --------------------------------------------------------------------------- studies


def test_create_list_get_update_close_and_bad_definitions(server):
    study = create(server, "crud")
    assert study["conditions"] == ["coach", "seq"] and study["counterbalance"] == "balanced"
    assert isinstance(study["seed"], int)
    r = httpx.post(server.url + "/api/studies", content=STUDY_YAML.format(name="crud"),
                   headers={**AUTH, "content-type": "application/yaml"})  # fmt: skip
    assert r.status_code == 409 and "already exists" in r.json()["detail"]
    bad = STUDY_YAML.format(name="bad").replace("agent: sequential", "agent: sequentail")
    r = httpx.post(server.url + "/api/studies", content=bad,
                   headers={**AUTH, "content-type": "application/yaml"})  # fmt: skip
    assert r.status_code == 422
    err = r.json()["errors"][0]
    assert err["path"] == "conditions[1].agent" and err["line"] == 13
    r = httpx.post(server.url + "/api/studies", json={"name": "x", "consent": "ok",
                   "conditions": [{"name": "a", "episodes": 1, "params": {"bogus": 1}}]},
                   headers=AUTH)  # fmt: skip
    assert r.status_code == 422 and r.json()["errors"][0]["path"] == "conditions[0].params"
    r = httpx.post(server.url + "/api/studies", content=b"name: [", headers=AUTH | {
        "content-type": "application/yaml"})  # fmt: skip
    assert r.status_code == 422 and "invalid YAML" in r.json()["detail"]
    r = httpx.post(server.url + "/api/studies", content=b"x" * 300_000, headers=AUTH)
    assert r.status_code == 413
    listed = httpx.get(server.url + "/api/studies", headers=AUTH).json()["studies"]
    assert "crud" in [s["name"] for s in listed]
    got = httpx.get(f"{server.url}/api/studies/{study['id']}", headers=AUTH).json()
    assert got["definition"]["conditions"][1]["params"]["n_coach_episodes"] == 1
    # Editing: texts always, structure only before participants exist.
    definition = got["definition"] | {"consent": "New consent text."}
    r = httpx.put(f"{server.url}/api/studies/{study['id']}", json=definition, headers=AUTH)
    assert r.status_code == 200 and r.json()["definition"]["consent"] == "New consent text."
    invite(server, study["id"])
    definition["counterbalance"] = "fixed"
    r = httpx.put(f"{server.url}/api/studies/{study['id']}", json=definition, headers=AUTH)
    assert r.status_code == 409 and "only texts can change" in r.json()["detail"]
    r = httpx.patch(f"{server.url}/api/studies/{study['id']}", json={"status": "closed"},
                    headers=AUTH)  # fmt: skip
    assert r.status_code == 200 and r.json()["status"] == "closed"
    r = httpx.post(f"{server.url}/api/studies/{study['id']}/participants", json={"n": 1},
                   headers=AUTH)  # fmt: skip
    assert r.status_code == 409 and "closed" in r.json()["detail"]
    r = httpx.patch(f"{server.url}/api/studies/{study['id']}", json={"status": "nope"},
                    headers=AUTH)  # fmt: skip
    assert r.status_code == 422


PENDULUM = {
    "name": "pend-advice",
    "consent": "I agree.",
    "conditions": [
        {"name": "taught", "task": "pendulum", "agent": "coach", "minutes": 3},
        {"name": "fixed", "task": "pendulum", "agent": "coach", "minutes": 3,
         "params": {"credit_low": 0.25, "credit_high": 0.35}},
        {"name": "driven", "task": "pendulum", "mode": "teleop", "minutes": 3},
    ],
}  # fmt: skip


def test_validate_and_the_study_carry_the_advisories_of_the_cli(server):
    url = server.url + "/api/studies"
    # Only the taught pendulum condition on the default window is advised about (the one with
    # its own window and the tele-operated one are fine), as `coachlab study validate` warns.
    r = httpx.post(url + "/validate", json=PENDULUM, headers=AUTH)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["valid"] is True and body["name"] == "pend-advice"
    [advice] = body["advisories"]
    assert advice.startswith("condition 'taught' (pendulum) teaches with the default credit")
    assert "practice.calibration" in advice
    # Validating stores nothing.
    listed = httpx.get(url, headers=AUTH).json()["studies"]
    assert "pend-advice" not in [s["name"] for s in listed]
    # A calibrated practice silences it; an invalid definition is a 422 as on create.
    calibrated = PENDULUM | {
        "practice": {"task": "pendulum", "episodes": 1, "calibration": {"trials": 5}}
    }
    r = httpx.post(url + "/validate", json=calibrated, headers=AUTH)
    assert r.status_code == 200 and r.json()["advisories"] == []
    bad = PENDULUM | {"conditions": [{"name": "a", "episodes": 1, "agent": "nope"}]}
    r = httpx.post(url + "/validate", json=bad, headers=AUTH)
    assert r.status_code == 422 and r.json()["errors"][0]["path"] == "conditions[0].agent"
    # The created study says the same, and so does reading it back.
    r = httpx.post(url, json=PENDULUM, headers=AUTH)
    assert r.status_code == 201 and r.json()["advisories"] == [advice]
    got = httpx.get(f"{url}/{r.json()['id']}", headers=AUTH).json()
    assert got["advisories"] == [advice]
    assert create(server, "no-advice")["advisories"] == []  # cart-pole


def test_participants_get_counterbalanced_orders_and_hashed_tokens(server, engine):
    study = create(server, "orders")
    ps = invite(server, study["id"], 4)
    assert [p["label"] for p in ps] == ["P01", "P02", "P03", "P04"]
    orders = [tuple(p["order"]) for p in ps]
    assert orders == [("coach", "seq"), ("seq", "coach")] * 2
    with Session(engine) as db:
        rows = list(
            db.scalars(select(ParticipantRow).where(ParticipantRow.study_id == study["id"]))
        )
    hashes = {r.token_hash for r in rows}
    for p in ps:
        assert p["link"].endswith("/p/" + p["token"])
        assert hash_token(p["token"]) in hashes and p["token"] not in hashes
    listed = httpx.get(f"{server.url}/api/studies/{study['id']}/participants", headers=AUTH)
    assert "token" not in listed.json()["participants"][0]
    r = httpx.post(f"{server.url}/api/studies/{study['id']}/participants",
                   json={"n": 1, "labels": ["P01"]}, headers=AUTH)  # fmt: skip
    assert r.status_code == 409 and "P01" in r.json()["detail"]
    r = httpx.post(f"{server.url}/api/studies/{study['id']}/participants", json={"n": 0},
                   headers=AUTH)  # fmt: skip
    assert r.status_code == 422
    one = ps[0]
    r = httpx.get(f"{server.url}/api/studies/{study['id']}/participants/{one['id']}", headers=AUTH)
    assert r.status_code == 200 and r.json()["step"]["kind"] == "consent"
    # Re-issuing a link invalidates the old one.
    r = httpx.post(f"{server.url}/api/studies/{study['id']}/participants/{one['id']}/link",
                   headers=AUTH)  # fmt: skip
    new_token = r.json()["token"]
    assert pclient(server, one["token"]).get("/api/participant").status_code == 404
    assert pclient(server, new_token).get("/api/participant").status_code == 200
    # A participant of another study is not found under this one.
    other = create(server, "orders-other")
    r = httpx.get(f"{server.url}/api/studies/{other['id']}/participants/{one['id']}", headers=AUTH)
    assert r.status_code == 404


def test_wrong_and_expired_tokens(server, engine):
    for headers in ({}, {"X-Participant-Token": "made-up"}, {"X-Participant-Token": "x" * 500}):
        r = httpx.get(server.url + "/api/participant", headers=headers)
        assert r.status_code in (401, 404)
    study = create(server, "expiry")
    p = invite(server, study["id"])[0]
    with Session(engine) as db:
        row = db.get(ParticipantRow, p["id"])
        row.expires_at = time.time() - 60
        db.commit()
    r = pclient(server, p["token"]).get("/api/participant")
    assert r.status_code == 410 and "expired" in r.json()["detail"]
    # ...but the participant can still withdraw.
    r = pclient(server, p["token"]).post("/api/participant/withdraw", json={"confirm": True})
    assert r.status_code == 200


# --------------------------------------------------------------------------- the flow


def test_full_flow_over_rest_with_export(server, engine):
    study = create(server, "flow")
    p, other = invite(server, study["id"], 2)
    c = pclient(server, p["token"])
    state = c.get("/api/participant").json()
    assert state["step"]["kind"] == "consent" and "cart-pole" in state["consent"]
    assert c.post("/api/participant/start").status_code == 409
    assert c.post("/api/participant/consent", json={"agree": False}).status_code == 422
    state = c.post("/api/participant/consent", json={"agree": True}).json()
    assert state["step"] == {"kind": "condition", "condition": "coach", "position": 0,
                             "questionnaire": None}  # fmt: skip
    started = c.post("/api/participant/start").json()
    sid = started["session_id"]
    assert started["teach_url"] == f"/study/teach/{sid}"
    assert c.post("/api/participant/start").json()["resumed"] is True
    r = c.post("/api/participant/advance", json={})
    assert r.status_code == 409 and "finish the 2 episodes" in r.json()["detail"]
    # Only this participant (and the researcher) reach the session.
    for headers in ({}, {"X-Participant-Token": other["token"]}):
        assert httpx.get(f"{server.url}/api/sessions/{sid}", headers=headers).status_code == 404
        with connect(f"{server.ws_url}/ws/teach/{sid}", additional_headers=headers) as ws:
            with pytest.raises(ConnectionClosed) as info:
                ws.recv(timeout=5)
            assert info.value.rcvd.code == 4404
    # The session REST names the agent: the researcher's only (the participant is blinded).
    assert c.get(f"/api/sessions/{sid}").status_code == 404
    assert httpx.get(f"{server.url}/api/sessions/{sid}", headers=AUTH).status_code == 200
    # The condition fixes speed, mode and episode count: the server refuses them.
    with connect(
        f"{server.ws_url}/ws/teach/{sid}", additional_headers={"X-Participant-Token": p["token"]}
    ) as ws:
        for action, value in (("speed", 4), ("mode", "teleop"), ("end_episode", None)):
            ws.send(json.dumps({"type": "control", "action": action, "value": value}))
        errors = []
        deadline = time.monotonic() + 5
        while len(errors) < 3 and time.monotonic() < deadline:
            msg = json.loads(ws.recv(timeout=5))
            if msg["type"] == "error":
                errors.append(msg)
        assert [e["code"] for e in errors] == ["forbidden"] * 3
        assert "speed" in errors[0]["message"]
    # Deleting a study with a running session is refused with the reason.
    run_episodes(server, sid, p["token"], 1)
    r = httpx.delete(f"{server.url}/api/studies/{study['id']}", headers=AUTH)
    assert r.status_code == 409 and "P01 (coach)" in r.json()["detail"]
    run_episodes(server, sid, p["token"], 1)
    state = c.post("/api/participant/advance", json={}).json()
    assert state["step"]["kind"] == "questionnaire" and state["questionnaire"]["kind"] == "nasa_tlx"
    assert len(state["questionnaire"]["items"]) == 6
    # Bad answers name the item; oversized bodies are refused.
    bad = c.post("/api/participant/questionnaire",
                 json={"questionnaire": "tlx", "answers": {**TLX, "mental": 52}})  # fmt: skip
    assert bad.status_code == 422 and "answers.mental" in bad.json()["detail"]
    missing = c.post("/api/participant/questionnaire",
                     json={"questionnaire": "tlx", "answers": {"mental": 5}})  # fmt: skip
    assert missing.status_code == 422 and "required" in missing.json()["detail"]
    huge = c.post("/api/participant/questionnaire",
                  json={"questionnaire": "tlx", "answers": {"mental": "x" * 70_000}})  # fmt: skip
    assert huge.status_code == 413
    state = c.post("/api/participant/questionnaire",
                   json={"questionnaire": "tlx", "answers": TLX}).json()  # fmt: skip
    assert state["step"]["condition"] == "seq"
    sid2 = c.post("/api/participant/start").json()["session_id"]
    run_episodes(server, sid2, p["token"], 2)
    c.post("/api/participant/advance", json={})
    c.post("/api/participant/questionnaire", json={"questionnaire": "tlx", "answers": TLX})
    long_text = c.post("/api/participant/questionnaire",
                       json={"questionnaire": "final", "answers": {"liked": 6,
                             "comment": "y" * 51}})  # fmt: skip
    assert long_text.status_code == 422 and "too long" in long_text.json()["detail"]
    done = c.post("/api/participant/questionnaire",
                  json={"questionnaire": "final", "answers": {"liked": 6}}).json()  # fmt: skip
    assert done["step"]["kind"] == "done" and done["participant"]["status"] == "completed"
    # Dashboard, curves and plots.
    dash = httpx.get(f"{server.url}/api/studies/{study['id']}/dashboard", headers=AUTH).json()
    mine = next(x for x in dash["participants"] if x["label"] == "P01")
    assert mine["status"] == "completed" and len(mine["curves"]["coach"]) == 2
    curves = httpx.get(f"{server.url}/api/studies/{study['id']}/curves", headers=AUTH).json()
    assert curves["aggregate"]["coach"]["n"] == [1.0, 1.0]
    png = httpx.get(f"{server.url}/api/studies/{study['id']}/curves.png", headers=AUTH)
    assert png.headers["content-type"] == "image/png" and png.content[:4] == b"\x89PNG"
    # The export agrees with the database, row by row.
    r = httpx.get(f"{server.url}/api/studies/{study['id']}/export", headers=AUTH)
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    assert verify(io.BytesIO(r.content)) == []
    manifest = manifest_of(io.BytesIO(r.content))
    assert manifest["study"]["definition"]["name"] == "flow"
    assert set(manifest["file_descriptions"]) == set(manifest["files"]), "every file documented"
    assert all(f"`{name.split('.')[0]}`" in DOCS for name in manifest["files"])
    assert set(manifest["seeds"]["sessions"]) == {sid, sid2}
    with Session(engine) as db:
        n_eps = db.scalar(select(func.count()).where(EpisodeRow.session_id.in_([sid, sid2])))
        n_samples = db.scalar(select(func.count()).where(StepSampleRow.session_id.in_([sid,
                              sid2])))  # fmt: skip
        sessions = {s.id: s for s in db.scalars(select(TeachingSessionRow).where(
            TeachingSessionRow.id.in_([sid, sid2])))}  # fmt: skip
    assert manifest["row_counts"]["episodes"] == n_eps == 4
    assert manifest["row_counts"]["step_samples"] == n_samples > 0
    assert manifest["row_counts"]["questionnaire_responses"] == 3
    assert manifest["row_counts"]["questionnaire_answers"] == 6 + 6 + 1
    assert sessions[sid].study_id == study["id"] and sessions[sid].condition == "coach"
    assert sessions[sid2].participant_id == p["id"] and sessions[sid2].condition == "seq"
    responses = [json.loads(line) for line in read_table(io.BytesIO(r.content),
                 "questionnaire_responses.jsonl").splitlines()]  # fmt: skip
    assert [x["score"] for x in responses] == [35.0, 35.0, None]
    # The tidy summary: one row per participant x condition, checked against the log.
    summary = list(csv.DictReader(io.StringIO(read_table(io.BytesIO(r.content),
                                                         "summary.csv").decode())))  # fmt: skip
    mine = {row["condition"]: row for row in summary if row["participant_label"] == "P01"}
    assert [row["position"] for row in mine.values()] == ["0", "1"]
    with Session(engine) as db:
        for condition, session_id in (("coach", sid), ("seq", sid2)):
            costs = list(db.scalars(select(EpisodeRow.cost).where(
                EpisodeRow.session_id == session_id).order_by(EpisodeRow.i_episode)))  # fmt: skip
            row = mine[condition]
            assert float(row["final_cost"]) == pytest.approx(costs[-1])
            assert float(row["best_cost"]) == pytest.approx(min(costs))
            assert row["n_episodes"] == "2"
            assert row["n_presses"] == "2", "run_episodes pressed once per episode"
            assert float(row["tlx"]) == 35.0  # (50 + 10 + 30 + 20 + 60 + 40) / 6
            assert row["participant_label"] == "P01" and row["agent"] in ("coach", "sequential")
    others = [row for row in summary if row["participant_label"] == "P02"]
    assert [(row["status"], row["n_episodes"]) for row in others] == [("not_started", "0")] * 2
    # Per-session downloads.
    r = httpx.get(f"{server.url}/api/studies/{study['id']}/sessions/{sid}/export", headers=AUTH)
    assert manifest_of(io.BytesIO(r.content))["row_counts"]["episodes"] == 2
    assert c.get(f"/api/sessions/{sid}/export").status_code == 404, "it names the condition"
    assert httpx.get(f"{server.url}/api/sessions/{sid}/export").status_code == 404
    r = httpx.get(f"{server.url}/api/studies/{study['id']}/sessions/{'0' * 32}/export",
                  headers=AUTH)  # fmt: skip
    assert r.status_code == 404
    # Researcher deletion removes every row of the participant; the export says so.
    r = httpx.delete(f"{server.url}/api/studies/{study['id']}/participants/{p['id']}", headers=AUTH)
    assert r.status_code == 200 and r.json()["rows_removed"]["episodes"] == 4
    with Session(engine) as db:
        for table, column in ((TeachingSessionRow, TeachingSessionRow.id),
                              (EpisodeRow, EpisodeRow.session_id),
                              (StepSampleRow, StepSampleRow.session_id)):  # fmt: skip
            assert db.scalar(select(func.count()).select_from(table).where(
                column.in_([sid, sid2]))) == 0  # fmt: skip
        assert db.scalar(select(func.count()).where(
            QuestionnaireAnswerRow.participant_id == p["id"])) == 0  # fmt: skip
        assert db.scalar(select(func.count()).where(StudyRunRow.participant_id == p["id"])) == 0
    manifest = manifest_of(io.BytesIO(httpx.get(
        f"{server.url}/api/studies/{study['id']}/export", headers=AUTH).content))  # fmt: skip
    assert manifest["removed_participants"][0]["label"] == "P01"
    assert manifest["row_counts"]["episodes"] == 0
    assert c.get("/api/participant").status_code == 404
    # With nothing running the study can be deleted.
    r = httpx.delete(f"{server.url}/api/studies/{study['id']}", headers=AUTH)
    assert r.status_code == 200
    assert httpx.get(f"{server.url}/api/studies/{study['id']}", headers=AUTH).status_code == 404


def test_withdrawal_mid_condition_removes_every_row(server, engine):
    study = create(server, "withdraw")
    p = invite(server, study["id"])[0]
    c = pclient(server, p["token"])
    c.post("/api/participant/consent", json={"agree": True})
    sid = c.post("/api/participant/start").json()["session_id"]
    run_episodes(server, sid, p["token"], 1)
    assert c.post("/api/participant/withdraw", json={"confirm": False}).status_code == 422
    r = c.post("/api/participant/withdraw", json={"confirm": True})
    assert r.status_code == 200 and r.json()["rows_removed"]["teaching_sessions"] == 1
    assert server.app.state.manager.get(sid) is None, "the live session was stopped"
    time.sleep(0.4)  # anything still queued by the writer would land now
    with Session(engine) as db:
        assert db.get(TeachingSessionRow, sid) is None
        assert db.scalar(select(func.count()).where(EpisodeRow.session_id == sid)) == 0
        assert db.scalar(select(func.count()).where(StepSampleRow.session_id == sid)) == 0
        assert db.get(ParticipantRow, p["id"]) is None
    assert c.get("/api/participant").status_code == 404
    assert c.post("/api/participant/withdraw", json={"confirm": True}).status_code == 404
