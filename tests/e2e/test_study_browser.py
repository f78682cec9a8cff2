"""A whole study in Debian's Chromium: consent, two conditions taught with keys, questionnaires.

The export is then checked row by row against what the browser did and what the database holds;
a reload mid-condition resumes the same session; withdrawing from the page deletes every row.
"""

from __future__ import annotations

import io
import json
import time
import zipfile

import httpx
import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.db import open_engine
from coachlab.storage.export import manifest_of, verify
from coachlab.storage.models import EpisodeRow, FeedbackEventRow, ParticipantRow, TeachingSessionRow

pytestmark = pytest.mark.browser

ADMIN = "browser-admin-token"
AUTH = {"Authorization": f"Bearer {ADMIN}"}
STUDY = {
    "name": "browser-study",
    "consent": "Teach a cart-pole for a minute.",
    "counterbalance": "balanced",
    "conditions": [
        {"name": "coach", "agent": "coach", "episodes": 2, "params": {"max_steps": 60}},
        {"name": "simultaneous", "agent": "simultaneous", "episodes": 2,
         "params": {"max_steps": 60}},
    ],
    "questionnaires": [
        {"name": "tlx", "kind": "nasa_tlx"},
        {"name": "final", "kind": "custom", "when": "end", "items": [
            {"id": "liked", "text": "I liked teaching the robot", "type": "likert", "scale": 5},
            {"id": "comment", "text": "Comments", "type": "text", "is_required": False}]},
    ],
    "completion_code": "C0DE42",
}  # fmt: skip
for _c in STUDY["conditions"]:
    _c["countdown"] = 1


@pytest.fixture
def server(tmp_path):
    settings = Settings(port=0, data_dir=tmp_path, viser=False, admin_token=ADMIN)
    with ServerThread(settings) as srv:
        yield srv


def make_study(srv) -> tuple[str, list[dict]]:
    r = httpx.post(srv.url + "/api/studies", json=STUDY, headers=AUTH)
    assert r.status_code == 201, r.text
    study_id = r.json()["id"]
    r = httpx.post(f"{srv.url}/api/studies/{study_id}/participants", json={"n": 2}, headers=AUTH)
    return study_id, r.json()["participants"]


def press_space_when_ready(page) -> None:
    """Wait for the Ready overlay, press Space and wait until the episode runs."""
    page.wait_for_selector("#overlay[data-kind=ready]:not([hidden])", timeout=10_000)
    page.keyboard.press("Space")
    page.wait_for_function("window.coachlab.state() && !window.coachlab.state().paused",
                           timeout=10_000)  # fmt: skip


def teach_condition(page, presses: list[str], reload_midway: bool = False) -> str:
    """On the flow page of a condition: start, press keys, continue; returns the session id."""
    page.click("#start")
    page.wait_for_url("**/study/teach/*")
    session_id = page.url.rsplit("/", 1)[1]
    assert page.is_hidden("#modesel") and page.is_hidden("#end"), "no mode/end controls in studies"
    assert page.is_hidden("#pause") and page.is_hidden("#reset"), "no Pause/Restart in studies"
    if reload_midway:
        page.reload()
        assert page.url.rsplit("/", 1)[1] == session_id
    press_space_when_ready(page)
    for key in presses:
        page.keyboard.down(key)
        time.sleep(0.06)
        page.keyboard.up(key)
        time.sleep(0.06)
    deadline = time.monotonic() + 20
    while page.is_hidden("#studynext") and time.monotonic() < deadline:
        if page.is_visible("#overlay[data-kind=ready]"):
            page.keyboard.press("Space")
        time.sleep(0.2)
    page.click("#studynext")
    page.wait_for_url("**/study")
    return session_id


def fill_tlx(page, values: dict[str, int]) -> None:
    page.wait_for_selector("#qform input[type=range]")
    for item, value in values.items():
        page.eval_on_selector(
            f"#q_{item}",
            "(el, v) => { el.value = v; el.dispatchEvent(new Event('input')); }",
            value,
        )
    page.click("#qform button[type=submit]")


