"""The teach page in Debian's Chromium (Playwright): keys are captured, logged, and teach."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.models import FeedbackEventRow

pytestmark = pytest.mark.browser

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"


def start_session(srv: ServerThread, **body) -> str:
    import httpx

    # The first session of a server with 3-D views waits for the view process to start.
    body = {"task": "cartpole", "seed": 5, **body}
    r = httpx.post(srv.url + "/api/sessions", json=body, timeout=60)
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def wait_for(page, expr: str, timeout: float = 10.0):
    page.wait_for_function(expr, timeout=timeout * 1000)


# Exclusive: a real browser with the 3-D view; under three other workers' load its click on the
# view waited past Playwright's 30 s for navigations once (a clean-clone CI run).
@pytest.mark.exclusive
def test_teach_page_keys_are_logged_and_change_the_policy(browser, tmp_path):
    ARTIFACTS.mkdir(exist_ok=True)
    settings = Settings(port=0, data_dir=tmp_path, viser=True)
    with ServerThread(settings) as srv:
        sid = start_session(srv, max_steps=400)
        live = srv.app.state.manager.get(sid)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{srv.url}/teach/{sid}")
        wait_for(page, "window.coachlab.frames() > 30")
        assert "connected" in page.inner_text("#conn")
        theta0 = live.session.theta
        has_view = live.has_view
        if has_view:
            # Orbiting the 3-D view focuses the iframe; the page must get the keys back.
            page.click("#viser", position={"x": 200, "y": 200})
            time.sleep(0.2)
        for key in ("ArrowRight", "ArrowLeft", "ArrowRight", "ArrowRight"):
            page.keyboard.down(key)
            time.sleep(0.08)
            page.keyboard.up(key)
            time.sleep(0.08)
        # Holding a key produces OS key repeats; the page sends one "down" per press.
        page.keyboard.down("ArrowLeft")
        for _ in range(5):
            page.keyboard.down("ArrowLeft")
        page.keyboard.up("ArrowLeft")
        # On-screen buttons work like keys.
        page.locator('#keys button[data-key="ArrowRight"]').click()
        wait_for(page, "window.coachlab.state().frame_id > 0")
        # Keys wait as unsaved until the database has them ...
        assert page.evaluate("window.coachlab.maxUnsaved()") > 0
        # ... and the page says they are saved once the server reported them stored.
        wait_for(page, "window.coachlab.unsaved() === 0")
        assert page.text_content("#saved") == "all keys saved"
        time.sleep(0.3)
        page.screenshot(path=str(ARTIFACTS / "teach_page.png"))
        assert not np.array_equal(live.session.theta, theta0), "the corrections changed theta"
        assert srv.app.state.writer.flush(10)
        with Session(srv.app.state.engine) as db:
            rows = db.scalars(
                select(FeedbackEventRow).where(FeedbackEventRow.session_id == sid)
            ).all()
        downs = [r for r in rows if r.kind == "down"]
        assert [r.key for r in downs] == [
            "ArrowRight",
            "ArrowLeft",
            "ArrowRight",
            "ArrowRight",
            "ArrowLeft",
            "ArrowRight",
        ], "one down per press (repeats suppressed), none lost to the iframe"
        assert all(r.client_time is not None and r.seen_frame_id is not None for r in downs)
        assert all(r.is_applied for r in downs)
        assert errors == []


def test_canvas_fallback_and_controls_without_viser(browser, tmp_path):
    ARTIFACTS.mkdir(exist_ok=True)
    settings = Settings(port=0, data_dir=tmp_path, viser=False)
    with ServerThread(settings) as srv:
        sid = start_session(srv, mode="teleop")
        live = srv.app.state.manager.get(sid)
        page = browser.new_page(viewport={"width": 1100, "height": 700})
        page.goto(f"{srv.url}/teach/{sid}")
        wait_for(page, "window.coachlab.frames() > 10")
        assert page.is_visible("#canvas2d") and not page.is_visible("#viser")
        page.keyboard.down("ArrowRight")
        wait_for(page, "window.coachlab.state().action[0] === 10")
        page.keyboard.up("ArrowRight")
        page.click("#pause")
        wait_for(page, "window.coachlab.state().paused === true")
        assert live.session.is_paused
        page.screenshot(path=str(ARTIFACTS / "teach_canvas_fallback.png"))
        page.click("#pause")
        wait_for(page, "window.coachlab.state().paused === false")
        page.select_option("#speed", "2")
        wait_for(page, "window.coachlab.state().speed === 2")
