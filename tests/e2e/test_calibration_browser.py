"""The reaction test in Debian's Chromium: Space pressed a fixed delay after the stimulus.

Playwright watches the page's calibration state on every animation frame, sleeps ``FIXED_S``
after the frame that drew the jumped marker and presses Space; so each true delay is FIXED_S plus
the time Playwright needs to notice the frame and to deliver the key (a few frames at most).
The page's own stamps must therefore give a median delay of at least FIXED_S and not much more.
"""

from __future__ import annotations

import time

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.db import open_engine
from coachlab.storage.models import DelayCalibrationRow

# Exclusive: the delays measured include Playwright's own latency, bounded for a loaded 2-core
# machine but not for one that also runs three other workers' tests.
pytestmark = [pytest.mark.browser, pytest.mark.exclusive]

FIXED_S = 0.25
#: Playwright's detection (raf polling: up to one 16.7 ms frame, plus its round trip) and key
#: delivery, generously bounded for a loaded 2-core machine.
OVERHEAD_MAX_S = 0.15
ADMIN = "calibration-browser"
AUTH = {"Authorization": f"Bearer {ADMIN}"}


def do_trials(page, n: int) -> None:
    for i in range(n):
        page.wait_for_function(
            f"(() => {{ const s = window.coachlabCalibration.state();"
            f" return s.phase === 'shown' && s.i_trial === {i}; }})()",
            polling="raf",
            timeout=10_000,
        )
        time.sleep(FIXED_S)
        page.keyboard.press("Space")
    page.wait_for_function("window.coachlabCalibration.result() !== null", timeout=10_000)


def check_row(row: DelayCalibrationRow, n: int) -> None:
    # A Playwright hiccup on a loaded machine can make one press an outlier (rightly rejected).
    verdicts = [(t["delay_s"], t["verdict"]) for t in row.trials]
    assert row.status == "done" and row.n_used >= n - 2 and row.n_anticipations == 0, verdicts
    delays = [t["delay_s"] for t in row.trials]
    assert min(delays) >= FIXED_S, delays  # the press cannot precede stimulus + FIXED_S
    assert FIXED_S <= row.median_s <= FIXED_S + OVERHEAD_MAX_S, delays
    # The frame counter agrees with the clock: press frame - shown frame ~ delay / frame time.
    assert row.frame_ms is not None and 4 < row.frame_ms < 50
    for t in row.trials:
        n_frames = t["press_frame"] - t["shown_frame"]
        assert abs(n_frames * row.frame_ms / 1000 - t["delay_s"]) < 3 * row.frame_ms / 1000 + 0.05


def test_free_session_reaction_test(browser, tmp_path):
    settings = Settings(port=0, data_dir=tmp_path, viser=False, free_sessions="on")
    with ServerThread(settings) as srv:
        sid = httpx.post(srv.url + "/api/sessions", json={}).json()["session_id"]
        page = browser.new_page(viewport={"width": 1100, "height": 700})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{srv.url}/teach/{sid}")
        page.wait_for_function("window.coachlab.frames() > 5")
        page.click("#calibopen")
        page.evaluate("document.getElementById('calib').dataset.trials = '6'")
        page.click("#calibstart")
        do_trials(page, 6)
        result = page.evaluate("window.coachlabCalibration.result()")
        assert result["status"] == "done" and result["n_trials"] == 6
        assert page.is_visible("#calibnew")
        engine = open_engine(settings.resolved_database_url())
        with Session(engine) as db:
            row = db.scalars(select(DelayCalibrationRow)).one()
        engine.dispose()
        check_row(row, 6)
        print(
            f"free: median {row.median_s * 1000:.1f} ms for {FIXED_S * 1000:.0f} ms + overhead;"
            f" delays {[round(t['delay_s'] * 1000, 1) for t in row.trials]};"
            f" frame {row.frame_ms} ms"
        )
        # The session was paused for the test and runs again.
        assert not srv.app.state.manager.get(sid).session.is_paused
        # "New session with my delay": its credit is the calibrated one.
        with page.expect_navigation():
            page.click("#calibnew")
        new_sid = page.url.rsplit("/", 1)[1]
        assert new_sid != sid
        config = srv.app.state.manager.get(new_sid).config
        assert config.calibration_id == row.id and config.delay_median == row.median_s
        assert errors == []
        page.close()


def test_study_practice_reaction_test(browser, tmp_path):
    study = {
        "name": "calib-browser", "consent": "ok", "counterbalance": "fixed",
        "practice": {"episodes": 1, "params": {"max_steps": 20}, "countdown": 0, "view": "2d",
                     "calibration": {"trials": 7}},
        "conditions": [{"name": "a", "agent": "coach", "episodes": 1, "view": "2d",
                        "params": {"max_steps": 20}}],
    }  # fmt: skip
    settings = Settings(port=0, data_dir=tmp_path, viser=False, admin_token=ADMIN)
    with ServerThread(settings) as srv:
        study_id = httpx.post(srv.url + "/api/studies", json=study, headers=AUTH).json()["id"]
        r = httpx.post(f"{srv.url}/api/studies/{study_id}/participants", json={"n": 1},
                       headers=AUTH)  # fmt: skip
        token = r.json()["participants"][0]["token"]
        page = browser.new_page(viewport={"width": 1100, "height": 700})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{srv.url}/p/{token}")
        page.wait_for_selector("#agree")
        page.check("#agree")
        page.click("#next")
        page.wait_for_selector("#start", timeout=10_000)
        page.click("#start")
        page.wait_for_url("**/study/teach/*")
        # The reaction test opens by itself; Space goes to it, not to the episode.
        page.wait_for_selector("#calib:not([hidden])", timeout=10_000)
        assert page.is_hidden("#calibclose") and page.is_hidden("#studynext")
        page.click("#calibstart")
        do_trials(page, 7)
        sid = page.url.rsplit("/", 1)[1]
        assert srv.app.state.manager.get(sid).session.is_paused, "Space did not start an episode"
        engine = open_engine(settings.resolved_database_url())
        with Session(engine) as db:
            row = db.scalars(select(DelayCalibrationRow)).one()
        engine.dispose()
        check_row(row, 7)
        print(
            f"study: median {row.median_s * 1000:.1f} ms;"
            f" delays {[round(t['delay_s'] * 1000, 1) for t in row.trials]}"
        )
        page.wait_for_selector("#calib", state="hidden", timeout=10_000)
        assert errors == []
        page.close()
