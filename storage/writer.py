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
  :attr:`error` says why logging stopped).
- Rows share batches across sessions, so a batch that the database refuses because of its rows
  (a value the driver cannot bind, a constraint, a duplicate re-sent after a writer death) is
  written again with the bad rows isolated by bisection in savepoints: one poison row never
  costs another row. A batch that fails because the database is unreachable or busy is retried,
  with back-off, until it gets through: rows are never dropped for that (:attr:`retrying` says
  so meanwhile).
- Every operation has a sequence number (returned by :meth:`insert`); :attr:`stored_seq` and
  :meth:`is_stored` say which ones are in the database, so a client can be told its input is
  stored only once it is (see ``server/manager.py``).

Durability: a graceful shutdown (:meth:`close`) writes everything. If the server process is
killed (SIGKILL), the writer process still writes every message it has received, so what is lost
is what was queued but not yet sent: at most ``max_delay`` (0.25 s) of rows. If both processes are
killed at once, the transaction in flight goes too: at most about two batches (0.5 s). None of
what is lost was reported stored (:meth:`is_stored`). The writer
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
from bisect import bisect_right
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import Any

from sqlalchemy import Connection as Connection_
from sqlalchemy import Engine, insert, update
from sqlalchemy.exc import DBAPIError, DisconnectionError, OperationalError

from coachlab.storage.models import Base, TeachingSessionRow

log = logging.getLogger(__name__)

_PROTOCOL = pickle.HIGHEST_PROTOCOL
#: An operation, as pickled: ("i", table class, row) or ("u", session id, values).
Op = tuple[str, Any, dict[str, Any]]


# ---------------------------------------------------------------------- the writing itself


def _table_rank() -> dict[Any, int]:
    """Insert order: parents before children (SQLAlchemy's dependency sort of every table)."""
    return {t: i for i, t in enumerate(Base.metadata.sorted_tables)}


class TransientWriteError(Exception):
    """The database could not be reached or was busy: nothing was written; retry the batch."""


def _is_transient(exc: BaseException) -> bool:
    """Whether an error is about the database connection (retry) rather than a row (isolate).

    ``OperationalError`` is what the drivers raise for an unreachable, restarting or locked
    database (PEP 249); a connection SQLAlchemy found broken is flagged ``connection_invalidated``.
    Everything else — a value the driver cannot bind (``OverflowError``), a constraint
    (``IntegrityError``), a value the column type refuses (``DataError``, ``StatementError``) —
    belongs to the rows at hand.
    """
    if isinstance(exc, OperationalError | DisconnectionError):
        return True
    return isinstance(exc, DBAPIError) and bool(exc.connection_invalidated)


@dataclass
class _Insert:
    table: Any
    statement: Any
    rows: list[dict[str, Any]] = field(default_factory=list)
    index: list[int] = field(default_factory=list)  # each row's position in the batch


def _write_isolating(conn: Connection_, job: _Insert, failed: list[int]) -> None:
    """Insert a group of rows in a savepoint; on a row error, bisect until the bad rows are alone.

    k bad rows among n cost O(k log n) statements, so one poison row does not turn a batch of
    2000 into 2000 statements. The bad rows' batch positions are appended to ``failed``.

    Raises:
        TransientWriteError: The connection failed (nothing of this batch may be trusted).
    """
    try:
        with conn.begin_nested():
            conn.execute(job.statement, job.rows)
        return
    except Exception as exc:  # noqa: BLE001 - classify below: retry, bisect or give up the row
        if _is_transient(exc):
            raise TransientWriteError(str(exc)) from exc
        if len(job.rows) == 1:
            log.error(
                "dropped one %s row that the database refused (%s: %s): %r",
                job.table.__tablename__,
                type(exc).__name__,
                str(exc).splitlines()[0][:200] if str(exc) else "",
                _describe(job.rows[0]),
            )
            failed.extend(job.index)
            return
    half = len(job.rows) // 2
    for lo, hi in ((0, half), (half, len(job.rows))):
        part = _Insert(job.table, job.statement, job.rows[lo:hi], job.index[lo:hi])
        _write_isolating(conn, part, failed)


def _describe(row: dict[str, Any]) -> dict[str, Any]:
    """A short view of a refused row for the log (ids and the offending kinds of value)."""
    return {
        k: (v if isinstance(v, int | float | str | None) else type(v).__name__)
        for k, v in row.items()
    }


