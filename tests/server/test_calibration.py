"""Delay calibration over a real server: run it in a study's practice (real websocket, REST),
find it stored, and find its estimate in the credit of the participant's next session; the same
for a free session through ``calibration_id``; the default window where nothing was calibrated.

Expected credit weights are computed here from the normal CDF (math.erf), not by the code.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session
from websockets.sync.client import connect

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage import studies as st
from coachlab.storage.db import open_engine
from coachlab.storage.export import manifest_of, read_table, verify
from coachlab.storage.models import DelayCalibrationRow

ADMIN = "calibration-admin"
DOCS = (Path(__file__).parents[2] / "docs" / "studies.md").read_text()
AUTH = {"Authorization": f"Bearer {ADMIN}"}
STUDY = {
    "name": "calibrated",
    "consent": "ok",
    "practice": {"episodes": 1, "params": {"max_steps": 10}, "countdown": 0,
                 "calibration": {"trials": 7}},
    "conditions": [
        {"name": "coach", "agent": "coach", "episodes": 1, "params": {"max_steps": 10}},
        {"name": "fixed", "agent": "coach", "episodes": 1,
         "params": {"max_steps": 10, "credit_low": 0.1, "credit_high": 0.3}},
    ],
    "counterbalance": "fixed",
}  # fmt: skip
#: Reaction delays of the 7 trials [ms]: 5 usable, one anticipation (50 ms), one miss (None).
DELAYS_MS = [310.0, 290.0, 330.0, 300.0, 270.0, 50.0, None]
# Used: 270 290 300 310 330 ms -> median 0.300 s; |dev| 30 10 0 10 30 -> MAD 10 ms -> spread
# 1.4826 x 0.010 = 0.014826 s; the outlier limit 3 x max(0.0148, 0.02) = 60 ms rejects none.
MEDIAN, SPREAD = 0.300, 0.014826


def _phi(z: float) -> float:
    return 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))


def hand_weights(median: float, sd: float, dt: float = 0.02) -> list[float]:
    """Normal N(median, sd) mass per step bin [k dt - dt/2, k dt + dt/2], k = 0 ... (m + 3 sd)."""
    n = round((median + 3 * sd) / dt) + 1
    edges = [0.0] + [(k + 0.5) * dt for k in range(n)]
    mass = [
        _phi((b - median) / sd) - _phi((a - median) / sd)
        for a, b in zip(edges[:-1], edges[1:], strict=True)
    ]
    return [m / sum(mass) for m in mass]


def trials_for(schedule: list[float], first_frame: int) -> list[dict]:
    """The page's stamps: a stimulus drawn 4 ms after its foreperiod, the press after it."""
    out, t, frame = [], 1000.0, first_frame
    for i, (fp, d) in enumerate(zip(schedule, DELAYS_MS, strict=True)):
        shown = t + fp + 4.0
        press = None if d is None else shown + d
        out.append(
            {
                "i_trial": i,
                "start_time": t,
                "shown_time": shown,
                "press_time": press,
                "shown_frame": frame,
                "press_frame": None if d is None else frame + 18,
            }
        )
        t += fp + 2000.0
        frame += 200
    return out  # fmt: skip


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    settings = Settings(
        port=0,
        data_dir=tmp_path_factory.mktemp("data"),
        viser=False,
        admin_token=ADMIN,
        free_sessions="on",
    )
    with ServerThread(settings) as srv:
        yield srv


def credit_of(server, session_id: str) -> tuple[float, ...]:
    live = server.app.state.manager.get(session_id)
    weights = live.session._coach.config.credit.weights
    # The window, then 128 zero taps of room to count it back from the shown frame (a session's
    # SHOWN_LAG_STEPS, credit_at_shown_frame).
    assert weights[-128:] == (0.0,) * 128
    return weights[:-128]


