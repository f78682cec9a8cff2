"""Browser: key press -> the first state frame that reflects it, measured in Chromium's page.

The real app runs in a uvicorn thread (SQLite log on, 3-D view off); Debian's chromium, driven
by Playwright (``/usr/bin/chromium --no-sandbox --headless=new``, as ``tests/e2e`` does), opens
the teach page. An init script, loaded before the page's own code, timestamps in the page with
``performance.now()``:

- every arrow ``keydown`` (its listener runs before the page's, which sends the key frame), with
  the ``frame_id`` of the last state the page had received;
- the first ``state`` frame after it whose ``h`` is non-zero (the correction applied), and the
  first whose ``frame_id`` is the key's ``feedback_ack.frame_id + 1`` (the server applies a key
  in the step after its arrival), as a cross-check;
- the reference: ``ping`` -> ``pong`` round trips sent on the same websocket from the same
  page, interleaved with the key presses.

Only keys the server applied (``feedback_ack.applied``) count: a key landing between episodes
is acknowledged but not applied.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from coachlab.bench.report import ratio, section

CHROMIUM = "/usr/bin/chromium"
DT_MS = 20.0

INIT_SCRIPT = """
(() => {
  const B = window.__bench = {presses: [], rtts: [], probes: new Set(), lastFrame: null,
                              pending: null, ws: null};
  const Native = window.WebSocket;
  window.WebSocket = class extends Native {
    constructor(...args) {
      super(...args);
      B.ws = this;
      this.addEventListener('message', (ev) => {
        const t = performance.now();
        let m;
        try { m = JSON.parse(ev.data); } catch (e) { return; }
        const p = B.pending;
        if (m.type === 'state') {
          if (p && p.hAt === undefined && m.h.some((v) => v !== 0)) {
            p.hAt = t; p.hFrame = m.frame_id;
          }
          if (p && p.ackFrame !== undefined && p.nextAt === undefined
              && m.frame_id >= p.ackFrame + 1) {
            p.nextAt = t; p.nextFrame = m.frame_id;
          }
          B.lastFrame = m.frame_id;
        } else if (m.type === 'feedback_ack' && m.action === 'down' && p && p.ackAt === undefined) {
          p.ackAt = t; p.ackFrame = m.frame_id; p.applied = m.applied;
        } else if (m.type === 'pong' && B.probes.has(m.client_time)) {
          B.rtts.push(t - m.client_time);
        }
      });
    }
  };
  window.addEventListener('keydown', (e) => {
    if (e.repeat || !e.key.startsWith('Arrow')) return;
    B.pending = {key: e.key, downAt: performance.now(), seenFrame: B.lastFrame};
    B.presses.push(B.pending);
  }, true);
  B.probe = () => {
    const t = performance.now();
    B.probes.add(t);
    B.ws.send(JSON.stringify({type: 'ping', client_time: t}));
  };
})();
"""


def measure(n_presses: int) -> dict[str, Any]:
    """Press keys in the teach page; the page's timestamps (see the module docstring).

    Raises:
        RuntimeError: When chromium is missing.
    """
    if not os.path.exists(CHROMIUM):
        raise RuntimeError(f"{CHROMIUM} missing (apt-get install -y chromium)")
    import httpx
    from playwright.sync_api import sync_playwright

    from coachlab.server.runner import ServerThread
    from coachlab.server.settings import Settings

    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as pw:
        settings = Settings(port=0, data_dir=Path(tmp), viser=False)
        with ServerThread(settings) as srv:
            r = httpx.post(srv.url + "/api/sessions", json={"task": "cartpole", "seed": 1})
            r.raise_for_status()
            sid = r.json()["session_id"]
            browser = pw.chromium.launch(
                executable_path=CHROMIUM,
                headless=True,
                args=["--no-sandbox", "--headless=new", "--disable-gpu", "--disable-dev-shm-usage"],
            )
            try:
                page = browser.new_page()
                page.add_init_script(INIT_SCRIPT)
                page.goto(f"{srv.url}/teach/{sid}")
                page.wait_for_function("window.coachlab && window.coachlab.frames() > 25")
                keys = ("ArrowRight", "ArrowLeft")
                for i in range(n_presses):
                    page.evaluate("window.__bench.probe()")
                    time.sleep(0.12)
                    page.keyboard.down(keys[i % 2])
                    time.sleep(0.1)
                    page.keyboard.up(keys[i % 2])
                    time.sleep(0.15)
                time.sleep(0.3)
                presses = page.evaluate("window.__bench.presses")
                rtts = page.evaluate("window.__bench.rtts")
            finally:
                browser.close()
    return {"presses": presses, "rtts": rtts}


def _p(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else float("nan")


def run(quick: bool) -> dict[str, Any]:
    """Key press -> first state showing the correction, p50 / p99, beside the ping round trip."""
    raw = measure(6 if quick else 60)
    applied = [p for p in raw["presses"] if p.get("applied") and "hAt" in p]
    lat = np.array([p["hAt"] - p["downAt"] for p in applied])
    ticks = np.array([p["hFrame"] - p["seenFrame"] for p in applied if p["seenFrame"] is not None])
    nxt = [p for p in applied if "nextAt" in p]
    lat_next = np.array([p["nextAt"] - p["downAt"] for p in nxt])
    agree = sum(p["nextFrame"] == p["hFrame"] for p in nxt)
    rtt = np.array(raw["rtts"])
    rtt_p50, rtt_p99 = _p(rtt, 50), _p(rtt, 99)
    rows = [
        {"figure": "key press -> first state whose h shows it", "unit": "ms",
         "p50": _p(lat, 50), "p99": _p(lat, 99), "max": float(lat.max()) if lat.size else np.nan,
         "ref_p50": rtt_p50, "ref_p99": rtt_p99, "ratio": ratio(_p(lat, 50), rtt_p50),
         "ratio99": ratio(_p(lat, 99), rtt_p99), "n": int(lat.size)},
        {"figure": "key press -> state frame_id = ack frame_id + 1", "unit": "ms",
         "p50": _p(lat_next, 50), "p99": _p(lat_next, 99),
         "max": float(lat_next.max()) if lat_next.size else np.nan,
         "ref_p50": rtt_p50, "ref_p99": rtt_p99, "ratio": ratio(_p(lat_next, 50), rtt_p50),
         "ratio99": ratio(_p(lat_next, 99), rtt_p99), "n": len(nxt)},
        {"figure": "same, in ticks: frame_id of that state - last frame_id seen at keydown",
         "unit": "ticks", "p50": _p(ticks, 50), "p99": _p(ticks, 99),
         "max": float(ticks.max()) if ticks.size else np.nan,
         "ref_p50": rtt_p50 / DT_MS, "ref_p99": rtt_p99 / DT_MS,
         "ratio": ratio(_p(ticks, 50), rtt_p50 / DT_MS),
         "ratio99": ratio(_p(ticks, 99), rtt_p99 / DT_MS), "n": int(ticks.size)},
    ]  # fmt: skip
    command = "python -m coachlab.bench --only browser" + (" --quick" if quick else "")
    return section(
        "Browser: key press -> state frame (Chromium)",
        command,
        f"ping -> pong round trips on the same websocket from the same page, "
        f"interleaved with the presses ({rtt.size} probes; in ticks: the round trip / 20 ms).",
        [
            ("figure", "figure"),
            ("unit", "unit"),
            ("p50", "p50"),
            ("p99", "p99"),
            ("max", "max"),
            ("ref_p50", "ping p50"),
            ("ref_p99", "ping p99"),
            ("ratio", "p50 / ping p50"),
            ("ratio99", "p99 / ping p99"),
            ("n", "keys"),
        ],  # fmt: skip
        rows,
        [
            f"{len(raw['presses'])} presses, {len(applied)} applied by the server (the others "
            "landed between episodes); the state with h != 0 was the ack's frame_id + 1 for "
            f"{agree} of {len(nxt)}.",
            "Timestamps are the page's performance.now() (Chromium's clock in the page), so the "
            "figure includes the page's own event handling and the websocket in both directions.",
        ],
    )
