"""Behind a real reverse proxy: Debian's Caddy (deploy/Caddyfile, ``tls internal``) on loopback.

The app serves under ``/coachlab``; Caddy terminates HTTPS and forwards everything to it. Chromium
(Playwright) opens the teach page through Caddy only, presses keys, and the test finds the rows in
the database, the 3-D view connected through the proxy (its websocket relayed by the app to the
session's loopback viser server), viser's developer panel hidden, and no request that went
anywhere but the one HTTPS origin.
"""

from __future__ import annotations

import contextlib
import functools
import os
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from coachlab.server.ports import free_port, retry_when_taken, start_process, stop_process
from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.storage.models import FeedbackEventRow

pytestmark = pytest.mark.browser

CADDYFILE = Path(__file__).resolve().parents[2] / "deploy" / "Caddyfile"
ROOT = "/coachlab"
ADMIN_TOKEN = "proxy-test-admin-token-0123456789"
KEYS = ("ArrowRight", "ArrowLeft", "ArrowRight")


@pytest.fixture
def caddy(tmp_path):
    """Start Caddy in front of an app; yields (server, public base URL)."""
    exe = shutil.which("caddy")
    if exe is None:
        pytest.skip("caddy is not installed (apt-get install caddy; .ci/run does)")
    srv = ServerThread(proxied_settings(tmp_path)).start()
    command = [exe, "run", "--config", str(CADDYFILE), "--adapter", "caddyfile"]

    def start() -> tuple[subprocess.Popen[bytes], str]:
        https_port, http_port = free_port(), free_port()
        env = {
            **os.environ,
            "HOME": str(tmp_path),  # Caddy keeps its internal CA under $HOME/.local/share/caddy
            "XDG_DATA_HOME": str(tmp_path / "data"),
            "XDG_CONFIG_HOME": str(tmp_path / "config"),
            "COACHLAB_SITE": f"https://127.0.0.1:{https_port}",
            "COACHLAB_TLS": "tls internal",
            "COACHLAB_ROOT_PATH": ROOT,
            "COACHLAB_UPSTREAM": f"127.0.0.1:{srv.settings.port}",
            "CADDY_BIND": "127.0.0.1",
            "CADDY_HTTP_PORT": str(http_port),
            "CADDY_HTTPS_PORT": str(https_port),
        }
        base = f"https://127.0.0.1:{https_port}{ROOT}"
        log = tmp_path / "caddy.log"
        ready = functools.partial(answers, base)
        return start_process(command, env=env, log=log, is_ready=ready, timeout_s=30), base

    with proxy_running(start, srv) as base:
        yield srv, base


def proxied_settings(tmp_path: Path) -> Settings:
    """The app behind a proxy: under ``ROOT``, with 3-D views and a fixed admin token."""
    return Settings(port=0, data_dir=tmp_path, viser=True, root_path=ROOT, admin_token=ADMIN_TOKEN)


def answers(base: str) -> bool:
    """Whether the app's health answers 200 through the proxy at ``base`` (any certificate)."""
    try:
        return httpx.get(base + "/api/health", verify=False, timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


@contextlib.contextmanager
def proxy_running(
    start: Callable[[], tuple[subprocess.Popen[bytes], str]], srv: ServerThread
) -> Iterator[str]:
    """Run a proxy, started by ``start()`` (on ports of its choosing); yields its base URL.

    A proxy binds its own ports, after ``start`` found them free: when another process took one
    in between, the proxy exits saying so and is started again on new ports
    (:func:`~coachlab.server.ports.retry_when_taken`). Stops the proxy and ``srv`` on exit.
    """
    try:
        proc, base = retry_when_taken(start)
        try:
            yield base
        finally:
            stop_process(proc)
    finally:
        srv.stop()


def test_teach_page_through_caddy_https(browser, caddy):
    check_teach_page_through_proxy(browser, *caddy)


def check_teach_page_through_proxy(browser, srv: ServerThread, base: str) -> None:
    """Teach through the proxy at ``base`` (its HTTPS URL with the prefix); check everything."""
    # Through a proxy a client is not local: a researcher starts the session (free sessions
    # are for this machine only by default).
    r = httpx.post(base + "/api/sessions", json={"task": "cartpole", "seed": 4, "max_steps": 400},
                   headers={"Authorization": f"Bearer {ADMIN_TOKEN}"},
                   verify=False, timeout=60)  # fmt: skip
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    # The app saw https and the prefix through the forwarded headers: its links are public ones.
    assert r.json()["teach_url"] == f"{base}/teach/{sid}"
    context = browser.new_context(ignore_https_errors=True, viewport={"width": 1280, "height": 800})
    page = context.new_page()
    urls: list[str] = []
    page.on("request", lambda req: urls.append(req.url))
    page.on("websocket", lambda ws: urls.append(ws.url))
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{base}/teach/{sid}")
    page.wait_for_function("window.coachlab.frames() > 30", timeout=20_000)
    assert "connected" in page.inner_text("#conn")
    assert page.get_attribute("#viser", "src") == f"{ROOT}/view/{sid}/"
    hub = srv.app.state.view
    # viser's client (an 0.8 MB script, software WebGL) can take long to start on a busy machine.
    deadline = time.monotonic() + 90
    while hub.n_clients(sid) < 1 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert hub.n_clients(sid) == 1, "the 3-D view's websocket reached viser through Caddy"
    view = page.frame_locator("#viser")
    view.locator("canvas").first.wait_for(timeout=60_000)
    assert not view.get_by_text("Dev Settings").is_visible()
    assert not view.get_by_text("Save Canvas").is_visible()
    page.locator("body").click(position={"x": 5, "y": 5})
    for key in KEYS:
        page.keyboard.down(key)
        time.sleep(0.08)
        page.keyboard.up(key)
        time.sleep(0.08)
    assert srv.app.state.writer.flush(10)
    deadline = time.monotonic() + 10
    downs: list[FeedbackEventRow] = []
    while len(downs) < len(KEYS) and time.monotonic() < deadline:
        time.sleep(0.2)
        srv.app.state.writer.flush(10)
        with Session(srv.app.state.engine) as db:
            rows = db.scalars(select(FeedbackEventRow).where(FeedbackEventRow.session_id == sid))
            downs = [row for row in rows if row.kind == "down"]
    assert [row.key for row in downs] == list(KEYS)
    assert hub.n_updates > 0
    origin = base.removesuffix(ROOT)
    wss = origin.replace("https://", "wss://")
    ours = (origin + ROOT + "/", wss + ROOT + "/", "blob:" + origin + "/", "data:")
    strays = [u for u in urls if not u.startswith(ours)]
    assert strays == [], "everything the browser loads comes from the one HTTPS origin"
    assert any(u == f"{wss}{ROOT}/view/{sid}" for u in urls)
    assert any(u == f"{wss}{ROOT}/ws/teach/{sid}" for u in urls)
    assert errors == []
    context.close()
