"""Real time: the live loop at 1, 10, 50 and 100 sessions beside the empty reference loop.

Calls :func:`coachlab.bench.live.run_case` (the real app in a uvicorn thread, clients in their
own process, the reference loop in a third process at the same time; see that module) for
every case of :data:`CASES` and states each figure against that reference: tick lateness
p50 / p99 / max and missed ticks, and the key frame -> policy update latency in ticks.
"""

from __future__ import annotations

from typing import Any

from coachlab.bench.live import DT, capacity, run_case
from coachlab.bench.report import ratio, section

#: (sessions, 3-D view on) measured in the full run (issues 13 and 16).
CASES: tuple[tuple[int, bool], ...] = tuple(
    (n, view) for view in (False, True) for n in (1, 10, 50, 100)
)
QUICK_CASES: tuple[tuple[int, bool], ...] = ((1, False),)
#: Seconds per case (live.py's default is 6).
SECONDS = 6.0
QUICK_SECONDS = 1.5


def row(r: dict[str, Any]) -> dict[str, Any]:
    """One table row from :func:`run_case`'s result, with the ratios and the targets."""
    tick_ms = DT * 1e3
    n = r["sessions"]
    p99_ratio = ratio(r["p99_ms"], r["ref_p99_ms"])
    target = []
    if n == 50:
        target.append(f"no missed: {'met' if r['missed_late'] == 0 else 'missed'}")
        target.append(f"p99 <= 1.2 x ref: {'met' if p99_ratio <= 1.2 else 'missed'}")
    if n == 10:
        target.append(f"p99 <= 2 ms: {'met' if r['p99_ms'] <= 2.0 else 'missed'}")
    key_ticks_p99 = r["key_p99_ms"] / tick_ms
    target.append(f"key within a tick at p99: {'met' if key_ticks_p99 <= 1 else 'missed'}")
    return {
        "sessions": n,
        "view": "3-D" if r["viser"] else "off",
        "p50_ms": r["p50_ms"],
        "p99_ms": r["p99_ms"],
        "max_ms": r["max_ms"],
        "ref_p99_ms": r["ref_p99_ms"],
        "ref_max_ms": r["ref_max_ms"],
        "ratio": p99_ratio,
        "max_ratio": ratio(r["max_ms"], r["ref_max_ms"]),
        "missed": f"{r['missed_late']}/{r['n_ticks']}",
        "key_p50_ticks": r["key_p50_ms"] / tick_ms,
        "key_p99_ticks": key_ticks_p99,
        "n_keys": r["n_keys"],
        "msgs_per_s": r["msgs_per_s"],
        "view_frames_per_s": r["view_frames_per_s"],
        "view_frames_per_s_min": r.get("view_frames_per_s_min", float("nan")),
        "cpu_per_session": 100 * r["cpu_per_session"],
        "cpu_us_per_tick": r["cpu_us_per_tick"],
        "view_cpu_us_per_frame": r["view_cpu_us_per_frame"],
        "view_cpu_per_view": 100 * r["view_cpu"] / n if r["viser"] else float("nan"),
        "mem_per_session_mib": r["mem_per_session_mib"],
        "view_rss_mib": r["view_rss_mib"] if r["viser"] else float("nan"),
        "targets": "; ".join(target),
    }


def run(quick: bool) -> dict[str, Any]:
    """Every case, one after the other."""
    seconds = QUICK_SECONDS if quick else SECONDS
    cases = QUICK_CASES if quick else CASES
    raw = [run_case(n, seconds, viser=viser) for n, viser in cases]
    rows = [row(r) for r in raw]
    try:
        n_capacity, how = capacity(raw)
        capacity_note = (
            f"Capacity (`coachlab.bench.live.capacity` over these rows, the default of "
            f"`COACHLAB_MAX_SESSIONS`): {n_capacity} live sessions with a 3-D view ({how})."
        )
    except ValueError as exc:
        capacity_note = f"Capacity: not derived ({exc})."
    command = "python -m coachlab.bench --only realtime" + (" --quick" if quick else "")
    result = section(
        "Real time: the 50 Hz live loop",
        command,
        f"an empty asyncio loop (same loop type) sleeping to 50 Hz deadlines in its own process "
        f"during the same {seconds:g} s as each case (`bench/live.py`).",
        [
            ("sessions", "sessions"),
            ("view", "view"),
            ("p50_ms", "tick late p50 [ms]"),
            ("p99_ms", "p99 [ms]"),
            ("max_ms", "max [ms]"),
            ("ref_p99_ms", "ref p99 [ms]"),
            ("ref_max_ms", "ref max [ms]"),
            ("ratio", "p99 / ref p99"),
            ("max_ratio", "max / ref max"),
            ("missed", "late > 1 tick / ticks"),
            ("key_p50_ticks", "key -> policy p50 [ticks]"),
            ("key_p99_ticks", "p99 [ticks]"),
            ("n_keys", "keys"),
            ("msgs_per_s", "states/s per client"),
            ("view_frames_per_s", "3-D frames/s per client"),
            ("view_frames_per_s_min", "slowest client's 3-D frames/s"),
            ("cpu_per_session", "server CPU per session [%]"),
            ("cpu_us_per_tick", "server CPU per session-tick [µs]"),
            ("view_cpu_per_view", "view process CPU per view [%]"),
            ("view_cpu_us_per_frame", "view process CPU per 3-D frame [µs]"),
            ("mem_per_session_mib", "memory per session [MiB]"),
            ("view_rss_mib", "view process RSS [MiB]"),
            ("targets", "targets (issue 16)"),
        ],
        [*rows],
        [
            "Key -> policy: a key frame's arrival at the server to the tick that applied the "
            "correction (server clock), in 20 ms ticks.",
            "3-D view: a viser client connected to every session's view through the app's relay "
            "(`/view/{session}`) reads every frame; every view is a client-scoped scene of the "
            "one viser server in the view process (`server/view.py`). Rates per client are "
            "counted from its first message to its last. CPU: share of one core over the case's "
            "wall time (server: the app process, ticks, sockets and relay; view process: all "
            "views, divided by their number). Memory per session: the app's RSS growth since "
            "before the first session plus the whole view process, over the sessions.",
            capacity_note,
        ],
    )
    result["raw"] = raw  # every measured figure of every case (capacity is derived from them)
    return result
