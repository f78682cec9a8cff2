"""Storage: rows/s the log writer sustains on SQLite (WAL) and PostgreSQL, with no tick blocked.

Two measurements per database, each beside its reference:

- **Throughput**: ``n`` step-sample rows (the live loop's most frequent row) queued on a
  :class:`~coachlab.storage.writer.BatchWriter` as fast as this process can, then
  :meth:`~coachlab.storage.writer.BatchWriter.flush` (every row committed); rows/s = n / wall.
  Reference: the same rows written synchronously in this process, in the writer's batch size,
  through SQLAlchemy Core on the same database (what the server would do without the writer),
  measured right before.
- **No tick blocked**: a 50 Hz asyncio loop (sleep to each deadline, like the live loop) that
  queues ``n`` rows on the writer in every tick, for each ``n`` in :data:`ROWS_PER_TICK`,
  against the same loop queuing nothing, alternating with it in the same process. Lateness =
  tick start minus its deadline; the ratio of the p99s is what the writer's load adds to a
  tick. The highest offered rate that adds no tick late by more than a period (and with the
  writer keeping up) is stated against what 100 live sessions log.

PostgreSQL runs in a throwaway cluster (:mod:`coachlab.bench.pgcluster`, the tests' too: ``initdb``
in a temp folder, loopback only, fsync on); it is skipped, with the reason, when its binaries or
the ``psycopg`` driver are missing.
"""

from __future__ import annotations

import asyncio
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from coachlab.bench.pgcluster import PostgresMissing, throwaway_postgres
from coachlab.bench.report import ratio, section
from coachlab.storage.db import open_engine
from coachlab.storage.models import StepSampleRow, TeachingSessionRow
from coachlab.storage.writer import BatchWriter

DT = 0.02
#: What 100 live sessions log [rows/s]: one step sample per 10 steps (SessionConfig.sample_every)
#: at 50 Hz = 5 rows/s each; their keys (a few per second at most) are left out.
LIVE_ROWS_PER_S = 100 * 5.0
#: Rows queued per 50 Hz tick in the blocking test: 500, 2,500, 5,000, 10,000 and 20,000 rows/s
#: (1x, 5x, 10x, 20x and 40x what 100 live sessions log; the last near SQLite's throughput).
ROWS_PER_TICK = (10, 50, 100, 200, 400)
QUICK_ROWS_PER_TICK = (50,)
#: Length of each alternating chunk of the blocking test, loaded and not [s].
CHUNK = 0.5


def _session_row(sid: str) -> dict[str, Any]:
    return {
        "id": sid, "created_at": 0.0, "task": "cartpole", "agent": "coach", "mode": "teach",
        "seed": 1, "config": {}, "code_version": "bench", "status": "live", "n_episodes": 0,
    }  # fmt: skip


def _sample_row(sid: str, i: int) -> dict[str, Any]:
    return {"session_id": sid, "frame_id": i, "i_episode": 0, "step": i,
            "state": [0.01 * i, 0.1, 0.2, 0.3], "action": [1.5], "h": [0.0],
            "cost_so_far": float(-i)}  # fmt: skip


def direct_rows_per_second(url: str, n_rows: int, batch: int) -> float:
    """Reference: the rows written synchronously in this process, ``batch`` per transaction."""
    from sqlalchemy import insert

    engine = open_engine(url)
    sid = "direct"
    with engine.begin() as conn:
        conn.execute(insert(TeachingSessionRow), [_session_row(sid)])
    rows = [_sample_row(sid, i) for i in range(n_rows)]
    start = time.perf_counter()
    for lo in range(0, n_rows, batch):
        with engine.begin() as conn:
            conn.execute(insert(StepSampleRow), rows[lo : lo + batch])
    elapsed = time.perf_counter() - start
    engine.dispose()
    return n_rows / elapsed


