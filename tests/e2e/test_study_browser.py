"""A whole study in Debian's Chromium: consent, two conditions taught with keys, questionnaires.

The export is then checked row by row against what the browser did and what the database holds;
a reload mid-condition resumes the same session; withdrawing from the page deletes every row.
"""

from __future__ import annotations

import csv
import io
import json
import time
import zipfile

import httpx
import numpy as np
import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.db import open_engine
from coachlab.storage.export import manifest_of, read_table, verify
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
    admin.wait_for_function("window.coachlabStudy?.polls() > 0")  # (still on the login page?)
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


# --------------------------------------------------------------------------- Prolific, blinded

PROLIFIC_STUDY = {
    "name": "prolific-browser",
    "title": "Teaching a robot",
    "consent": "You agree to teach a robot for a few minutes.",
    "practice": {"episodes": 1, "params": {"max_steps": 30}, "countdown": 1, "view": "2d",
                 "is_skippable": False},
    "conditions": [
        {"name": "coach", "agent": "coach", "episodes": 1, "params": {"max_steps": 30},
         "label": "Robot A", "countdown": 1, "view": "2d", "show_cost_curve": False},
        {"name": "simultaneous", "agent": "simultaneous", "episodes": 1,
         "params": {"max_steps": 30}, "label": "Robot B", "countdown": 1, "view": "2d"},
    ],
    "questionnaires": [{"name": "tlx", "kind": "nasa_tlx"},
                       {"name": "sus", "kind": "sus", "when": "end"}],
    "recruitment": {"completion_url": "https://app.prolific.com/submissions/complete?cc={code}"},
    "completion_code": "CQ7X2K",
}  # fmt: skip
PID, STUDY_ID, SESSION_ID = "5f0c1a2b3c4d5e6f7a8b9c0d", "64ab12cd", "sess-9e8f"
#: Names a blinded participant page must not show (agents, tasks, phases, the study's name).
SECRET_WORDS = ("coach", "simultaneous", "sequential", "cartpole", "cart-pole", "phase",
                "prolific-browser", "viser", "dev settings", "save canvas")  # fmt: skip


def visible_text(page) -> str:
    return page.evaluate("document.body.innerText").lower()


def click_slider_at(page, item: str, fraction: float) -> None:
    box = page.locator(f"#q_{item}").bounding_box()
    page.mouse.click(box["x"] + fraction * box["width"], box["y"] + box["height"] / 2)


