"""Background batched writer: a thread drains a queue into the database, so a tick never waits.

Producers call :meth:`BatchWriter.insert` / :meth:`BatchWriter.update` from any thread (the
realtime loop included); both only append to an unbounded queue. The writer thread takes up to
``max_batch`` operations at a time (or whatever arrived within ``max_delay``), writes them in one
transaction with executemany inserts, and commits. :meth:`flush` waits until everything queued so
far is on disk; :meth:`close` flushes and stops the thread (graceful shutdown loses nothing).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import Engine, insert, update

from coachlab.storage.models import TABLE_ORDER, Base, TeachingSessionRow

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Insert:
    table: type[Base]
    row: dict[str, Any]


@dataclass(frozen=True)
class _UpdateSession:
    session_id: str
    values: dict[str, Any]


@dataclass
class _Flush:
    done: threading.Event = field(default_factory=threading.Event)


_STOP = object()


class BatchWriter:
    """Thread that writes queued rows in batches (see the module docstring).

    Attributes:
        n_written: Rows written so far.
        n_batches: Transactions committed so far.
        n_errors: Batches that failed (logged; the rows of a failed batch are dropped).
    """

    def __init__(self, engine: Engine, *, max_batch: int = 2000, max_delay: float = 0.25) -> None:
        """Start the writer thread on ``engine``."""
        self.engine = engine
        self.max_batch = max_batch
        self.max_delay = max_delay
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.n_written = 0
        self.n_batches = 0
        self.n_errors = 0
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="coachlab-db-writer", daemon=True)
        self._thread.start()

    def insert(self, table: type[Base], row: dict[str, Any]) -> None:
        """Queue one row for ``table`` (never blocks).

        Raises:
            RuntimeError: After :meth:`close`.
        """
        if self._closed:
            raise RuntimeError("the writer is closed")
        self._queue.put(_Insert(table, row))

    def update_session(self, session_id: str, **values: Any) -> None:
        """Queue an update of a teaching session's row (never blocks)."""
        if self._closed:
            raise RuntimeError("the writer is closed")
        self._queue.put(_UpdateSession(session_id, values))

    @property
    def backlog(self) -> int:
        """Operations queued but not yet taken by the thread (approximate)."""
        return self._queue.qsize()

    def flush(self, timeout: float | None = 10.0) -> bool:
        """Wait until everything queued before this call is written; False on timeout."""
        if not self._thread.is_alive():
            return self._queue.empty()
        marker = _Flush()
        self._queue.put(marker)
        return marker.done.wait(timeout)

    def close(self, timeout: float = 30.0) -> None:
        """Flush, stop the thread and refuse further rows (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            batch = [self._queue.get()]
            if not isinstance(batch[0], _Flush) and batch[0] is not _STOP:
                # Let a batch accumulate with one sleep instead of waking on every row: each
                # wake-up competes for the GIL with the realtime loop.
                time.sleep(self.max_delay)
            while len(batch) < self.max_batch and batch[-1] is not _STOP:
                try:
                    batch.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            self._write([op for op in batch if isinstance(op, _Insert | _UpdateSession)])
            for op in batch:
                if isinstance(op, _Flush):
                    op.done.set()
            if batch[-1] is _STOP:
                # Drain anything queued concurrently with close().
                rest: list[Any] = []
                while True:
                    try:
                        rest.append(self._queue.get_nowait())
                    except queue.Empty:
                        break
                self._write([op for op in rest if isinstance(op, _Insert | _UpdateSession)])
                for op in rest:
                    if isinstance(op, _Flush):
                        op.done.set()
                return

    def _write(self, ops: list[_Insert | _UpdateSession]) -> None:
        if not ops:
            return
        rows: dict[type[Base], list[dict[str, Any]]] = defaultdict(list)
        updates: list[_UpdateSession] = []
        for op in ops:
            if isinstance(op, _Insert):
                rows[op.table].append(op.row)
            else:
                updates.append(op)
        try:
            with self.engine.begin() as conn:
                for table in TABLE_ORDER:
                    if rows.get(table):
                        conn.execute(insert(table), rows[table])
                for up in updates:
                    conn.execute(
                        update(TeachingSessionRow)
                        .where(TeachingSessionRow.id == up.session_id)
                        .values(**up.values)
                    )
            self.n_written += sum(len(r) for r in rows.values()) + len(updates)
            self.n_batches += 1
        except Exception:  # noqa: BLE001 - a failed batch must not kill the writer thread
            self.n_errors += 1
            log.exception("database batch of %d operations failed", len(ops))