def _insert_for(engine: Engine, table: Any, *, is_resend: bool) -> Any:
    """The INSERT for ``table``; for a re-sent batch, one that skips rows already written.

    A batch is re-sent when the writer process died after its commit but before its
    acknowledgement; its rows are then already in the database, and a unique key (the session
    id, an input's ``(session_id, seq)``, an episode's number) says which. Only re-sent batches
    skip conflicts: in a first send a conflict is a real error, isolated and reported.
    """
    backend = engine.dialect.name
    if not is_resend or backend not in ("sqlite", "postgresql"):
        return insert(table)
    if backend == "sqlite":
        from sqlalchemy.dialects.sqlite import insert as dialect_insert  # noqa: PLC0415
    else:
        from sqlalchemy.dialects.postgresql import insert as dialect_insert  # noqa: PLC0415
    return dialect_insert(table).on_conflict_do_nothing()


def write_ops(engine: Engine, ops: list[Op], *, is_resend: bool = False) -> tuple[int, list[int]]:
    """Write operations in one transaction; returns ``(n_written, failed)``.

    Inserts go first, grouped per table in foreign-key order (one executemany each), then the
    session updates in arrival order. If the batch fails because of its rows (a value the
    driver cannot bind, a constraint, a duplicate re-sent after a writer death), it is written
    again in savepoints that isolate the bad rows (:func:`_write_isolating`): every other row —
    other sessions' rows above all — is written. ``failed`` lists the positions in ``ops`` of
    the operations that were not written.

    Args:
        engine: The database.
        ops: The batch.
        is_resend: The batch may have been written before (see :func:`_insert_for`).

    Raises:
        TransientWriteError: The database is unreachable or busy; nothing was written and the
            caller should retry the same batch later (rows are never dropped for this).
    """
    groups: dict[Any, _Insert] = {}
    updates: list[tuple[int, str, dict[str, Any]]] = []
    for i, (kind, target, values) in enumerate(ops):
        if kind == "i":
            if target not in groups:
                groups[target] = _Insert(target, _insert_for(engine, target, is_resend=is_resend))
            group = groups[target]
            group.rows.append(values)
            group.index.append(i)
        else:
            updates.append((i, target, values))
    rank = _table_rank()
    jobs = sorted(groups.values(), key=lambda g: rank.get(g.table.__table__, len(rank)))
    try:
        with engine.begin() as conn:
            for job in jobs:
                conn.execute(job.statement, job.rows)
            for _, session_id, values in updates:
                conn.execute(_session_update(session_id, values))
        return len(ops), []
    except Exception as exc:  # noqa: BLE001 - classify: retry the batch or isolate its bad rows
        if _is_transient(exc):
            raise TransientWriteError(str(exc)) from exc
        log.warning(
            "batch of %d operations failed (%s); isolating the bad rows",
            len(ops),
            type(exc).__name__,
        )
    failed: list[int] = []
    try:
        with engine.begin() as conn:
            for job in jobs:
                _write_isolating(conn, job, failed)
            for i, session_id, values in updates:
                try:
                    with conn.begin_nested():
                        conn.execute(_session_update(session_id, values))
                except Exception as exc:  # noqa: BLE001 - same classification as the inserts
                    if _is_transient(exc):
                        raise TransientWriteError(str(exc)) from exc
                    log.error("dropped an update of session %s: %s", session_id, type(exc).__name__)
                    failed.append(i)
    except TransientWriteError:
        raise
    except Exception as exc:  # the commit itself
        if _is_transient(exc):
            raise TransientWriteError(str(exc)) from exc
        raise
    return len(ops) - len(failed), sorted(failed)


def _session_update(session_id: str, values: dict[str, Any]) -> Any:
    return update(TeachingSessionRow).where(TeachingSessionRow.id == session_id).values(**values)


#: Waits between retries of a batch while the database is unreachable [s] (the last repeats).
RETRY_DELAYS = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