def finish_practice(server, sid: str, token: str) -> int:
    """Over the websocket: read states, press Space (resume) once, wait for the episode's end."""
    headers = {"X-Participant-Token": token}
    with connect(f"{server.ws_url}/ws/teach/{sid}", additional_headers=headers) as ws:
        hello = json.loads(ws.recv(timeout=5))
        assert hello["type"] == "hello"
        first_frame = None
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            msg = json.loads(ws.recv(timeout=5))
            if msg["type"] == "state" and first_frame is None:
                first_frame = msg["frame_id"]
                ws.send(json.dumps({"type": "control", "action": "resume"}))
            if msg["type"] == "episode_end":
                return first_frame or 0
    raise AssertionError("the practice episode did not end")


def test_study_calibration_is_stored_and_credits_the_next_session(server):
    r = httpx.post(server.url + "/api/studies", json=STUDY, headers=AUTH)
    assert r.status_code == 201, r.text
    study_id = r.json()["id"]
    r = httpx.post(f"{server.url}/api/studies/{study_id}/participants", json={"n": 1}, headers=AUTH)
    p = r.json()["participants"][0]
    c = httpx.Client(base_url=server.url, headers={"X-Participant-Token": p["token"]}, timeout=10)
    c.post("/api/participant/consent", json={"agree": True}).raise_for_status()
    state = c.get("/api/participant").json()
    assert state["teaching"]["calibration"] == {"n_trials": 7, "is_required": True,
                                                "status": "needed"}  # fmt: skip
    sid = c.post("/api/participant/start").json()["session_id"]
    first_frame = finish_practice(server, sid, p["token"])
    # The practice's episodes are done, but the reaction test is required first.
    r = c.post("/api/participant/advance", json={})
    assert r.status_code == 409 and "reaction test" in r.text

    # A study session's REST is its researchers': the participant has /api/participant/....
    assert c.post(f"/api/sessions/{sid}/calibration", json={}).status_code == 404
    r = httpx.post(f"{server.url}/api/sessions/{sid}/calibration", json={}, headers=AUTH)
    assert r.status_code == 409
    plan = c.post("/api/participant/calibration", json={})
    assert plan.status_code == 201, plan.text
    plan = plan.json()
    assert plan["status"] == "pending" and plan["n_trials"] == 7
    assert all(1000 <= fp <= 3000 for fp in plan["foreperiods_ms"])
    trials = trials_for(plan["foreperiods_ms"], first_frame)
    body = {"calibration_id": plan["calibration_id"], "trials": trials, "frame_ms": 16.7}
    result = c.put("/api/participant/calibration", json=body)
    assert result.status_code == 200, result.text
    result = result.json()
    assert result["status"] == "done"
    assert result["median_s"] == pytest.approx(MEDIAN, abs=1e-9)
    assert result["spread_s"] == pytest.approx(SPREAD, abs=1e-9)
    assert (result["n_used"], result["n_anticipations"], result["n_misses"]) == (5, 1, 1)
    # The spread is below the 20 ms floor, so the credit is N(0.300, 0.020): taps 0 ... 18.
    expected = hand_weights(MEDIAN, 0.02)
    assert len(result["credit_weights"]) == 19
    assert result["credit_weights"] == pytest.approx(expected, abs=1e-9)
    # Completed once: a second upload is refused.
    assert c.put("/api/participant/calibration", json=body).status_code == 409

    engine = open_engine(server.settings.resolved_database_url())
    with Session(engine) as db:
        row = db.scalars(select(DelayCalibrationRow)).one()
    engine.dispose()
    assert (row.participant_id, row.study_id, row.session_id) == (p["id"], study_id, sid)
    assert [t["verdict"] for t in row.trials] == ["used"] * 5 + ["anticipation", "miss"]
    assert [t["delay_s"] for t in row.trials][:5] == pytest.approx([0.31, 0.29, 0.33, 0.30, 0.27])
    assert row.frame_ms == 16.7 and row.median_s == pytest.approx(MEDIAN)

    assert c.get("/api/participant").json()["teaching"]["calibration"]["status"] == "done"
    dash = httpx.get(f"{server.url}/api/studies/{study_id}/dashboard", headers=AUTH).json()
    shown = dash["participants"][0]["calibration"]
    assert shown["status"] == "done" and shown["median_s"] == pytest.approx(MEDIAN)
    assert (shown["n_used"], shown["n_trials"]) == (5, 7)
    c.post("/api/participant/advance", json={}).raise_for_status()
    nxt = c.post("/api/participant/start").json()["session_id"]
    config = httpx.get(f"{server.url}/api/sessions/{nxt}", headers=AUTH).json()["config"]
    assert config["delay_median"] == pytest.approx(MEDIAN)
    assert config["delay_spread"] == pytest.approx(SPREAD)
    assert config["calibration_id"] == plan["calibration_id"]
    assert credit_of(server, nxt) == pytest.approx(expected, abs=1e-9)
    # The second condition sets its own window: the calibration leaves it alone.
    finish_practice(server, nxt, p["token"])
    c.post("/api/participant/advance", json={}).raise_for_status()
    fixed = c.post("/api/participant/start").json()["session_id"]
    fixed_config = httpx.get(f"{server.url}/api/sessions/{fixed}", headers=AUTH).json()["config"]
    assert fixed_config["delay_median"] is None
    assert credit_of(server, fixed) == pytest.approx([0.0] * 5 + [1 / 11] * 11)
    check_export(server, study_id, plan, trials)
    # Withdrawing deletes the participant's calibrations with the rest of their rows.
    c.post("/api/participant/withdraw", json={"confirm": True}).raise_for_status()
    engine = open_engine(server.settings.resolved_database_url())
    with Session(engine) as db:
        query = select(DelayCalibrationRow).where(DelayCalibrationRow.participant_id == p["id"])
        assert db.scalars(query).all() == []
    engine.dispose()


