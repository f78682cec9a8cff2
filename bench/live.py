"""Live-loop benchmark: tick jitter, missed ticks, key latency, message rate and CPU per session.

Runs the real app (uvicorn in a thread of this process, SQLite log in a temp folder) and drives
it from a *separate* client process (one asyncio websocket client per session that reads every
frame and presses a key about three times a second), so the clients never compete with the server
for its GIL. For every case (1, 10 and 50 sessions; the 3-D view off, and on with a viser client
connected to every view through the app's relay, ``/view/{session}``, as a browser's iframe
connects) it reports:

- tick lateness (tick start minus its deadline) p50 / p99 / max, and as ratios against a
  *reference* measured at the same time in its own process: an empty asyncio loop (same loop type
  as the server) sleeping until 50 Hz deadlines. The machine's scheduling noise (other processes
  on the two cores) shows in both, so the ratio is what the server adds;
- missed ticks: ticks that started more than one period late, and ticks short of wall / dt;
- key-to-policy latency: a key frame's arrival to the tick that applied the correction (target:
  within one tick), and the client's round trip key -> a state showing the correction;
- state messages per second per client, from its first state to its last (target 50);
- CPU per session: server process CPU / wall / sessions (the clients are not in it), and the
  log writer process's CPU;
- memory: the server process's resident set (RSS) after the sessions started and their clients
  connected (``rssMiB``), the view process's (``viewMiB``), and per session (``mem/s``): the
  server's growth since before the first session plus the whole view process, over sessions;
- the view process's CPU (``viewpr``, a fraction of one core: all views together);
- 3-D view frames per second each viser client received, from its first frame to its last
  (``view/s``: the mean over the clients; the stored rows also keep the slowest client's).

``python -m coachlab.bench.live [seconds]`` (default 6 s per case).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import multiprocessing as mp
import os
import tempfile
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

DT = 0.02
#: Session counts measured (DESIGN.md targets: 10 with p99 < 2 ms, 50 without missed ticks).
CASES: tuple[tuple[int, bool], ...] = (
    (1, False),
    (10, False),
    (50, False),
    (1, True),
    (10, True),
    (50, True),
)


def _new_loop() -> asyncio.AbstractEventLoop:
    """The loop type uvicorn picks (uvloop when installed), so the reference is like for like."""
    try:
        import uvloop  # noqa: PLC0415

        return uvloop.new_event_loop()
    except ImportError:
        return asyncio.new_event_loop()


async def _deadline_loop(seconds: float) -> list[float]:
    clock = time.perf_counter
    late: list[float] = []
    next_t = clock()
    end = next_t + seconds
    while next_t < end:
        next_t += DT
        delay = next_t - clock()
        if delay > 0:
            await asyncio.sleep(delay)
        late.append(clock() - next_t)
    return late


def _reference_main(seconds: float, out: Connection) -> None:
    """Reference process: an empty loop sleeping until 50 Hz deadlines; sends its lateness."""
    loop = _new_loop()
    out.send(loop.run_until_complete(_deadline_loop(seconds)))
    loop.close()


def _until(stop_at: float) -> Any:
    """A timeout context ending at ``stop_at`` (``time.perf_counter``).

    One timer per loop, not one per message (``wait_for`` per message made a task each).
    """
    loop = asyncio.get_running_loop()
    return asyncio.timeout_at(loop.time() + stop_at - time.perf_counter())


def _rate(first: float | None, last: float, n: int) -> float:
    """Messages per second from the first to the last of ``n`` messages (0 for fewer than 2)."""
    return (n - 1) / (last - first) if first is not None and n > 1 and last > first else 0.0


async def _client(
    url: str, stop_at: float, key_every: float, viser_url: str | None
) -> tuple[float, list[float], float]:
    """One participant: reads every state, presses a key every ``key_every`` seconds.

    Returns:
        (states per second, key -> corrected state round trips [s], 3-D frames per second).
    """
    from websockets.asyncio.client import connect  # noqa: PLC0415

    n_states, first, last = 0, None, 0.0
    rtts: list[float] = []
    viser_task: asyncio.Future[float] | None = None
    if viser_url is not None:
        viser_task = asyncio.ensure_future(_viser_client(viser_url, stop_at))
    async with connect(url, max_size=2**20) as ws:
        key = "ArrowRight"
        sent_at: float | None = None
        next_key = time.perf_counter() + key_every * (0.5 + np.random.random())
        with contextlib.suppress(TimeoutError):
            async with _until(stop_at):
                while True:
                    now = time.perf_counter()
                    if sent_at is None and now >= next_key:
                        await ws.send(json.dumps({"type": "key", "key": key, "action": "down"}))
                        await ws.send(json.dumps({"type": "key", "key": key, "action": "up"}))
                        sent_at = time.perf_counter()
                        key = "ArrowLeft" if key == "ArrowRight" else "ArrowRight"
                    text = await ws.recv(decode=True)
                    if text.startswith('{"type":"state"'):
                        last = time.perf_counter()
                        first = last if first is None else first
                        n_states += 1
                        if sent_at is not None and '"h":[0.0]' not in text:
                            rtts.append(last - sent_at)
                            sent_at = None
                            next_key = last + key_every
    frames_per_s = 0.0 if viser_task is None else await viser_task
    return _rate(first, last, n_states), rtts, frames_per_s


async def _viser_client(url: str, stop_at: float) -> float:
    """Stand in for a browser's 3-D view: reports a camera, then reads every frame.

    Returns:
        Frames per second received, from the first frame to the last.
    """
    import viser  # noqa: PLC0415
    from websockets.asyncio.client import connect  # noqa: PLC0415
    from websockets.typing import Subprotocol  # noqa: PLC0415

    from coachlab.server.view import camera_message  # noqa: PLC0415

    n_frames, first, last = 0, None, 0.0
    protocol = [Subprotocol(f"viser-v{viser.__version__}")]
    async with connect(url, max_size=2**24, subprotocols=protocol) as ws:
        await ws.send(camera_message())
        with contextlib.suppress(TimeoutError):
            async with _until(stop_at):
                while True:
                    await ws.recv()
                    last = time.perf_counter()
                    first = last if first is None else first
                    n_frames += 1
    return _rate(first, last, n_frames)


def _clients_main(
    urls: list[str], viser_urls: list[str | None], seconds: float, out: Connection
) -> None:
    """Client process: one websocket client per session; sends (rates, rtts, rates) back.

    It runs at a lower CPU priority (nice 10): the clients stand in for browsers on other
    machines, so on a two-core box they should not take the server's core away from it. (It
    stays in the server's session: with the kernel's scheduler autogroups, on here, nice only
    counts inside a session; a session of its own made the clients compete with the server as
    an equal, measured: more late ticks.)
    """
    os.nice(10)

    async def run() -> list[tuple[float, list[float], float]]:
        stop_at = time.perf_counter() + seconds
        return list(
            await asyncio.gather(
                *(_client(u, stop_at, 0.3, v) for u, v in zip(urls, viser_urls, strict=True))
            )
        )

    loop = _new_loop()
    out.send(loop.run_until_complete(run()))
    loop.close()


def _proc_cpu(pid: int) -> float:
    """CPU seconds (user + system) of a process, from /proc (0 where unavailable)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _rss_mib(pid: int | str = "self") -> float:
    """A process's resident set size [MiB] (default: this one)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q) * 1e3) if values.size else float("nan")


def run_case(
    n_sessions: int, seconds: float, *, viser: bool = False, view_rate_hz: float = 50.0
) -> dict[str, Any]:
    """Measure one configuration; returns the numbers printed by :func:`main`."""
    import httpx  # noqa: PLC0415

    from coachlab.server.runner import ServerThread  # noqa: PLC0415
    from coachlab.server.settings import Settings  # noqa: PLC0415

    ctx = mp.get_context("spawn")
    warmup = 1.0
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(
            port=0,
            data_dir=Path(tmp),
            viser=viser,
            view_rate_hz=view_rate_hz,
            max_sessions=1000,
        )
        with ServerThread(settings) as srv:
            manager = srv.app.state.manager
            # Loading the compiled kernels holds the GIL for seconds (more on a busy machine):
            # measured inside a case, it was the case's worst stall. Wait until it is done.
            deadline = time.monotonic() + 300
            while not srv.app.state.warming.done() and time.monotonic() < deadline:
                time.sleep(0.1)
            rss0 = _rss_mib()
            with httpx.Client(base_url=srv.url, timeout=30) as http:  # one client: no TLS set-up
                ids = [  # per session (it took a fifth of the start-up's CPU)
                    http.post("/api/sessions", json={"task": "cartpole", "seed": i}).json()[
                        "session_id"
                    ]
                    for i in range(n_sessions)
                ]
            urls = [f"{srv.ws_url}/ws/teach/{sid}" for sid in ids]
            viser_urls = [
                f"{srv.ws_url}/view/{sid}" if manager.get(sid).has_view else None for sid in ids
            ]
            cli_rx, cli_tx = ctx.Pipe(duplex=False)
            ref_rx, ref_tx = ctx.Pipe(duplex=False)
            clients = ctx.Process(
                target=_clients_main, args=(urls, viser_urls, warmup + seconds + 0.5, cli_tx)
            )
            reference = ctx.Process(target=_reference_main, args=(seconds, ref_tx))
            clients.start()
            time.sleep(warmup + 1.0)  # the client process starts (spawn) and connects
            for sid in ids:
                manager.get(sid).tick_lateness.clear()
                manager.get(sid).key_latency.clear()
            reference.start()
            time.sleep(0.3)  # reference process start-up
            writer = srv.app.state.writer
            writer_pid = getattr(writer, "pid", None)
            hub = srv.app.state.view
            view_pid = getattr(getattr(hub, "_proc", None), "pid", None)
            vcpu0 = _proc_cpu(view_pid) if view_pid else 0.0
            upd0 = hub.n_updates if view_pid else 0
            cpu0, wall0 = time.process_time(), time.perf_counter()
            wcpu0 = _proc_cpu(writer_pid) if writer_pid else 0.0
            ticks0 = [manager.get(sid).n_ticks for sid in ids]
            for sid in ids:
                manager.get(sid).tick_lateness.clear()
            time.sleep(seconds - 0.6)
            cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
            wcpu = (_proc_cpu(writer_pid) - wcpu0) if writer_pid else float("nan")
            n_ticks = np.array([manager.get(sid).n_ticks for sid in ids]) - np.array(ticks0)
            late = np.concatenate([np.array(manager.get(sid).tick_lateness) for sid in ids])
            key_lat = np.concatenate(
                [np.array(manager.get(sid).key_latency) for sid in ids] + [np.zeros(0)]
            )
            rss = _rss_mib()
            hub = srv.app.state.view
            view_pid = getattr(getattr(hub, "_proc", None), "pid", None)
            view_rss = _rss_mib(view_pid) if view_pid else 0.0
            vcpu = (_proc_cpu(view_pid) - vcpu0) if view_pid else float("nan")
            n_updates = (hub.n_updates - upd0) if view_pid else 0
            ref = np.array(ref_rx.recv())
            results = cli_rx.recv()
            clients.join(10)
            reference.join(10)
    rates = np.array([c for c, _, _ in results], float)
    rtts = np.array([r for _, rs, _ in results for r in rs])
    frame_rates = np.array([f for _, _, f in results], float)
    expected = wall / DT
    return {
        "sessions": n_sessions,
        "viser": viser,
        "p50_ms": _pct(late, 50),
        "p99_ms": _pct(late, 99),
        "max_ms": float(late.max() * 1e3),
        "ref_p50_ms": _pct(ref, 50),
        "ref_p99_ms": _pct(ref, 99),
        "ref_max_ms": float(ref.max() * 1e3),
        "missed_late": int((late > DT).sum()),
        "missed_short": int(max(0.0, float(np.sum(expected - n_ticks - 1)))),
        "n_ticks": int(n_ticks.sum()),
        "key_p50_ms": _pct(key_lat, 50),
        "key_p99_ms": _pct(key_lat, 99),
        "key_max_ms": float(key_lat.max() * 1e3) if key_lat.size else float("nan"),
        "n_keys": int(key_lat.size),
        "rtt_p50_ms": _pct(rtts, 50),
        "msgs_per_s": float(rates.mean()),
        "view_frames_per_s": float(frame_rates.mean()) if viser else float("nan"),
        "view_frames_per_s_min": float(frame_rates.min()) if viser else float("nan"),
        "cpu_per_session": cpu / wall / n_sessions,
        # CPU per unit of work: what a tick (a view frame) costs, whatever share of the
        # machine the process was given (a starved process ticks less, and its share shrinks).
        "cpu_us_per_tick": 1e6 * cpu / max(int(n_ticks.sum()), 1),
        "view_cpu_us_per_frame": 1e6 * vcpu / n_updates if n_updates else float("nan"),
        "view_frames": n_updates,
        "writer_cpu": wcpu / wall,
        "view_rate_hz": view_rate_hz,
        "view_cpu": vcpu / wall,
        "rss_mib": rss,
        "view_rss_mib": view_rss,
        "mem_per_session_mib": (rss - rss0 + view_rss) / n_sessions,
        "load_avg": os.getloadavg()[0],
    }


def _row(r: dict[str, Any]) -> str:
    return (
        f"{r['sessions']:>4} {'on' if r['viser'] else 'off':>5} "
        f"{r['p50_ms']:>6.2f} {r['p99_ms']:>6.2f} {r['max_ms']:>6.1f} "
        f"{r['ref_p99_ms']:>6.2f} {r['ref_max_ms']:>6.1f} "
        f"{r['p99_ms'] / max(r['ref_p99_ms'], 1e-3):>6.1f} {r['p99_ms'] / 2.0:>6.2f} "
        f"{r['missed_late']:>4}/{r['n_ticks']:<6} {r['key_p50_ms']:>6.2f} {r['key_max_ms']:>6.2f} "
        f"{r['key_max_ms'] / (DT * 1e3):>5.2f} {r['rtt_p50_ms']:>6.1f} "
        f"{r['msgs_per_s']:>5.1f} {r['view_frames_per_s']:>6.1f} {r['cpu_per_session']:>6.1%} "
        f"{r['writer_cpu']:>6.1%} {r['view_cpu']:>6.1%} {r['rss_mib']:>6.0f} "
        f"{r['view_rss_mib']:>6.0f} {r['mem_per_session_mib']:>6.2f}"
    )


HEADER = (
    "sess viser p50 ms p99 ms max ms ref99  refmax  p99/r p99/2ms missed/ticks key50  keymax "
    "key/dt rtt50  msg/s view/s cpu/s  writer viewpr rssMiB viewMiB mem/s"
)


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """The docs' table (docs/deploy.md) of stored rows (``--json``), rendered, not typed."""
    lines = [
        "| sessions | 3-D view | tick p99 [ms] | ref p99 [ms] | late ticks | view frames/s | "
        "app CPU/session | view process CPU | memory/session [MiB] | load |",
        "|---:|:---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        view = f"{r['view_rate_hz']:g} Hz" if r["viser"] else "off"
        frames = f"{r['view_frames_per_s']:.1f}" if r["viser"] else "-"
        vcpu = f"{r['view_cpu']:.0%}" if r["viser"] else "-"
        lines.append(
            f"| {r['sessions']} | {view} | {r['p99_ms']:.1f} | {r['ref_p99_ms']:.1f} | "
            f"{r['missed_late'] / max(r['n_ticks'], 1):.0%} | {frames} | "
            f"{r['cpu_per_session']:.1%} | {vcpu} | {r['mem_per_session_mib']:.1f} | "
            f"{r['load_avg']:.1f} |"
        )
    return "\n".join(lines)


def stored_rows(stored: list[dict[str, Any]] | dict[str, Any]) -> list[dict[str, Any]]:
    """The :func:`run_case` rows of a ``--json`` file or of a bench report (its realtime section).

    Raises:
        KeyError: A report without the realtime section's rows.
    """
    if isinstance(stored, list):
        return stored
    rows: list[dict[str, Any]] = stored["sections"]["realtime"]["raw"]
    return rows


#: Share of a core the live loop may use at capacity (headroom for bursts, GC, page loads).
CORE_BUDGET = 0.75


def capacity(rows: list[dict[str, Any]], budget: float = CORE_BUDGET) -> tuple[int, str]:
    """Live sessions with a 3-D view the server holds at 50 Hz, from stored rows (``--json``).

    The tick loop, the teach sockets and the view relay share the app process's one core (GIL),
    and the views' rendering has the view process's core: each may spend ``budget`` of it. The
    costs are taken per unit of work from the largest 3-D view case that kept its ticks (at most
    5 % late): the app's CPU per session-tick (its ticks, their sockets and relayed frames) and
    the view process's CPU per view frame, at 50 ticks and ``view_rate_hz`` frames a second per
    session. (Per unit of work, not per wall second: a process starved on a busy machine ticks
    less, so its CPU share says what it was given, its CPU per tick what it needs.)

    Returns:
        (sessions, how they were derived).
    """
    ok = [r for r in rows if r["viser"] and r["missed_late"] <= 0.05 * r["n_ticks"]]
    if not ok:
        raise ValueError("no 3-D view case kept its ticks; measure with fewer sessions")
    r = max(ok, key=lambda row: row["sessions"])
    app = budget / (r["cpu_us_per_tick"] * 1e-6 / DT)
    view = budget / (r["view_cpu_us_per_frame"] * 1e-6 * r["view_rate_hz"])
    n = int(min(app, view))
    how = (
        f"{r['sessions']} sessions, views at {r['view_rate_hz']:g} Hz: app process "
        f"{r['cpu_us_per_tick']:.0f} µs of CPU per session-tick -> {app:.0f}; view process "
        f"{r['view_cpu_us_per_frame']:.0f} µs per view frame -> {view:.0f}; budget "
        f"{budget:.0%} of a core each; load average {r['load_avg']:.1f}"
    )
    return n, how


def main(argv: list[str] | None = None) -> None:
    """Print the live-loop table (every case in :data:`CASES`, or the ones asked for).

    ``python -m coachlab.bench.live [seconds] [--cases 1,10,50v] [--view-rate HZ] [--json FILE]``
    (a case is a session count, ``v`` for 3-D views on); ``--json`` stores the rows.
    """
    import argparse  # noqa: PLC0415

    parser = argparse.ArgumentParser(prog="python -m coachlab.bench.live")
    parser.add_argument("seconds", nargs="?", type=float, default=6.0)
    parser.add_argument("--cases", default=None, help="e.g. 1v,10v,50v (default: all)")
    parser.add_argument("--view-rate", type=float, default=50.0, help="3-D view frames/s")
    parser.add_argument("--json", default=None, help="write the rows to this file")
    parser.add_argument("--render", nargs="+", default=None, help="print stored rows as markdown")
    parser.add_argument(
        "--capacity", nargs="+", default=None, help="print the capacity (least over the runs)"
    )
    args = parser.parse_args(argv)
    if args.capacity:
        runs = [capacity(stored_rows(json.loads(Path(f).read_text()))) for f in args.capacity]
        for f, (n, how) in zip(args.capacity, runs, strict=True):
            print(f"{f}: {n} live sessions with a 3-D view ({how})")
        print(f"capacity: {min(n for n, _ in runs)}")
        return
    if args.render:
        print(markdown_table([r for f in args.render for r in json.loads(Path(f).read_text())]))
        return
    cases = CASES
    if args.cases:
        cases = tuple((int(c.rstrip("v")), c.endswith("v")) for c in args.cases.split(","))
    print(f"live loop at 50 Hz, {args.seconds:.0f} s per case, SQLite log on, clients in a process")
    print("ref = empty asyncio loop sleeping to 50 Hz deadlines in its own process, same time")
    print(f"3-D views at most {args.view_rate:g} frames/s; machine load {os.getloadavg()[0]:.1f}")
    print(HEADER)
    rows = []
    for n, viser in cases:
        row = run_case(n, args.seconds, viser=viser, view_rate_hz=args.view_rate)
        rows.append(row)
        print(_row(row), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
