"""Shared browser fixture: Debian chromium driven by Python Playwright (not its own download)."""

import os

import pytest

CHROMIUM = "/usr/bin/chromium"


class CspBypassingBrowser:
    """The browser, whose new pages bypass the pages' Content-Security-Policy by default.

    The tests' ``page.wait_for_function("...")`` evaluates strings in the page, which the CSP
    forbids (no 'unsafe-eval'); tests/e2e/test_csp.py opens the pages under their real CSP.
    """

    def __init__(self, browser) -> None:
        self._browser = browser

    def new_page(self, **kwargs):
        kwargs.setdefault("bypass_csp", True)
        return self._browser.new_page(**kwargs)

    def new_context(self, **kwargs):
        kwargs.setdefault("bypass_csp", True)
        return self._browser.new_context(**kwargs)

    def __getattr__(self, name):
        return getattr(self._browser, name)


@pytest.fixture(scope="module")
def browser():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} missing (apt-get install -y chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=CHROMIUM,
            headless=True,
            args=["--no-sandbox", "--headless=new", "--disable-gpu", "--disable-dev-shm-usage"],
        )
        yield CspBypassingBrowser(b)
        b.close()