def check_export(server, study_id: str, plan: dict, trials: list[dict]) -> None:
    """calibrations, calibration_trials and the summary's delay columns, against the upload."""
    r = httpx.get(f"{server.url}/api/studies/{study_id}/export", headers=AUTH)
    assert r.status_code == 200
    zf = io.BytesIO(r.content)
    assert verify(zf) == []
    manifest = manifest_of(zf)
    assert {"calibrations.csv", "calibration_trials.csv"} <= set(manifest["files"])
    assert set(manifest["file_descriptions"]) == set(manifest["files"])
    for name in ("calibrations", "calibration_trials", "delay_median_s", "delay_spread_s"):
        assert f"`{name}`" in DOCS, name
    (row,) = _csv(zf, "calibrations.csv")
    assert row["participant_label"] == "P01" and row["status"] == "done"
    assert float(row["median_s"]) == pytest.approx(MEDIAN)
    assert float(row["spread_s"]) == pytest.approx(SPREAD)
    assert (row["n_trials"], row["n_used"], row["n_anticipations"], row["n_misses"],
            row["n_outliers"]) == ("7", "5", "1", "1", "0")  # fmt: skip
    assert row["method"] == "median-mad-v1" and float(row["frame_ms"]) == 16.7
    rows = _csv(zf, "calibration_trials.csv")
    assert [int(t["i_trial"]) for t in rows] == list(range(7))
    for got, sent, fp, d in zip(rows, trials, plan["foreperiods_ms"], DELAYS_MS, strict=True):
        assert got["calibration_id"] == plan["calibration_id"]
        assert float(got["foreperiod_ms"]) == fp
        assert float(got["shown_time"]) == sent["shown_time"]
        if d is None:
            assert got["press_time"] == "" and got["delay_s"] == "" and got["verdict"] == "miss"
        else:
            assert float(got["delay_s"]) == pytest.approx(d / 1000)
    summary = {x["condition"]: x for x in _csv(zf, "summary.csv")}
    assert float(summary["coach"]["delay_median_s"]) == pytest.approx(MEDIAN)
    assert summary["coach"]["calibration_id"] == plan["calibration_id"]
    assert summary["fixed"]["delay_median_s"] == "" and summary["fixed"]["calibration_id"] == ""


def _csv(zf: io.BytesIO, name: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(read_table(zf, name).decode())))