def test_prolific_flow_blinded_pages_sliders_and_redirect(browser, server, tmp_path):
    r = httpx.post(server.url + "/api/studies", json=PROLIFIC_STUDY, headers=AUTH)
    assert r.status_code == 201, r.text
    study_id = r.json()["id"]
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.route("https://app.prolific.com/**", lambda route: route.fulfill(
        status=200, content_type="text/html", body="<p id='prolific'>Prolific</p>"))  # fmt: skip
    page.goto(f"{server.url}/s/{study_id}?PROLIFIC_PID={PID}&STUDY_ID={STUDY_ID}"
              f"&SESSION_ID={SESSION_ID}")  # fmt: skip
    page.wait_for_selector("#agree")
    assert page.inner_text("#studyname") == "Teaching a robot"
    page.check("#agree")
    page.click("#next")
    # Practice: built-in instructions and plain key labels before anything starts.
    page.wait_for_selector("#taskinstructions")
    assert "correction" in page.inner_text("#taskinstructions")
    assert "nudge the cart left" in page.inner_text(".keylegend")
    assert "for 1 episode." in page.inner_text("#content")  # not "1 episodes"
    for word in SECRET_WORDS:
        assert word not in visible_text(page), word
    labels = []
    for _ in range(3):  # practice, Robot A, Robot B
        page.click("#start")
        page.wait_for_url("**/study/teach/*")
        page.wait_for_function("window.coachlabStudyTeach.state() !== null")
        page.wait_for_selector("#overlay[data-kind=ready]:not([hidden])")
        assert "press space" in page.inner_text("#overlay").lower()
        labels.append(page.inner_text("#studypart"))
        # Blinded and without viser: no names, no iframe loaded, no developer panel.
        text = visible_text(page)
        for word in SECRET_WORDS:
            assert word not in text, (labels[-1], word)
        assert page.is_hidden("#viser") and page.get_attribute("#viser", "src") is None
        assert page.locator("iframe:visible").count() == 0
        assert page.is_hidden("#pause") and page.is_hidden("#toggleview")
        if labels[-1] == "Robot A":
            assert page.is_hidden("#curve"), "this condition hides the cost curve"
        shot = tmp_path / f"teach-{len(labels)}.png"
        page.locator("#view").screenshot(path=str(shot))
        assert_plain_canvas(shot)
        # Space, a 1-2 count down, then the episode runs to its end.
        page.keyboard.press("Space")
        page.wait_for_selector("#overlay[data-kind=countdown]:not([hidden])")
        page.wait_for_function("!window.coachlab.state().paused", timeout=5_000)
        page.keyboard.down("ArrowRight")
        time.sleep(0.1)
        page.keyboard.up("ArrowRight")
        page.wait_for_selector("#studynext:not([hidden])", timeout=15_000)
        page.click("#studynext")
        page.wait_for_url("**/study")
        if len(labels) > 1:  # after each condition: TLX sliders, no thumb until clicked
            page.wait_for_selector("#qform input[type=range]")
            for word in SECRET_WORDS:
                assert word not in visible_text(page), ("questionnaire", word)
            assert f"“{labels[-1]}”" in page.inner_text("#content")
            assert page.locator("input[type=range].unset").count() == 6
            page.click("#qform button[type=submit]")
            assert page.locator("fieldset.item.missing").count() == 6
            # A click anywhere counts, the middle (where a pre-set thumb used to sit) included.
            for item, fraction in zip(TLX_ITEMS, (0.5, 0.02, 0.98, 0.5, 0.25, 0.75), strict=True):
                click_slider_at(page, item, fraction)
            assert page.locator("fieldset.item.missing").count() == 0
            page.click("#qform button[type=submit]")
        page.wait_for_selector("#start, #qform input[type=radio]")
    assert labels[0] == "Practice" and sorted(labels[1:]) == ["Robot A", "Robot B"]
    # SUS at the end, then back to Prolific with the completion code.
    for i in range(1, 11):
        page.check(f"input[name=q_sus{i}][value='{1 + i % 5}']")
    page.click("#qform button[type=submit]")
    page.wait_for_url("https://app.prolific.com/submissions/complete?cc=CQ7X2K", timeout=10_000)
    assert not errors, errors
    # The export: the three ids, the sliders as clicked, the tidy summary.
    blob = httpx.get(f"{server.url}/api/studies/{study_id}/export", headers=AUTH).content
    assignments = list(
        csv.DictReader(io.StringIO(read_table(io.BytesIO(blob), "assignments.csv").decode()))
    )
    assert [(a["external_id"], a["external_study_id"], a["external_session_id"])
            for a in assignments] == [(PID, STUDY_ID, SESSION_ID)]  # fmt: skip
    answers = [json.loads(x) for x in read_table(io.BytesIO(blob),
               "questionnaire_answers.jsonl").splitlines()]  # fmt: skip
    tlx = [a for a in answers if a["questionnaire"] == "tlx"]
    # Clicks at 50%, 2%, 98%, 50%, 25%, 75% of 0-100 in steps of 5.
    expected = dict(zip(TLX_ITEMS, (50.0, 0.0, 100.0, 50.0, 25.0, 75.0), strict=True))
    for condition in ("coach", "simultaneous"):
        got = {a["item"]: a["value_number"] for a in tlx if a["condition"] == condition}
        assert got == pytest.approx(expected, abs=5.0), condition  # within one step of the click
        assert got["mental"] == pytest.approx(50.0, abs=5.0)
    summary = list(
        csv.DictReader(io.StringIO(read_table(io.BytesIO(blob), "summary.csv").decode()))
    )
    assert sorted(row["condition_label"] for row in summary) == ["Robot A", "Robot B"]
    assert {row["external_id"] for row in summary} == {PID}
    sus_expected = sum(((1 + i % 5) - 1) if i % 2 else (5 - (1 + i % 5)) for i in range(1, 11))
    assert {float(row["sus"]) for row in summary} == {sus_expected * 2.5}


TLX_ITEMS = ("mental", "physical", "temporal", "performance", "effort", "frustration")


def assert_plain_canvas(path) -> None:
    """The view is the light 2-D canvas (with the Ready overlay), not viser's dark GUI panel."""
    from PIL import Image  # noqa: PLC0415 - only for the screenshot checks

    rgb = np.asarray(Image.open(path).convert("RGB"), dtype=int)
    dark = float(np.mean(rgb.sum(axis=2) < 150))
    assert dark < 0.05, f"{dark:.1%} dark pixels: a panel over the view?"


def set_visibility(page, state: str) -> None:
    """Make the page hidden or visible, as switching browser tabs does."""
    page.evaluate(
        """(state) => {
        Object.defineProperty(document, 'visibilityState', {configurable: true, get: () => state});
        document.dispatchEvent(new Event('visibilitychange'));
    }""",
        state,
    )


