"""Background batched writer: rows go to a separate writer process, so a tick never waits.

Why a process: the SQLAlchemy work of a batch (statement compilation, parameter processing,
the commit) is milliseconds of pure Python. In a thread it holds the GIL that long, and the
realtime loop, which needs the GIL back after every ``epoll`` wake-up, waited up to the GIL's
5 ms switch interval per hand-over (measured: tick p99 54 ms with 10 sessions; see
``docs/performance.md``). In its own process the writer has its own GIL.

How it works:

- :meth:`BatchWriter.insert` / :meth:`BatchWriter.update_session` pickle the row right away (a
  few microseconds, so later mutation of the dict cannot change what is logged) and append the
  bytes to a deque. They never block and never do I/O.
- A supervisor thread wakes every ``max_delay`` seconds (or at once on :meth:`flush` /
  :meth:`close`), joins what is queued into one message and sends it down a pipe; its GIL time is
  a few tens of microseconds per wake-up.
- The writer process writes each message in one transaction (children in foreign-key order,
  then session updates) and acknowledges it; the supervisor keeps every message until its
  acknowledgement, so :meth:`flush` means "on disk".
- If the writer process dies, the supervisor logs it, counts it in :attr:`n_deaths`, starts a
  new one and re-sends the unacknowledged messages (up to ``max_restarts`` times; after that
  :attr:`error` says why logging stopped). A batch that fails on a duplicate (a message re-sent
  after a death between commit and acknowledgement) is retried row by row, skipping duplicates.

Durability: a graceful shutdown (:meth:`close`) writes everything. If the server process is
killed (SIGKILL), the writer process still writes every message it has received, so what is lost
is what was queued but not yet sent: at most ``max_delay`` (0.25 s) of rows. If both processes are
killed at once, the transaction in flight goes too: at most about two batches (0.5 s). The writer
process ignores SIGINT/SIGTERM and exits when its pipe closes, so a Ctrl-C to the process group
does not cut the flush short.

In-memory SQLite (``sqlite://``) cannot be shared with another process; for it, and with
``in_process=True``, the same batches are written by the supervisor thread instead.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from multiprocessing.connection import Connection, wait
from typing import Any

from sqlalchemy import Engine, insert, update
from sqlalchemy.exc import IntegrityError

from coachlab.storage.models import Base, TeachingSessionRow

log = logging.getLogger(__name__)

_PROTOCOL = pickle.HIGHEST_PROTOCOL
#: An operation, as pickled: ("i", table class, row) or ("u", session id, values).
Op = tuple[str, Any, dict[str, Any]]


# ---------------------------------------------------------------------- the writing itself


def _table_rank() -> dict[Any, int]:
    """Insert order: parents before children (SQLAlchemy's dependency sort of every table)."""
    return {t: i for i, t in enumerate(Base.metadata.sorted_tables)}


def write_ops(engine: Engine, ops: list[Op]) -> tuple[int, int]:
    """Write operations in one transaction; returns ``(n_written, n_failed)``.

    Inserts go first, grouped per table in foreign-key order (one executemany each), then the
    session updates in arrival order. On an integrity error (typically a re-sent duplicate) the
    batch is retried one row at a time in savepoints, so one bad row does not drop the others.
    """
    rows: dict[Any, list[dict[str, Any]]] = {}
    updates: list[tuple[str, dict[str, Any]]] = []
    for kind, target, values in ops:
        if kind == "i":
            rows.setdefault(target, []).append(values)
        else:
            updates.append((target, values))
    rank = _table_rank()
    tables = sorted(rows, key=lambda t: rank.get(t.__table__, len(rank)))
    try:
        with engine.begin() as conn:
            for table in tables:
                conn.execute(insert(table), rows[table])
            for session_id, values in updates:
                conn.execute(
                    update(TeachingSessionRow)
                    .where(TeachingSessionRow.id == session_id)
                    .values(**values)
                )
        return len(ops), 0
    except IntegrityError:
        log.warning("batch of %d operations hit an integrity error; writing row by row", len(ops))
    n_ok = n_bad = 0
    with engine.begin() as conn:
        for table in tables:
            for row in rows[table]:
                try:
                    with conn.begin_nested():
                        conn.execute(insert(table), [row])
                    n_ok += 1
                except IntegrityError:
                    n_bad += 1
        for session_id, values in updates:
            conn.execute(
                update(TeachingSessionRow)
                .where(TeachingSessionRow.id == session_id)
                .values(**values)
            )
            n_ok += 1
    return n_ok, n_bad


def _writer_main(read_fd: int, write_fd: int) -> None:
    """Writer process: write each message, acknowledge ``(last_seq, n_ok, n_bad, error)``.

    The first message is the database URL (sent over the pipe, not the command line, so a
    password never shows in ``ps``). An empty message or the pipe's end stops the process.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop (pipe EOF)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, format="coachlab-db-writer: %(message)s")
    from coachlab.storage.db import open_engine  # noqa: PLC0415

    inbox, outbox = Connection(read_fd, writable=False), Connection(write_fd, readable=False)
    try:
        engine = open_engine(inbox.recv_bytes().decode())
    except EOFError:
        return
    try:
        while True:
            try:
                message = inbox.recv_bytes()
            except EOFError:
                return
            if not message:  # stop request
                return
            last_seq, blobs = pickle.loads(message)
            try:
                n_ok, n_bad = write_ops(engine, [pickle.loads(b) for b in blobs])
                error = None
            except Exception as exc:  # noqa: BLE001 - report the batch, keep the process
                log.exception("database batch of %d operations failed", len(blobs))
                n_ok, n_bad, error = 0, len(blobs), f"{type(exc).__name__}: {exc}"
            outbox.send((last_seq, n_ok, n_bad, error))
    finally:
        engine.dispose()


def _is_shareable(engine: Engine) -> bool:
    """Whether another process can open the same database (not in-memory SQLite)."""
    url = engine.url
    if url.get_backend_name() != "sqlite":
        return True
    database = url.database or ""
    return database not in ("", ":memory:") and "mode=memory" not in str(url.query)


# ---------------------------------------------------------------------- the producer side


class BatchWriter:
    """Writes queued rows in batches in a writer process (see the module docstring).

    Attributes:
        engine: The database (the writer process opens its own engine on the same URL).
        max_batch: Largest number of operations sent as one message / transaction.
        max_delay: Longest time an operation waits in this process before it is sent [s].
        n_written: Rows written (and acknowledged) so far.
        n_batches: Transactions committed so far.
        n_errors: Rows that could not be written (failed batches, duplicates, lost on give-up).
        n_deaths: Times the writer process died and was restarted.
        error: Why logging stopped for good, or None.
    """

    def __init__(
        self,
        engine: Engine,
        *,
        max_batch: int = 2000,
        max_delay: float = 0.25,
        in_process: bool | None = None,
        max_restarts: int = 3,
    ) -> None:
        """Start the writer process (or thread) on ``engine``.

        Args:
            engine: The database to write to.
            max_batch: Largest number of operations per transaction.
            max_delay: Longest time an operation waits before it is sent [s].
            in_process: Write from a thread of this process instead of a writer process; None
                picks the process unless the database is in-memory SQLite.
            max_restarts: Writer process deaths tolerated before giving up.
        """
        self.engine = engine
        self.max_batch = max_batch
        self.max_delay = max_delay
        self.max_restarts = max_restarts
        self.is_in_process = not _is_shareable(engine) if in_process is None else in_process
        self.n_written = 0
        self.n_batches = 0
        self.n_errors = 0
        self.n_deaths = 0
        self.error: str | None = None
        self._queue: deque[bytes] = deque()
        self._seq = 0  # operations queued (the last one's sequence number)
        self._sent_seq = 0
        self._acked_seq = 0
        self._pending: deque[tuple[int, bytes]] = deque()  # sent, not yet acknowledged
        self._cond = threading.Condition()
        self._closed = False
        self._stopping = False
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self._proc: subprocess.Popen[bytes] | None = None
        self._send: Connection | None = None  # messages to the writer process
        self._conn: Connection | None = None  # its acknowledgements
        if not self.is_in_process:
            self._spawn()
        self._thread = threading.Thread(target=self._run, name="coachlab-db-writer", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ producer API

    def insert(self, table: type[Base], row: dict[str, Any]) -> None:
        """Queue one row for ``table`` (never blocks).

        Raises:
            RuntimeError: After :meth:`close`.
        """
        self._put(("i", table, row))

    def update_session(self, session_id: str, **values: Any) -> None:
        """Queue an update of a teaching session's row (never blocks)."""
        self._put(("u", session_id, values))

    def _put(self, op: Op) -> None:
        if self._closed:
            raise RuntimeError("the writer is closed")
        blob = pickle.dumps(op, _PROTOCOL)
        with self._cond:  # uncontended: a few hundred nanoseconds
            self._seq += 1
            self._queue.append(blob)

    @property
    def backlog(self) -> int:
        """Operations queued or sent but not yet written."""
        return self._seq - self._acked_seq

    @property
    def pid(self) -> int | None:
        """The writer process's id (None when writing in-process)."""
        return None if self._proc is None else int(self._proc.pid)

    @property
    def is_alive(self) -> bool:
        """Whether rows are still being written (False after a give-up or close)."""
        return self.error is None and not self._closed and self._thread.is_alive()

    def flush(self, timeout: float | None = 10.0) -> bool:
        """Wait until everything queued before this call is written; False on timeout/failure."""
        with self._cond:
            target = self._seq
        self._wake()
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._acked_seq < target:
                if self.error is not None or not self._thread.is_alive():
                    return False
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(0.1 if left is None else min(left, 0.1))
            # Rows dropped after the writer gave up count as acknowledged: still a failure.
            return self.error is None

    def close(self, timeout: float = 30.0) -> None:
        """Flush, stop the writer and refuse further rows (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.flush(timeout)
        self._stopping = True
        self._wake()
        self._thread.join(timeout)
        with contextlib.suppress(OSError):
            os.close(self._wake_r)
        with contextlib.suppress(OSError):
            os.close(self._wake_w)
        if self.backlog:
            log.error("writer closed with %d operations not written", self.backlog)

    # ------------------------------------------------------------------ supervisor thread

    def _wake(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._wake_w, b"x")

    def _spawn(self) -> None:
        # A plain subprocess rather than multiprocessing's spawn: that would re-import the
        # parent's __main__ (breaking scripts without a main guard); fork is unsafe with threads.
        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()
        cmd = [sys.executable, "-m", "coachlab.storage.writer", str(to_child_r), str(from_child_w)]
        proc = subprocess.Popen(cmd, pass_fds=(to_child_r, from_child_w), stdin=subprocess.DEVNULL)
        os.close(to_child_r)
        os.close(from_child_w)
        self._proc = proc
        self._send = Connection(to_child_w, readable=False)
        self._conn = Connection(from_child_r, writable=False)
        self._send.send_bytes(self.engine.url.render_as_string(hide_password=False).encode())

    def _take(self) -> list[bytes]:
        with self._cond:
            n = min(len(self._queue), self.max_batch)
            return [self._queue.popleft() for _ in range(n)]

    def _run(self) -> None:
        try:
            self._loop()
        except Exception:  # noqa: BLE001 - report, never die silently
            self.error = "writer supervisor crashed (see log)"
            log.exception("database writer supervisor crashed")
        finally:
            with self._cond:
                self._cond.notify_all()

    def _loop(self) -> None:
        next_send = time.monotonic() + self.max_delay
        while True:
            timeout = max(0.0, next_send - time.monotonic())
            waitables: list[Any] = [self._wake_r]
            if self._conn is not None:
                waitables.append(self._conn)
            ready = wait(waitables, timeout)
            if self._wake_r in ready:
                os.read(self._wake_r, 4096)
            if self._conn is not None and self._conn in ready:
                self._read_acks()
            if self._wake_r in ready or time.monotonic() >= next_send:
                self._send_queued()
                next_send = time.monotonic() + self.max_delay
            if self._stopping and not self._queue and self._acked_seq >= self._sent_seq:
                break
            if self.error is not None:
                self._drop_all()
                if self._stopping:
                    break
        if self._send is not None and self._conn is not None and self._proc is not None:
            with contextlib.suppress(OSError):
                self._send.send_bytes(b"")
            try:
                self._proc.wait(10)
            except subprocess.TimeoutExpired:
                log.error("writer process did not exit; killing it")
                self._proc.kill()
            self._send.close()
            self._conn.close()

    def _send_queued(self) -> None:
        while self.error is None:
            blobs = self._take()
            if not blobs:
                return
            with self._cond:
                last_seq = self._sent_seq + len(blobs)
                self._sent_seq = last_seq
            message = pickle.dumps((last_seq, blobs), _PROTOCOL)
            if self._send is None:
                self._write_here(last_seq, message)
                continue
            self._pending.append((last_seq, message))
            try:
                self._send.send_bytes(message)
            except OSError:
                self._on_death()  # re-sends everything pending, this message included

    def _write_here(self, last_seq: int, message: bytes) -> None:
        _, blobs = pickle.loads(message)
        try:
            n_ok, n_bad = write_ops(self.engine, [pickle.loads(b) for b in blobs])
        except Exception:  # noqa: BLE001 - a failed batch must not kill the writer
            log.exception("database batch of %d operations failed", len(blobs))
            n_ok, n_bad = 0, len(blobs)
        self._ack(last_seq, n_ok, n_bad)

    def _ack(self, last_seq: int, n_ok: int, n_bad: int) -> None:
        with self._cond:
            self._acked_seq = max(self._acked_seq, last_seq)
            self.n_written += n_ok
            self.n_errors += n_bad
            self.n_batches += 1
            self._cond.notify_all()

    def _read_acks(self) -> None:
        assert self._conn is not None
        try:
            while self._conn.poll():
                last_seq, n_ok, n_bad, error = self._conn.recv()
                while self._pending and self._pending[0][0] <= last_seq:
                    self._pending.popleft()
                if error is not None:
                    log.error("database batch failed in the writer process: %s", error)
                self._ack(last_seq, n_ok, n_bad)
        except (EOFError, OSError):
            self._on_death()

    def _on_death(self) -> None:
        assert self._proc is not None and self._send is not None and self._conn is not None
        try:
            code = self._proc.wait(5)
        except subprocess.TimeoutExpired:  # its pipe broke but it lives on: end it
            self._proc.kill()
            code = self._proc.wait()
        self.n_deaths += 1
        self._send.close()
        self._conn.close()
        self._send = self._conn = None
        if self.n_deaths > self.max_restarts:
            self.error = f"writer process died {self.n_deaths} times (last exit code {code})"
            log.error("%s; session logging stopped", self.error)
            return
        log.error(
            "writer process died (exit code %s); restarting it and re-sending %d batches",
            code,
            len(self._pending),
        )
        self._spawn()
        assert self._send is not None
        for _, message in list(self._pending):
            try:
                self._send.send_bytes(message)
            except OSError:
                self._on_death()
                return

    def _drop_all(self) -> None:
        with self._cond:
            lost = self._seq - self._acked_seq
            self._queue.clear()
            self._pending.clear()
            self.n_errors += lost
            self._acked_seq = self._sent_seq = self._seq
            self._cond.notify_all()
        if lost:
            log.error("dropped %d operations: %s", lost, self.error)


if __name__ == "__main__":  # the writer process: python -m coachlab.storage.writer R W
    _writer_main(int(sys.argv[1]), int(sys.argv[2]))