def writer_rows_per_second(url: str, n_rows: int) -> tuple[float, int]:
    """Rows/s through a BatchWriter (queue all, flush = committed) and its batch size."""
    engine = open_engine(url)
    writer = BatchWriter(engine)
    sid = "writer"
    writer.insert(TeachingSessionRow, _session_row(sid))
    if not writer.flush(30):
        raise RuntimeError(f"the writer did not start: {writer.error}")
    start = time.perf_counter()
    for i in range(n_rows):
        writer.insert(StepSampleRow, _sample_row(sid, i))
    if not writer.flush(300):
        raise RuntimeError(f"the writer did not flush: {writer.error}")
    elapsed = time.perf_counter() - start
    batch = writer.max_batch
    writer.close()
    engine.dispose()
    if writer.n_errors:
        raise RuntimeError(f"{writer.n_errors} rows were not written")
    return n_rows / elapsed, batch


async def _ticks(seconds: float, work: Callable[[int], None] | None) -> list[float]:
    """A 50 Hz loop sleeping to each deadline; lateness [s] of every tick; ``work(tick)`` in it."""
    clock = time.perf_counter
    late: list[float] = []
    next_t = clock()
    end = next_t + seconds
    tick = 0
    while next_t < end:
        next_t += DT
        delay = next_t - clock()
        if delay > 0:
            await asyncio.sleep(delay)
        late.append(clock() - next_t)
        if work is not None:
            work(tick)
        tick += 1
    return late


def tick_lateness(url: str, rows_per_tick: int, seconds: float) -> dict[str, Any]:
    """The loop alone and while queuing ``rows_per_tick`` rows per tick, in alternating chunks.

    The two alternate every ``CHUNK`` seconds (``seconds`` of each in all), so bursts of other
    jobs on the machine fall on both about equally.
    """
    engine = open_engine(url)
    writer = BatchWriter(engine)
    sid = f"ticks{rows_per_tick}"
    writer.insert(TeachingSessionRow, _session_row(sid))
    writer.flush(30)
    counter = iter(range(10**9))
    put_times: list[float] = []

    def queue_rows(_tick: int) -> None:
        t0 = time.perf_counter()
        for _ in range(rows_per_tick):
            writer.insert(StepSampleRow, _sample_row(sid, next(counter)))
        put_times.append(time.perf_counter() - t0)

    ref_parts: list[float] = []
    loaded_parts: list[float] = []
    for _ in range(max(1, round(seconds / CHUNK))):
        ref_parts += asyncio.run(_ticks(CHUNK, None))
        loaded_parts += asyncio.run(_ticks(CHUNK, queue_rows))
    ref, loaded = np.asarray(ref_parts), np.asarray(loaded_parts)
    backlog_at_end = writer.backlog
    start = time.perf_counter()
    writer.flush(120)
    drain = time.perf_counter() - start
    n_errors = writer.n_errors
    writer.close()
    engine.dispose()
    return {
        "ref_p99_ms": float(np.percentile(ref, 99) * 1e3),
        "ref_max_ms": float(ref.max() * 1e3),
        "p99_ms": float(np.percentile(loaded, 99) * 1e3),
        "max_ms": float(loaded.max() * 1e3),
        "missed": int((loaded > DT).sum()),
        "ref_missed": int((ref > DT).sum()),
        "n_ticks": int(loaded.size),
        "put_p99_ms": float(np.percentile(put_times, 99) * 1e3),
        "backlog": int(backlog_at_end),
        "drain_s": drain,
        "n_errors": int(n_errors),
        "max_delay": writer.max_delay,
    }