def test_free_session_calibration_and_the_default(server):
    plain = httpx.post(server.url + "/api/sessions", json={}).json()["session_id"]
    # Uncalibrated: the paper's uniform 0.2-0.6 s window, steps 10 ... 30 at 50 Hz.
    assert credit_of(server, plain) == pytest.approx([0.0] * 10 + [1 / 21] * 21)
    r = httpx.post(f"{server.url}/api/sessions/{plain}/calibration", json={"n_trials": 7})
    assert r.status_code == 201, r.text
    plan = r.json()
    body = {"calibration_id": plan["calibration_id"], "trials": trials_for(
        plan["foreperiods_ms"], 0)}  # fmt: skip
    assert (
        httpx.put(f"{server.url}/api/sessions/{plain}/calibration", json=body).json()["status"]
        == "done"
    )
    made = httpx.post(server.url + "/api/sessions", json={"calibration_id": plan["calibration_id"]})
    assert made.status_code == 201, made.text
    assert credit_of(server, made.json()["session_id"]) == pytest.approx(
        hand_weights(MEDIAN, 0.02), abs=1e-9
    )
    # Both sessions' zips carry the calibration: the one that ran it, the one whose credit used it.
    for sid in (plain, made.json()["session_id"]):
        r = httpx.get(f"{server.url}/api/sessions/{sid}/export", headers=AUTH)
        assert r.status_code == 200, r.text
        zf = io.BytesIO(r.content)
        assert verify(zf) == []
        (row,) = _csv(zf, "calibrations.csv")
        assert row["id"] == plan["calibration_id"] and row["session_id"] == plain
        assert float(row["median_s"]) == pytest.approx(MEDIAN)
        assert len(_csv(zf, "calibration_trials.csv")) == 7
    other = httpx.post(server.url + "/api/sessions", json={}).json()["session_id"]
    r = httpx.get(f"{server.url}/api/sessions/{other}/export", headers=AUTH)
    assert _csv(io.BytesIO(r.content), "calibrations.csv") == []
    bad = httpx.post(server.url + "/api/sessions", json={"calibration_id": "nope"})
    assert bad.status_code == 422


def test_bad_uploads_are_refused(server):
    sid = httpx.post(server.url + "/api/sessions", json={}).json()["session_id"]
    plan = httpx.post(f"{server.url}/api/sessions/{sid}/calibration", json={"n_trials": 7}).json()
    trials = trials_for(plan["foreperiods_ms"], 0)
    early = [dict(t) for t in trials]
    early[0]["shown_time"] = early[0]["start_time"] + 10.0  # before its foreperiod
    url = f"{server.url}/api/sessions/{sid}/calibration"
    assert httpx.put(url, json={"calibration_id": plan["calibration_id"],
                                "trials": early}).status_code == 422  # fmt: skip
    assert httpx.put(url, json={"calibration_id": plan["calibration_id"],
                                "trials": trials[:3]}).status_code == 422  # fmt: skip
    assert httpx.put(url, json={"calibration_id": "x" * 32, "trials": trials}).status_code == 404
    assert httpx.post(url, json={"n_trials": 2}).status_code == 422


def test_study_yaml_configures_the_calibration():
    text = """
name: yaml-calibration
consent: ok
practice:
  episodes: 1
  calibration: {trials: 15, apply: false}
conditions:
  - {name: a, episodes: 1}
"""
    d = st.load_definition_text(text, source="study.yaml")
    assert d.practice is not None and d.practice.calibration is not None
    assert (d.practice.calibration.trials, d.practice.calibration.apply) == (15, False)
    assert d.practice.calibration.is_required
    assert st.load_definition_text(text.replace("  calibration: {trials: 15, apply: false}\n",
                                                "")).practice.calibration is None  # fmt: skip
    with pytest.raises(st.DefinitionError, match=r"practice\.calibration\.trials \(line 6\)"):
        st.load_definition_text(text.replace("trials: 15", "trials: 2"), source="study.yaml")
    with pytest.raises(st.DefinitionError, match="calibration_id"):
        st.load_definition_text(
            text.replace(
                "{name: a, episodes: 1}", "{name: a, episodes: 1, params: {calibration_id: x}}"
            )
        )