def test_participant_flow_in_the_browser_and_export_row_by_row(browser, server):
    study_id, (p1, p2) = make_study(server)
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(p1["link"])
    page.wait_for_selector("#agree")
    assert "Teach a cart-pole" in page.inner_text(".consent")
    assert page.is_disabled("#next")
    page.check("#agree")
    page.click("#next")
    page.wait_for_selector("#start")
    assert "Part 1 of 2" in page.inner_text("#content")
    # Reload on the flow page resumes the same step.
    page.reload()
    page.wait_for_selector("#start")
    presses_1 = ["ArrowRight", "ArrowLeft", "ArrowRight"]
    sid1 = teach_condition(page, presses_1, reload_midway=True)
    tlx_1 = {"mental": 40, "physical": 5, "temporal": 25, "performance": 30, "effort": 55,
             "frustration": 20}  # fmt: skip
    # Submitting with a slider untouched is caught on the page.
    page.wait_for_selector("#qform")
    page.click("#qform button[type=submit]")
    assert "Please answer" in page.inner_text("#message")
    assert page.locator("fieldset.item.missing").count() == 6
    fill_tlx(page, tlx_1)
    page.wait_for_selector("#start")
    assert "Part 2 of 2" in page.inner_text("#content")
    presses_2 = ["ArrowLeft", "ArrowLeft"]
    sid2 = teach_condition(page, presses_2)
    tlx_2 = {k: v + 5 for k, v in tlx_1.items()}
    fill_tlx(page, tlx_2)
    page.wait_for_selector("input[name=q_liked]")
    page.check("input[name=q_liked][value='4']")
    page.fill("#q_comment", "fun, but the pole is fast")
    page.click("#qform button[type=submit]")
    page.wait_for_selector("#code")
    assert page.inner_text("#code") == "C0DE42"
    assert not errors, errors

    # The dashboard page shows the participant.
    admin = browser.new_page()
    admin.goto(f"{server.url}/admin/studies/{study_id}")
    assert "/admin/login?next=" in admin.url, "no login: redirected to the login page"
    admin.fill("#token", ADMIN)
    admin.click("button[type=submit]")
    admin.wait_for_url(f"**/admin/studies/{study_id}")
    admin.wait_for_function("window.coachlabStudy.polls() > 0")
    row = admin.inner_text(f"tr[data-id='{p1['id']}']")
    assert "P01" in row and "completed" in row and "coach → simultaneous" in row
    admin.wait_for_function("document.getElementById('plot').naturalWidth > 0")

    # Export, checked row by row.
    r = httpx.get(f"{server.url}/api/studies/{study_id}/export", headers=AUTH)
    blob = r.content
    assert verify(io.BytesIO(blob)) == []
    zf = zipfile.ZipFile(io.BytesIO(blob))
    rows = {
        name.split("/")[-1][: -len(".jsonl")]: [
            json.loads(line) for line in zf.read(name).splitlines()
        ]
        for name in zf.namelist()
        if name.endswith(".jsonl")
    }
    manifest = manifest_of(io.BytesIO(blob))
    assert {name.split("/")[0] for name in zf.namelist()} == {manifest["folder"]}
    assert manifest["row_counts"] == {k: len(v) for k, v in rows.items()}
    sessions = {s["id"]: s for s in rows["sessions"]}
    assert set(sessions) == {sid1, sid2}
    assert (sessions[sid1]["condition"], sessions[sid2]["condition"]) == ("coach", "simultaneous")
    assert {s["participant_id"] for s in sessions.values()} == {p1["id"]}
    assert {s["agent"] for s in sessions.values()} == {"coach", "simultaneous"}
    assert manifest["seeds"]["sessions"] == {sid: sessions[sid]["seed"] for sid in sessions}
    runs = {r["session_id"]: r for r in rows["runs"]}
    assert runs[sid1]["position"] == 0 and runs[sid2]["position"] == 1
    assert all(r["status"] == "done" for r in runs.values())
    for sid, presses in ((sid1, presses_1), (sid2, presses_2)):
        downs = [
            f for f in rows["feedback_events"] if f["session_id"] == sid and f["kind"] == "down"
        ]
        assert [f["key"] for f in downs] == presses
        assert all(f["client_time"] is not None for f in downs)
        episodes = [e for e in rows["episodes"] if e["session_id"] == sid]
        assert [e["i_episode"] for e in episodes] == [0, 1]
    answers = {}
    for a in rows["questionnaire_answers"]:
        answers.setdefault(a["response_id"], {})[a["item"]] = a["value"]
    responses = rows["questionnaire_responses"]
    assert [(x["questionnaire"], x["condition"]) for x in responses] == [
        ("tlx", "coach"), ("tlx", "simultaneous"), ("final", None)]  # fmt: skip
    assert answers[responses[0]["id"]] == {k: float(v) for k, v in tlx_1.items()}
    assert answers[responses[1]["id"]] == {k: float(v) for k, v in tlx_2.items()}
    assert answers[responses[2]["id"]] == {"liked": 4, "comment": "fun, but the pole is fast"}
    assert responses[0]["score"] == pytest.approx(sum(tlx_1.values()) / 6)
    assignments = {a["participant_label"]: a for a in rows["assignments"]}
    assert assignments["P01"]["order"] == ["coach", "simultaneous"]
    assert assignments["P02"]["order"] == ["simultaneous", "coach"]
    # ...and against the database itself.
    engine = open_engine(server.settings.resolved_database_url())
    with Session(engine) as db:
        for sid in (sid1, sid2):
            n_db = db.scalar(select(func.count()).where(FeedbackEventRow.session_id == sid))
            n_zip = sum(1 for f in rows["feedback_events"] if f["session_id"] == sid)
            assert n_db == n_zip
            costs_db = list(db.scalars(select(EpisodeRow.cost).where(
                EpisodeRow.session_id == sid).order_by(EpisodeRow.i_episode)))  # fmt: skip
            assert costs_db == [e["cost"] for e in rows["episodes"] if e["session_id"] == sid]
    engine.dispose()


def test_withdraw_from_the_page_removes_every_row(browser, server):
    study_id, (p1, _) = make_study(server)
    page = browser.new_page()
    page.on("dialog", lambda d: d.accept())
    page.goto(p1["link"])
    page.check("#agree")
    page.click("#next")
    page.click("#start")
    page.wait_for_url("**/study/teach/*")
    press_space_when_ready(page)
    sid = page.url.rsplit("/", 1)[1]
    page.keyboard.down("ArrowRight")
    page.keyboard.up("ArrowRight")
    time.sleep(0.5)
    page.goto(f"{server.url}/study")  # the cookie alone carries the participant
    page.wait_for_selector("#start")
    page.click("#withdraw")
    page.wait_for_selector("#withdrawn")
    engine = open_engine(server.settings.resolved_database_url())
    time.sleep(0.4)
    with Session(engine) as db:
        assert db.get(TeachingSessionRow, sid) is None
        assert db.scalar(select(func.count()).where(FeedbackEventRow.session_id == sid)) == 0
        assert db.get(ParticipantRow, p1["id"]) is None
    engine.dispose()
    page.goto(p1["link"])
    page.wait_for_selector(".fatal")
    assert "not valid" in page.inner_text(".fatal")