def test_leaving_the_tab_stops_the_clock_and_the_budget_ends_the_condition(browser, server):
    body = {
        "name": "clock-browser", "consent": "ok",
        "conditions": [{"name": "timed", "agent": "coach", "minutes": 0.04, "countdown": 0,
                        "params": {"max_steps": 500}, "view": "2d"}],
    }  # fmt: skip
    study_id = httpx.post(server.url + "/api/studies", json=body, headers=AUTH).json()["id"]
    p = httpx.post(f"{server.url}/api/studies/{study_id}/participants", json={"n": 1},
                   headers=AUTH).json()["participants"][0]  # fmt: skip
    page = browser.new_page()
    page.goto(p["link"])
    page.check("#agree")
    page.click("#next")
    page.click("#start")
    page.wait_for_url("**/study/teach/*")
    sid = page.url.rsplit("/", 1)[1]
    press_space_when_ready(page)
    time.sleep(0.5)
    # The participant switches to another tab for longer than the 2.4 s budget.
    set_visibility(page, "hidden")
    time.sleep(3.0)
    headers = {"X-Participant-Token": p["token"]}
    teaching = httpx.get(f"{server.url}/api/participant", headers=headers).json()["teaching"]
    assert not teaching["is_complete"] and 0 < teaching["running_s"] < 2.4
    set_visibility(page, "visible")
    press_space_when_ready(page)  # back: Ready again, Space to go on
    deadline = time.monotonic() + 15
    while page.is_hidden("#studynext") and time.monotonic() < deadline:
        if page.is_visible("#overlay[data-kind=ready]"):  # the pole fell: the next episode
            page.keyboard.press("Space")
        time.sleep(0.2)
    page.wait_for_selector("#overlay[data-kind=done]:not([hidden])")
    state = page.evaluate("window.coachlab.state()")
    assert state["paused"] and state["frame_id"] == 120  # 2.4 s / 0.02 s
    page.click("#studynext")
    page.wait_for_url("**/study")
    blob = httpx.get(f"{server.url}/api/studies/{study_id}/export", headers=AUTH).content
    runs = list(csv.DictReader(io.StringIO(read_table(io.BytesIO(blob), "runs.csv").decode())))
    assert [(r["session_id"], r["budget_frame_id"]) for r in runs] == [(sid, "120")]
    controls = [json.loads(x) for x in read_table(io.BytesIO(blob),
                "control_events.jsonl").splitlines()]  # fmt: skip
    assert [c["frame_id"] for c in controls if c["value"] == '"budget"'] == [120]


def test_admin_page_shows_the_yaml_as_written_without_sideways_scrolling(browser, server):
    consent = "I agree to take part. " * 150  # one 3300-character line
    text = f"name: long-consent\nconsent: {consent}\nconditions:\n  - {{name: a, episodes: 1}}\n"
    r = httpx.post(server.url + "/api/studies", content=text,
                   headers={**AUTH, "content-type": "application/yaml"})  # fmt: skip
    assert r.status_code == 201, r.text
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(f"{server.url}/admin/studies/{r.json()['id']}")
    page.fill("#token", ADMIN)
    page.click("button[type=submit]")
    page.wait_for_function("document.getElementById('definition')?.textContent.length > 0")
    assert page.inner_text("#definition").startswith("name: long-consent\nconsent: I agree")
    overflow = page.evaluate(
        "document.scrollingElement.scrollWidth - document.scrollingElement.clientWidth"
    )
    assert overflow <= 0, f"the page scrolls {overflow} px sideways"
    assert httpx.get(server.url + "/favicon.ico").status_code == 200


PENDULUM_YAML = """name: pend-browser
consent: I agree.
conditions:
  - {name: taught, task: pendulum, agent: coach, minutes: 3}
  - {name: driven, task: pendulum, mode: teleop, minutes: 3}
"""


def test_admin_pages_show_the_advisories_on_check_and_on_the_created_study(browser, server):
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{server.url}/admin")
    page.fill("#token", ADMIN)
    page.click("button[type=submit]")
    page.wait_for_selector("#check")
    # The example (cart-pole) is valid with nothing to check.
    page.click("#check")
    page.wait_for_selector("#valid:not([hidden])")
    assert page.is_hidden("#advisories")
    # A taught pendulum condition on the default credit: the CLI's warning, on the page.
    page.fill("#definition", PENDULUM_YAML)
    page.click("#check")
    page.wait_for_selector("#advisories:not([hidden])")
    [item] = page.locator("#advisories li").all_inner_texts()
    assert item.startswith("condition 'taught' (pendulum) teaches with the default credit")
    assert page.is_hidden("#valid") and page.inner_text("#errors") == ""
    listed = httpx.get(server.url + "/api/studies", headers=AUTH).json()["studies"]
    names = [s["name"] for s in listed]
    assert "pend-browser" not in names  # checking stores nothing
    # An invalid one shows its error and no advisories.
    page.fill("#definition", PENDULUM_YAML.replace("agent: coach", "agent: nope"))
    page.click("#check")
    page.wait_for_function("document.getElementById('errors').textContent.length > 0")
    assert "conditions[0].agent (line 4)" in page.inner_text("#errors")
    assert page.is_hidden("#advisories")
    # Created: the study's page shows the same advisory.
    page.fill("#definition", PENDULUM_YAML)
    page.click("#create")
    page.wait_for_url("**/admin/studies/*")
    page.wait_for_selector("#advisories:not([hidden])")
    assert page.locator("#advisories li").all_inner_texts() == [item]
    assert errors == []
