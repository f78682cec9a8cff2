"""The pages work under their real Content-Security-Policy (Chromium reports no violation).

Only locator waits are used (they run in Playwright's own world, which the CSP does not govern),
so the page itself runs exactly as a participant's browser would run it.
"""

from __future__ import annotations

import httpx
import pytest

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings

pytestmark = pytest.mark.browser

ADMIN = "csp-test-admin-token"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Settings(port=0, data_dir=tmp_path_factory.mktemp("data"), viser=False, admin_token=ADMIN)
    with ServerThread(s) as srv:
        yield srv


def open_under_csp(browser, url: str):
    page = browser.new_page(bypass_csp=False)
    violations: list[str] = []
    page.on(
        "console",
        lambda m: violations.append(m.text) if "Content Security Policy" in m.text else None,
    )
    page.goto(url)
    return page, violations


def test_teach_page_connects_and_takes_keys_under_its_csp(browser, server):
    sid = httpx.post(server.url + "/api/sessions", json={"max_steps": 200}).json()["session_id"]
    page, violations = open_under_csp(browser, f"{server.url}/teach/{sid}")
    page.locator("#conn", has_text="connected").wait_for(timeout=15_000)
    page.keyboard.press("ArrowLeft")
    page.wait_for_timeout(500)
    page.close()
    assert not violations, violations
    assert httpx.get(f"{server.url}/api/sessions/{sid}").json()["status"] == "live"


def test_landing_and_login_pages_run_their_inline_scripts(browser, server):
    page, violations = open_under_csp(browser, server.url + "/")
    page.locator("#task option").first.wait_for(state="attached", timeout=10_000)  # inline JS
    page.close()
    page, more = open_under_csp(browser, server.url + "/admin/login")
    page.locator("#token").fill(ADMIN)
    page.keyboard.press("Enter")
    page.wait_for_url("**/admin", timeout=10_000)  # the inline login script ran and redirected
    page.close()
    assert not violations + more, violations + more
