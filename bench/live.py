"""Live-loop benchmark: tick jitter at 50 Hz with 1 and 10 sessions, key-to-policy latency.

Runs the real app (uvicorn in a thread, SQLite log in a temp folder, viser off) with one
websocket client per session that reads every frame, and reports:

- tick lateness (tick start minus its deadline) p50 / p99 / max, against the 2 ms p99 target;
- drift: wall time of N ticks against N * dt (deadline scheduling), next to a naive
  ``sleep(dt)`` loop measured in the same run (the reference);
- key-to-policy latency: a key frame's arrival to the tick that applies the correction
  (target: within one tick, 20 ms), and the client-side round trip key -> state with h != 0;
- state messages per second per client and CPU per session (process CPU / wall / sessions;
  the clients run in this process too, so this is an upper bound).
"""

from __future__ import annotations

import asyncio
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from websockets.sync.client import connect

from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings

DT = 0.02


def _client(url: str, stop: threading.Event, counts: list[int], rtts: list[float]) -> None:
    with connect(url, max_size=2**20) as ws:
        n = 0
        sent_at: float | None = None
        next_key = time.monotonic() + 0.5
        key = "ArrowRight"
        while not stop.is_set():
            now = time.monotonic()
            if sent_at is None and now >= next_key:
                ws.send(json.dumps({"type": "key", "key": key, "action": "down"}))
                ws.send(json.dumps({"type": "key", "key": key, "action": "up"}))
                sent_at = time.perf_counter()
                key = "ArrowLeft" if key == "ArrowRight" else "ArrowRight"
            try:
                msg = json.loads(ws.recv(timeout=0.5))
            except TimeoutError:
                continue
            if msg["type"] == "state":
                n += 1
                if sent_at is not None and any(msg["h"]):
                    rtts.append(time.perf_counter() - sent_at)
                    sent_at = None
                    next_key = time.monotonic() + 0.25
        counts.append(n)


async def _naive_drift(n_ticks: int) -> float:
    """Reference: wall time of n_ticks ``await sleep(dt)`` minus n_ticks * dt [s]."""
    t0 = time.perf_counter()
    for _ in range(n_ticks):
        await asyncio.sleep(DT)
    return time.perf_counter() - t0 - n_ticks * DT


def run_case(n_sessions: int, seconds: float) -> dict[str, float]:
    """Measure one configuration; returns the numbers printed by :func:`main`."""
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(port=0, data_dir=Path(tmp), viser=False, max_sessions=1000)
        with ServerThread(settings) as srv:
            import httpx  # noqa: PLC0415

            ids = [
                httpx.post(srv.url + "/api/sessions", json={"task": "cartpole", "seed": i}).json()[
                    "session_id"
                ]
                for i in range(n_sessions)
            ]
            stop = threading.Event()
            counts: list[int] = []
            rtts: list[float] = []
            threads = [
                threading.Thread(
                    target=_client, args=(f"{srv.ws_url}/ws/teach/{sid}", stop, counts, rtts)
                )
                for sid in ids
            ]
            for t in threads:
                t.start()
            time.sleep(0.5)  # let connections settle; then measure
            manager = srv.app.state.manager
            for sid in ids:
                manager.get(sid).tick_lateness.clear()
                manager.get(sid).key_latency.clear()
            cpu0, wall0 = time.process_time(), time.perf_counter()
            ticks0 = {sid: manager.get(sid).n_ticks for sid in ids}
            time.sleep(seconds)
            cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
            n_ticks = [manager.get(sid).n_ticks - ticks0[sid] for sid in ids]
            late = np.concatenate([np.array(manager.get(sid).tick_lateness) for sid in ids])
            key_lat = np.concatenate(
                [np.array(manager.get(sid).key_latency) for sid in ids] + [np.zeros(0)]
            )
            stop.set()
            for t in threads:
                t.join(5)
    expected = wall / DT
    return {
        "sessions": n_sessions,
        "p50_ms": float(np.percentile(late, 50) * 1e3),
        "p99_ms": float(np.percentile(late, 99) * 1e3),
        "max_ms": float(late.max() * 1e3),
        "missed_tick_frac": float(1 - np.mean(n_ticks) / expected),
        "key_p50_ms": float(np.percentile(key_lat, 50) * 1e3) if key_lat.size else float("nan"),
        "key_max_ms": float(key_lat.max() * 1e3) if key_lat.size else float("nan"),
        "rtt_p50_ms": float(np.median(rtts) * 1e3) if rtts else float("nan"),
        "msgs_per_s": float(np.mean(counts) / (wall + 0.5)) if counts else 0.0,
        "cpu_per_session": cpu / wall / n_sessions,
    }


def main(seconds: float = 5.0) -> None:
    """Print the live-loop numbers for 1 and 10 sessions."""
    naive = asyncio.run(_naive_drift(int(seconds / DT)))
    print(f"live loop at 50 Hz, {seconds:.0f} s per case (viser off, SQLite log on)")
    print(f"reference naive sleep(dt) loop: drift {naive * 1e3:.1f} ms over {seconds:.0f} s")
    header = (
        f"{'sessions':>8} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} {'p99/2ms':>8} "
        f"{'missed':>7} {'key p50':>8} {'key max':>8} {'key/tick':>8} {'rtt p50':>8} "
        f"{'msg/s':>6} {'cpu/sess':>8}"
    )
    print(header)
    for n in (1, 10):
        r = run_case(n, seconds)
        print(
            f"{n:>8} {r['p50_ms']:>7.2f} {r['p99_ms']:>7.2f} {r['max_ms']:>7.2f} "
            f"{r['p99_ms'] / 2.0:>8.2f} {r['missed_tick_frac']:>7.1%} {r['key_p50_ms']:>8.2f} "
            f"{r['key_max_ms']:>8.2f} {r['key_max_ms'] / (DT * 1e3):>8.2f} "
            f"{r['rtt_p50_ms']:>8.2f} {r['msgs_per_s']:>6.1f} {r['cpu_per_session']:>8.1%}"
        )


if __name__ == "__main__":
    main()