def measure(name: str, url: str, quick: bool) -> list[dict[str, Any]]:
    """Both measurements on one database: throughput, then the loop at each offered rate."""
    n_rows = 4000 if quick else 100_000
    writer_rate, batch = writer_rows_per_second(url, n_rows)
    direct_rate = direct_rows_per_second(url, n_rows, batch)
    rows = [
        {"database": name, "figure": f"writer throughput, {n_rows:,} rows queued at once",
         "value": writer_rate, "unit": "rows/s", "reference": direct_rate,
         "ref_unit": "rows/s, synchronous SQLAlchemy Core",
         "ratio": ratio(writer_rate, direct_rate), "extra": f"batch {batch}"},
    ]  # fmt: skip
    sustained = 0.0
    grid = QUICK_ROWS_PER_TICK if quick else ROWS_PER_TICK
    for per_tick in grid:
        ticks = tick_lateness(url, per_tick, 1.0 if quick else 4.0)
        rate = per_tick / DT
        kept_up = ticks["backlog"] <= 2 * rate * ticks["max_delay"]
        if ticks["missed"] <= ticks["ref_missed"] and kept_up:
            sustained = max(sustained, rate)
        rows.append(
            {"database": name, "figure": f"tick lateness p99 while queuing {rate:,.0f} rows/s",
             "value": ticks["p99_ms"], "unit": "ms", "reference": ticks["ref_p99_ms"],
             "ref_unit": "ms, same loop queuing nothing, alternating",
             "ratio": ratio(ticks["p99_ms"], ticks["ref_p99_ms"]),
             "extra": f"max {ticks['max_ms']:.1f} ms (ref {ticks['ref_max_ms']:.1f}); late > 1 "
                      f"tick: {ticks['missed']}/{ticks['n_ticks']} (ref {ticks['ref_missed']}); "
                      f"queuing p99 {ticks['put_p99_ms']:.2f} ms/tick; backlog at end "
                      f"{ticks['backlog']} rows, drained in {ticks['drain_s']:.2f} s; "
                      f"{ticks['n_errors']} rows lost"}
        )  # fmt: skip
    rows.append(
        {"database": name, "figure": "highest offered rate adding no tick late by > 1 period",
         "value": sustained, "unit": "rows/s", "reference": LIVE_ROWS_PER_S,
         "ref_unit": "rows/s, 100 live sessions' log", "ratio": ratio(sustained, LIVE_ROWS_PER_S),
         "extra": "late ticks with the load <= late ticks of the same loop without it, and the "
                  "writer kept up (backlog at the end within two batches' delay)"
                  + ("; the highest rate offered, so a lower bound"
                     if sustained == grid[-1] / DT else "")}
    )  # fmt: skip
    return rows


def run(quick: bool) -> dict[str, Any]:
    """SQLite (WAL) and, when available, PostgreSQL."""
    rows: list[dict[str, Any]] = []
    notes = []
    with tempfile.TemporaryDirectory() as tmp:
        rows += measure("SQLite (WAL, synchronous=FULL)", str(Path(tmp) / "bench.db"), quick)
    try:
        with throwaway_postgres(fsync=True, prefix="coachlab-bench-pg-") as url:
            rows += measure("PostgreSQL (throwaway cluster, fsync on)", url, quick)
    except PostgresMissing as exc:
        notes.append(f"PostgreSQL skipped: {exc}")
    except subprocess.CalledProcessError as exc:
        notes.append(f"PostgreSQL skipped: could not start a cluster ({exc})")
    notes.append(
        "A tick queues rows with BatchWriter.insert (pickling each row, a few µs); the writer "
        "process does the database work, so its batches do not hold this process's GIL."
    )
    command = "python -m coachlab.bench --only storage" + (" --quick" if quick else "")
    return section(
        "Storage: the log writer",
        command,
        "throughput: the same rows written synchronously in this process (SQLAlchemy Core, same "
        "batch size, same database) just after; tick lateness: the same 50 Hz asyncio loop "
        f"queuing nothing, in this process, alternating with the loaded loop every {CHUNK:g} s; "
        "sustained rate: what 100 live sessions log.",
        [
            ("database", "database"),
            ("figure", "figure"),
            ("value", "value"),
            ("unit", "unit"),
            ("reference", "reference"),
            ("ref_unit", "reference is"),
            ("ratio", "ratio"),
            ("extra", "details"),
        ],  # fmt: skip
        rows,
        notes,
    )