def write_until_done(
    engine: Engine,
    ops: list[Op],
    *,
    on_retry: Callable[[str], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    is_resend: bool = False,
) -> tuple[int, list[int]]:
    """:func:`write_ops`, retried while the database is unreachable (rows are never dropped for it).

    Args:
        engine: The database.
        ops: The batch.
        on_retry: Called with the error text before each wait.
        should_stop: Polled before each wait; True gives up (the error is raised).
        is_resend: See :func:`write_ops`.

    Raises:
        TransientWriteError: ``should_stop`` said stop while the database was still unreachable.
    """
    attempt = 0
    while True:
        try:
            return write_ops(engine, ops, is_resend=is_resend)
        except TransientWriteError as exc:
            if should_stop is not None and should_stop():
                raise
            log.warning("database unreachable (%s); retrying", str(exc).splitlines()[0][:200])
            if on_retry is not None:
                on_retry(str(exc).splitlines()[0][:500])
            time.sleep(RETRY_DELAYS[min(attempt, len(RETRY_DELAYS) - 1)])
            attempt += 1
            with contextlib.suppress(Exception):
                engine.dispose()  # drop broken pooled connections; the next try reconnects


def _writer_main(read_fd: int, write_fd: int) -> None:
    """Writer process: write each message, then acknowledge it.

    Acknowledgement: ``("ack", last_seq, n_ok, failed_seqs)``; while the database is
    unreachable the batch is retried (never dropped) and ``("retry", last_seq, error)`` is sent
    before each wait, so the server can report itself degraded. The first message is the
    database URL (sent over the pipe, not the command line, so a password never shows in
    ``ps``). An empty message or the pipe's end stops the process.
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
            last_seq, blobs, is_resend = pickle.loads(message)
            first_seq = last_seq - len(blobs) + 1
            try:
                n_ok, failed = write_until_done(
                    engine,
                    [pickle.loads(b) for b in blobs],
                    on_retry=lambda error, seq=last_seq: outbox.send(("retry", seq, error)),
                    is_resend=is_resend,
                )
            except Exception:  # noqa: BLE001 - a bug here must not stop the logging of others
                log.exception("database batch of %d operations failed", len(blobs))
                n_ok, failed = 0, list(range(len(blobs)))
            outbox.send(("ack", last_seq, n_ok, [first_seq + i for i in failed]))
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
        n_errors: Rows that could not be written (refused rows, duplicates, lost on give-up).
        n_deaths: Times the writer process died and was restarted.
        error: Why logging stopped for good, or None.
        retrying: The database error a batch is being retried for (the database is unreachable
            or busy), or None once a batch got through.
        last_failure_at: ``time.time()`` of the last row that could not be written, or None.
        on_ack: Called (from the writer's thread) after every acknowledged batch; for waking an
            event loop that tells clients their input is stored.
    """

    def __init__(
        self,
        engine: Engine,
        *,
        max_batch: int = 2000,
        max_delay: float = 0.25,
        in_process: bool | None = None,
        max_restarts: int = 3,
        on_ack: Callable[[], None] | None = None,
    ) -> None:
        """Start the writer process (or thread) on ``engine``.

        Args:
            engine: The database to write to.
            max_batch: Largest number of operations per transaction.
            max_delay: Longest time an operation waits before it is sent [s].
            in_process: Write from a thread of this process instead of a writer process; None
                picks the process unless the database is in-memory SQLite.
            max_restarts: Writer process deaths tolerated before giving up.
            on_ack: See the attribute.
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
        self.retrying: str | None = None
        self.last_failure_at: float | None = None
        self.on_ack = on_ack
        # Sequence numbers of operations that were not written, as merged closed intervals.
        self._failed_lo: list[int] = []
        self._failed_hi: list[int] = []
        self._queue: deque[bytes] = deque()
        self._seq = 0  # operations queued (the last one's sequence number)
        self._sent_seq = 0
        self._acked_seq = 0
        self._pending: deque[tuple[int, list[bytes]]] = deque()  # sent, not yet acknowledged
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

    def insert(self, table: type[Base], row: dict[str, Any]) -> int:
        """Queue one row for ``table`` (never blocks); returns its sequence number.

        Raises:
            RuntimeError: After :meth:`close`.
        """
        return self._put(("i", table, row))

    def update_session(self, session_id: str, **values: Any) -> int:
        """Queue an update of a teaching session's row (never blocks); returns its sequence no."""
        return self._put(("u", session_id, values))

    def _put(self, op: Op) -> int:
        if self._closed:
            raise RuntimeError("the writer is closed")
        blob = pickle.dumps(op, _PROTOCOL)
        with self._cond:  # uncontended: a few hundred nanoseconds
            self._seq += 1
            self._queue.append(blob)
            return self._seq

    @property
    def stored_seq(self) -> int:
        """Every operation up to this sequence number is settled: written, or known failed."""
        return self._acked_seq

    def is_stored(self, seq: int) -> bool | None:
        """Whether operation ``seq`` is in the database.

        Returns:
            True when written, False when it was not (refused, or lost after a give-up), None
            while it is not settled yet.
        """
        if seq > self._acked_seq:
            return None
        with self._cond:
            i = bisect_right(self._failed_lo, seq) - 1
            return not (i >= 0 and self._failed_hi[i] >= seq)

    def _mark_failed(self, lo: int, hi: int) -> None:
        """Record operations ``lo..hi`` as not written (caller holds ``_cond``)."""
        self.last_failure_at = time.time()
        if self._failed_hi and self._failed_hi[-1] >= lo - 1 and self._failed_lo[-1] <= lo:
            self._failed_hi[-1] = max(self._failed_hi[-1], hi)
            return
        i = bisect_right(self._failed_lo, lo)
        self._failed_lo.insert(i, lo)
        self._failed_hi.insert(i, hi)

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
        """Wait until everything queued before this call is written.

        Returns:
            True when every operation queued before the call is in the database; False on a
            timeout, when the writer gave up, or when one of them was refused.
        """
        with self._cond:
            target = self._seq
            settled = self._acked_seq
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
            # Rows dropped after the writer gave up count as settled: still a failure.
            if self.error is not None:
                return False
            i = bisect_right(self._failed_lo, target) - 1
            return not (i >= 0 and self._failed_hi[i] > settled)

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
            if self._send is None:
                self._write_here(last_seq, blobs)
                continue
            self._pending.append((last_seq, blobs))
            try:
                self._send.send_bytes(pickle.dumps((last_seq, blobs, False), _PROTOCOL))
            except OSError:
                self._on_death()  # re-sends everything pending, this message included
                continue
            if self._conn is not None and self._conn.poll():
                self._read_acks()  # keep the acknowledgement pipe from filling up

    def _write_here(self, last_seq: int, blobs: list[bytes]) -> None:
        first_seq = last_seq - len(blobs) + 1
        try:
            n_ok, failed = write_until_done(
                self.engine,
                [pickle.loads(b) for b in blobs],
                on_retry=self._on_retry,
                should_stop=lambda: self._stopping,
            )
        except Exception:  # noqa: BLE001 - a failed batch must not kill the writer
            log.exception("database batch of %d operations failed", len(blobs))
            n_ok, failed = 0, list(range(len(blobs)))
        self._ack(last_seq, n_ok, [first_seq + i for i in failed])

    def _on_retry(self, error: str) -> None:
        self.retrying = error

    def _ack(self, last_seq: int, n_ok: int, failed: list[int]) -> None:
        with self._cond:
            for seq in failed:
                self._mark_failed(seq, seq)
            self._acked_seq = max(self._acked_seq, last_seq)
            self.n_written += n_ok
            self.n_errors += len(failed)
            self.n_batches += 1
            self.retrying = None
            self._cond.notify_all()
        if self.on_ack is not None:
            try:
                self.on_ack()
            except Exception:  # noqa: BLE001 - a listener's bug must not stop the writing
                log.exception("writer on_ack callback failed")

    def _read_acks(self) -> None:
        assert self._conn is not None
        try:
            while self._conn.poll():
                message = self._conn.recv()
                if message[0] == "retry":
                    self._on_retry(message[2])
                    continue
                _, last_seq, n_ok, failed = message
                while self._pending and self._pending[0][0] <= last_seq:
                    self._pending.popleft()
                if failed:
                    log.error("%d operations up to #%d were not written", len(failed), last_seq)
                self._ack(last_seq, n_ok, failed)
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
        for last_seq, blobs in list(self._pending):
            try:  # perhaps written already (died before acknowledging): skip what is there
                self._send.send_bytes(pickle.dumps((last_seq, blobs, True), _PROTOCOL))
            except OSError:
                self._on_death()
                return

    def _drop_all(self) -> None:
        with self._cond:
            lost = self._seq - self._acked_seq
            if lost:
                self._mark_failed(self._acked_seq + 1, self._seq)
            self._queue.clear()
            self._pending.clear()
            self.n_errors += lost
            self._acked_seq = self._sent_seq = self._seq
            self._cond.notify_all()
        if lost:
            log.error("dropped %d operations: %s", lost, self.error)
            if self.on_ack is not None:
                with contextlib.suppress(Exception):
                    self.on_ack()


if __name__ == "__main__":  # the writer process: python -m coachlab.storage.writer R W
    _writer_main(int(sys.argv[1]), int(sys.argv[2]))
