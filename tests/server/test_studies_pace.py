"""Human pace, the fair clock and the recruitment-platform link, over real HTTP and websockets."""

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
from websockets.sync.client import connect

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.db import open_engine
from coachlab.storage.export import read_table
from coachlab.storage.models import (
    ControlEventRow,
    EpisodeRow,
    FeedbackEventRow,
    ParticipantRow,
    StudyRunRow,
)
from coachlab.teaching.events import KeyDown, KeyUp, Tick
from coachlab.teaching.session import SessionConfig, TeachingSession

ADMIN = "pace-admin-token"
AUTH = {"Authorization": f"Bearer {ADMIN}"}
DT = 0.02  # cart-pole step [s] (sims/cartpole.py)
#: A 1.2 s budget = 60 steps of 0.02 s.
BUDGET_MIN = 0.02
BUDGET_STEPS = 60


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    settings = Settings(port=0, data_dir=data, viser=False, admin_token=ADMIN)
    srv = ServerThread(settings).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def engine(server):
    return open_engine(server.settings.resolved_database_url())


def create(server, body: dict) -> str:
    r = httpx.post(server.url + "/api/studies", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()["id"]


class Teacher:
    """A participant's websocket: reads states, sends keys and the Space (resume) control."""

    def __init__(self, server, sid: str, token: str) -> None:
        self.ws = connect(f"{server.ws_url}/ws/teach/{sid}",
                          additional_headers={"X-Participant-Token": token})  # fmt: skip
        self.last: dict = {}
        self.errors: list[dict] = []
        self.acks: list[dict] = []

    def next(self, kind: str, cond=lambda m: True, timeout: float = 10) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = json.loads(self.ws.recv(timeout=timeout))
            if msg["type"] == "state":
                self.last = msg
            elif msg["type"] == "error":
                self.errors.append(msg)
            elif msg["type"] == "feedback_ack":
                self.acks.append(msg)
            if msg["type"] == kind and cond(msg):
                return msg
        raise AssertionError(f"no {kind} within {timeout} s")

    def send(self, **msg) -> None:
        self.ws.send(json.dumps(msg))

    def close(self) -> None:
        self.ws.close()


def participant(server, study_id: str) -> tuple[httpx.Client, dict]:
    p = httpx.post(f"{server.url}/api/studies/{study_id}/participants", json={"n": 1},
                   headers=AUTH).json()["participants"][0]  # fmt: skip
    c = httpx.Client(base_url=server.url, headers={"X-Participant-Token": p["token"]}, timeout=10)
    assert c.post("/api/participant/consent", json={"agree": True}).status_code == 200
    return c, p


def test_ready_gate_fair_clock_and_budget_marker(server, engine):
    study_id = create(server, {
        "name": "clock", "consent": "ok",
        "conditions": [{"name": "timed", "agent": "coach", "minutes": BUDGET_MIN,
                        "params": {"max_steps": 25}, "label": "Robot A"}],
    })  # fmt: skip
    c, p = participant(server, study_id)
    sid = c.post("/api/participant/start").json()["session_id"]
    t = Teacher(server, sid, p["token"])
    hello = t.next("hello")
    state = t.next("state")
    assert state["paused"] and state["frame_id"] == 0, "it waits for Space"
    assert hello["agent"] == "" and state["phase"] == "", "the page's messages are blinded"
    # Pause and Restart are refused in studies; keys before the start are not applied.
    t.send(type="control", action="pause")
    t.send(type="control", action="reset")
    t.send(type="key", key="ArrowLeft", action="down")
    ack = t.next("feedback_ack")
    assert ack["applied"] is False and ack["reason"] == "paused"
    t.send(type="key", key="ArrowLeft", action="up")
    t.next("feedback_ack", lambda m: m["action"] == "up")
    assert [e["code"] for e in t.errors] == ["forbidden", "forbidden"]
    # Space (resume) starts the episode; at its end the session waits again.
    t.send(type="control", action="resume")
    t.next("episode_end")
    waiting = t.next("state", lambda m: m["paused"])
    teaching = c.get("/api/participant").json()["teaching"]
    assert teaching["state"] == "ready" and teaching["label"] == "Robot A"
    assert teaching["running_s"] == pytest.approx(waiting["frame_id"] * DT)
    # The dashboard: presses (1 down + 1 up = 1 press), running time against the budget.
    dash = httpx.get(f"{server.url}/api/studies/{study_id}/dashboard", headers=AUTH).json()
    me = dash["participants"][0]
    assert me["live"]["n_presses"] == 1 and me["live"]["pace"] == "ready"
    assert me["live"]["running_s"] == pytest.approx(waiting["frame_id"] * DT)
    assert me["live"]["budget_s"] == pytest.approx(BUDGET_STEPS * DT)
    assert 0 <= me["time_in_step_s"] < 60 and dash["server_time"] - me["last_seen"] < 60
    # Mid-episode the participant leaves (disconnects): the clock stops with them.
    t.send(type="control", action="resume")
    t.next("state", lambda m: not m["paused"] and m["frame_id"] > waiting["frame_id"] + 3)
    t.close()
    time.sleep(0.2)
    before = c.get("/api/participant").json()["teaching"]["running_s"]
    time.sleep(0.6)  # more than the 0.5 s left in the budget
    after = c.get("/api/participant").json()["teaching"]
    assert after["running_s"] == before < BUDGET_STEPS * DT
    assert not after["is_complete"]
    # Back again: it waits for Space, then runs to the budget and stops there for good.
    t = Teacher(server, sid, p["token"])
    assert t.next("state")["paused"]
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        teaching = c.get("/api/participant").json()["teaching"]
        if teaching["is_complete"]:
            break
        t.send(type="control", action="resume")
        time.sleep(0.3)
    assert teaching["is_complete"] and teaching["is_budget_reached"]
    assert teaching["running_s"] == pytest.approx(BUDGET_STEPS * DT)
    t.send(type="control", action="resume")
    stopped = t.next("state", lambda m: m["frame_id"] == BUDGET_STEPS)
    assert stopped["paused"]
    t.next("error", lambda m: m["code"] == "forbidden")
    t.close()
    assert c.post("/api/participant/advance", json={}).json()["step"]["kind"] == "done"
    with Session(engine) as db:
        run = db.scalar(select(StudyRunRow).where(StudyRunRow.session_id == sid))
        ends = list(db.scalars(select(EpisodeRow.frame_id).where(EpisodeRow.session_id == sid)
                               .order_by(EpisodeRow.i_episode)))  # fmt: skip
        marks = list(db.scalars(select(ControlEventRow).where(
            ControlEventRow.session_id == sid, ControlEventRow.value == '"budget"')))  # fmt: skip
        early = db.scalar(select(FeedbackEventRow).where(FeedbackEventRow.session_id == sid,
                          FeedbackEventRow.kind == "down"))  # fmt: skip
    assert early.is_applied is False and early.reason == "paused"
    assert run.budget_frame_id == BUDGET_STEPS and run.running_s == pytest.approx(1.2)
    # The episode and step at the budget follow from the logged episode ends.
    done_before = [f for f in ends if f <= BUDGET_STEPS]
    assert run.budget_i_episode == len(done_before)
    assert run.budget_step == BUDGET_STEPS - (done_before[-1] if done_before else 0)
    assert [(m.frame_id, m.action, m.source) for m in marks] == [(BUDGET_STEPS, "pause", "server")]
    # ... and the export carries the marker.
    blob = httpx.get(f"{server.url}/api/studies/{study_id}/export", headers=AUTH).content
    runs = list(csv.DictReader(io.StringIO(read_table(io.BytesIO(blob), "runs.csv").decode())))
    assert runs[0]["budget_frame_id"] == str(BUDGET_STEPS)
    assert runs[0]["budget_reached_at_iso"].endswith("+00:00")
    summary = list(csv.DictReader(io.StringIO(read_table(io.BytesIO(blob), "summary.csv")
                                              .decode())))  # fmt: skip
    assert summary[0]["is_budget_reached"] == "True" and summary[0]["condition_label"] == "Robot A"


def test_episodes_with_a_minimum_duration(server):
    study_id = create(server, {
        "name": "min-duration", "consent": "ok",
        "practice": {"episodes": 1, "min_minutes": BUDGET_MIN, "params": {"max_steps": 10},
                     "is_skippable": False},
        "conditions": [{"name": "a", "episodes": 1, "params": {"max_steps": 10}}],
    })  # fmt: skip
    c, p = participant(server, study_id)
    sid = c.post("/api/participant/start").json()["session_id"]
    t = Teacher(server, sid, p["token"])
    t.next("state")
    t.send(type="control", action="resume")
    t.next("episode_end")
    teaching = c.get("/api/participant").json()["teaching"]
    assert teaching["episodes_done"] == 1 and not teaching["is_complete"], "1 episode < 1.2 s"
    r = c.post("/api/participant/advance", json={})
    assert r.status_code == 409 and "more seconds" in r.json()["detail"]
    deadline = time.monotonic() + 15
    while not teaching["is_complete"] and time.monotonic() < deadline:
        t.send(type="control", action="resume")
        time.sleep(0.3)
        teaching = c.get("/api/participant").json()["teaching"]
    assert teaching["is_complete"] and teaching["running_s"] >= BUDGET_STEPS * DT
    assert teaching["episodes_done"] * 10 * DT >= BUDGET_STEPS * DT  # stopped at an episode end
    t.close()
    assert c.post("/api/participant/advance", json={}).json()["step"]["kind"] == "condition"


def doc_example(marker: str) -> str:
    """The first python block after ``marker`` in docs/studies.md."""
    text = (Path(__file__).parents[2] / "docs" / "studies.md").read_text()
    after = text[text.index(marker) :]
    start = after.index("```python\n") + len("```python\n")
    return after[start : after.index("```", start)]


def test_open_link_for_prolific(server, engine, tmp_path):
    study_id = create(server, {
        "name": "prolific", "title": "Teaching a robot", "consent": "ok",
        "conditions": [{"name": "only", "agent": "simultaneous", "episodes": 1,
                        "params": {"max_steps": 5}}],
        "recruitment": {"completion_url": "https://app.prolific.com/submissions/complete?cc={code}",
                        "per_participant_codes": True},
    })  # fmt: skip
    base = f"{server.url}/s/{study_id}"
    assert httpx.get(base).status_code == 422  # no participant id
    assert httpx.get(base + "?PROLIFIC_PID=a%20b").status_code == 422  # not an id
    ids = "?PROLIFIC_PID=5f0c1a2b3c4d5e6f7a8b9c0d&STUDY_ID=st123&SESSION_ID=se456"
    with httpx.Client() as browser:
        r = browser.get(base + ids, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/study"
        again = browser.get(base + ids, follow_redirects=False)  # a reload: resume
        assert again.status_code == 303
        state = browser.get(server.url + "/api/participant").json()
        assert state["study"] == {"title": "Teaching a robot", "description": ""}
        assert "prolific" not in json.dumps(state) and "simultaneous" not in json.dumps(state)
        # Another browser with the same Prolific id is refused.
        other = httpx.get(base + ids)
        assert other.status_code == 409 and "already taken part" in other.text
        c = httpx.Client(base_url=server.url, cookies=browser.cookies, timeout=10)
        c.post("/api/participant/consent", json={"agree": True})
        sid = c.post("/api/participant/start").json()["session_id"]
        cookie = browser.cookies.get("coachlab_participant")
        t = Teacher(server, sid, cookie)
        t.next("state")
        t.send(type="control", action="resume")
        t.next("episode_end")
        t.close()
        done = c.post("/api/participant/advance", json={}).json()
    with Session(engine) as db:
        rows = list(db.scalars(select(ParticipantRow).where(ParticipantRow.study_id == study_id)))
    assert len(rows) == 1
    row = rows[0]
    assert (row.external_id, row.external_study_id, row.external_session_id) == (
        "5f0c1a2b3c4d5e6f7a8b9c0d", "st123", "se456")  # fmt: skip
    assert len(row.completion_code) == 8
    assert done["step"]["kind"] == "done" and done["completion_code"] == row.completion_code
    assert done["completion_url"] == (
        f"https://app.prolific.com/submissions/complete?cc={row.completion_code}"
    )
    blob = httpx.get(f"{server.url}/api/studies/{study_id}/export", headers=AUTH).content
    assignments = read_table(io.BytesIO(blob), "assignments.csv").decode()
    assert "5f0c1a2b3c4d5e6f7a8b9c0d" in assignments and "st123" in assignments
    # The pandas example of docs/studies.md loads this export as documented.
    zip_path = tmp_path / "export.zip"
    zip_path.write_bytes(blob)
    scope = {"zip_path": zip_path}
    exec(doc_example("**Loading it with pandas**"), scope)  # noqa: S102 - our own docs
    summary = scope["summary"]
    assert list(summary["external_id"]) == ["5f0c1a2b3c4d5e6f7a8b9c0d"]
    assert list(summary["n_episodes"]) == [1] and list(summary["condition"]) == ["only"]
    with Session(engine) as db:
        cost = db.scalar(select(EpisodeRow.cost).where(EpisodeRow.session_id == sid))
    assert scope["wide"].loc[row.label, "only"] == pytest.approx(cost)
    assert set(scope["tables"]) >= {"summary", "episodes", "feedback_events", "assignments"}
    # Closed studies admit nobody.
    httpx.patch(f"{server.url}/api/studies/{study_id}", json={"status": "closed"}, headers=AUTH)
    assert httpx.get(base + "?PROLIFIC_PID=new").status_code == 403


def test_other_platforms_name_their_parameters(server, engine):
    study_id = create(server, {
        "name": "mturk", "consent": "ok", "conditions": [{"name": "a", "episodes": 1}],
        "recruitment": {"participant_param": "workerId", "study_param": "hitId",
                        "session_param": "assignmentId"},
    })  # fmt: skip
    r = httpx.get(f"{server.url}/s/{study_id}?workerId=W1&hitId=H1&assignmentId=A1",
                  follow_redirects=False)  # fmt: skip
    assert r.status_code == 303
    assert httpx.get(f"{server.url}/s/{study_id}?PROLIFIC_PID=W2").status_code == 422
    with Session(engine) as db:
        row = db.scalar(select(ParticipantRow).where(ParticipantRow.study_id == study_id))
    assert (row.external_id, row.external_study_id, row.external_session_id) == ("W1", "H1", "A1")
    # Without a recruitment section there is no open link.
    plain = create(server, {"name": "plain", "consent": "ok",
                            "conditions": [{"name": "a", "episodes": 1}]})  # fmt: skip
    assert httpx.get(f"{server.url}/s/{plain}?PROLIFIC_PID=x").status_code == 403
    assert httpx.get(f"{server.url}/s/{'0' * 32}?PROLIFIC_PID=x").status_code == 404


def test_keys_outside_a_running_episode_are_not_applied():
    session = TeachingSession(SessionConfig(max_episodes=1, max_steps=5))
    while not session.is_finished:
        session.handle(Tick())
    down, up = session.handle(KeyDown("ArrowLeft", 0.0, None, 0.0)) + session.handle(
        KeyUp("ArrowLeft", 0.0, None, 0.0))  # fmt: skip
    assert (down.is_applied, down.reason, up.is_applied, up.reason) == (
        False, "finished", False, "finished")  # fmt: skip
    teleop = TeachingSession(SessionConfig(max_episodes=1, max_steps=5, mode="teleop"))
    while not teleop.is_finished:
        teleop.handle(Tick())
    logged = teleop.handle(KeyDown("ArrowLeft", 0.0, None, 0.0))[0]
    assert (logged.is_applied, logged.reason) == (False, "finished")


def test_a_block_may_allow_pause_and_restart(server):
    study_id = create(server, {
        "name": "pausable", "consent": "ok",
        "conditions": [{"name": "a", "episodes": 1, "allow_pause": True,
                        "params": {"max_steps": 400}}],
    })  # fmt: skip
    c, p = participant(server, study_id)
    sid = c.post("/api/participant/start").json()["session_id"]
    t = Teacher(server, sid, p["token"])
    t.next("state")
    t.send(type="control", action="resume")
    t.next("state", lambda m: not m["paused"] and m["frame_id"] > 2)
    t.send(type="control", action="pause")
    paused = t.next("state", lambda m: m["paused"])
    assert c.get("/api/participant").json()["teaching"]["state"] == "paused"
    t.send(type="control", action="reset")
    t.send(type="control", action="resume")
    t.next("state", lambda m: not m["paused"] and m["frame_id"] > paused["frame_id"])
    t.send(type="control", action="speed", value=2)
    t.next("error", lambda m: m["code"] == "forbidden")
    assert [e["code"] for e in t.errors] == ["forbidden"], "only speed was refused"
    t.close()


def test_a_participant_cannot_learn_the_condition(server, engine):
    """Sequential's PS phase ignores keys: the participant's ack says only that it is inactive
    (the log keeps "ps_phase"), and the session REST, which names the agent, is researchers'."""
    study_id = create(server, {
        "name": "blind-seq", "consent": "ok",
        "conditions": [{"name": "s", "agent": "sequential", "episodes": 4, "label": "Robot B",
                        "params": {"max_steps": 10, "n_coach_episodes": 1}}],
    })  # fmt: skip
    c, p = participant(server, study_id)
    sid = c.post("/api/participant/start").json()["session_id"]
    assert c.get(f"/api/sessions/{sid}").status_code == 404
    r = httpx.get(f"{server.url}/api/sessions/{sid}", headers=AUTH)
    assert r.status_code == 200 and r.json()["agent"] == "sequential"
    t = Teacher(server, sid, p["token"])
    t.next("state")
    t.send(type="control", action="resume")
    t.next("episode_end")  # the one COACH episode; the next is policy search
    t.next("state", lambda m: m["paused"])
    t.send(type="control", action="resume")
    t.next("state", lambda m: not m["paused"])
    t.send(type="key", key="ArrowLeft", action="down")
    ack = t.next("feedback_ack")
    t.close()
    assert ack["applied"] is False and ack["reason"] == "inactive"
    time.sleep(0.6)  # the writer commits every 0.25 s
    with Session(engine) as db:
        logged = db.scalars(select(FeedbackEventRow.reason).where(
            FeedbackEventRow.session_id == sid, FeedbackEventRow.kind == "down")).all()  # fmt: skip
    assert list(logged) == ["ps_phase"]


def test_open_link_places_and_arrivals_per_address(tmp_path):
    """The open link admits max_participants (invites do not count), and one address may start
    only open_link_per_minute new participants per study and minute (a reload is not new)."""
    settings = Settings(port=0, data_dir=tmp_path, viser=False, admin_token=ADMIN,
                        open_link_per_minute=3)  # fmt: skip
    srv = ServerThread(settings).start()
    try:
        conditions = [{"name": "a", "episodes": 1}]
        full = create(srv, {"name": "places", "consent": "ok", "conditions": conditions,
                            "recruitment": {"max_participants": 2}})  # fmt: skip
        httpx.post(f"{srv.url}/api/studies/{full}/participants", json={"n": 1}, headers=AUTH)
        r = [httpx.get(f"{srv.url}/s/{full}?PROLIFIC_PID=P{i}") for i in range(3)]
        assert [x.status_code for x in r] == [303, 303, 409]
        assert "This study is full" in r[2].text
        busy = create(srv, {"name": "busy", "consent": "ok", "conditions": conditions,
                            "recruitment": {}})  # fmt: skip
        with httpx.Client() as browser:  # keeps its cookie: its reload resumes
            assert browser.get(f"{srv.url}/s/{busy}?PROLIFIC_PID=Q0").status_code == 303
            assert browser.get(f"{srv.url}/s/{busy}?PROLIFIC_PID=Q0").status_code == 303
        r = [httpx.get(f"{srv.url}/s/{busy}?PROLIFIC_PID=Q{i}") for i in (1, 2, 3)]
        assert [x.status_code for x in r] == [303, 303, 429]
        assert r[2].headers["retry-after"] == "60"
        with Session(open_engine(settings.resolved_database_url())) as db:
            n = db.scalar(select(func.count()).where(ParticipantRow.study_id == busy))
        assert n == 3
    finally:
        srv.stop()
