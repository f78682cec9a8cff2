"""Where an experiment's blocks run: one interface, with a stop token and a progress sink.

An :class:`Executor` runs :func:`~coachlab.teaching.experiments.blocks.run_block` on every block
of a :class:`Job` and hands each finished block to the job's ``finish``; it reports rollouts done
to the job's progress sink and stops early, raising :class:`ExperimentCancelled`, once the job's
:class:`StopToken` is set.
Blocks carry their own random streams, so every executor gives bit-for-bit the same results:

- :class:`InProcess`: this thread (one job).
- :class:`WorkerPool`: a pool of spawned worker processes; ``coachlab experiment --jobs N``
  starts one per run, the server keeps one for its lifetime and shares it between experiments.
- :class:`~coachlab.teaching.experiments.ray_executor.RayExecutor`: one Ray task per block.
"""

from __future__ import annotations

import contextlib
import os
import queue as queue_module
import secrets
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from types import TracebackType
from typing import Any, Protocol

from coachlab.teaching.agents import Curves
from coachlab.teaching.experiments.blocks import Block, run_block
from coachlab.teaching.experiments.spec import ExperimentSpec

Finish = Callable[[Block, Curves], None]
"""Called by an executor with each finished block's curves (in any order)."""

ProgressSink = Callable[[int], None]
"""Called with the number of rollouts (runs x rollouts) done since the last call."""


class ExperimentCancelled(Exception):
    """An executor stopped before every block was done (the finished ones were reported)."""


class StopToken:
    """Asks a run to stop; set from any thread, polled by the executor and its workers."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def set(self) -> None:
        """Ask the run to stop (idempotent)."""
        self._event.set()

    def is_set(self) -> bool:
        """Whether stopping was asked for."""
        return self._event.is_set()

    def check(self) -> None:
        """Raise :class:`ExperimentCancelled` if stopping was asked for."""
        if self._event.is_set():
            raise ExperimentCancelled("stopped")


@dataclass(frozen=True)
class Job:
    """Blocks to run for one experiment, and where their results and progress go.

    Attributes:
        spec: The experiment.
        todo: Blocks to run.
        finish: Call with each block and its curves as soon as it is done.
        progress: Call with rollouts done; over a block they add up to its
            :meth:`~coachlab.teaching.experiments.blocks.Block.n_rollouts`.
        stop: Polled; once set, stop soon and raise :class:`ExperimentCancelled`.
        submitted: Called once every block has been handed to the executor's queue (so several
            experiments sharing one pool can queue their blocks in a chosen order).
    """

    spec: ExperimentSpec
    todo: Sequence[Block]
    finish: Finish
    progress: ProgressSink
    stop: StopToken
    submitted: Callable[[], None] = lambda: None


class Executor(Protocol):
    """Where an experiment's blocks run (see the module docstring)."""

    def run(self, job: Job) -> None:
        """Run every block of ``job.todo``.

        Raises:
            ExperimentCancelled: If ``job.stop`` was set before every block was done.
        """
        ...


class ThrottledProgress:
    """Adds up a worker's progress counts and hands them on at most every ``interval`` seconds.

    Workers report after every rollout; sending each count across processes would cost more
    than the counting.
    """

    def __init__(self, emit: Callable[[int], None], interval: float) -> None:
        self.emit = emit
        self.interval = interval
        self.pending = 0
        self._last = time.monotonic()

    def __call__(self, n: int) -> None:
        """Count ``n`` more rollouts; emit the total if ``interval`` has passed."""
        self.pending += n
        now = time.monotonic()
        if now - self._last >= self.interval:
            self._last = now
            self.flush()

    def flush(self) -> None:
        """Emit what is pending (if anything)."""
        if self.pending:
            count, self.pending = self.pending, 0
            self.emit(count)


class InProcess:
    """Runs the blocks one after the other in the calling thread."""

    def run(self, job: Job) -> None:
        """Run every block of the job (see :class:`Executor`); stops within one rollout."""

        def report(n: int) -> None:
            job.progress(n)
            job.stop.check()

        job.submitted()
        for block in job.todo:
            job.stop.check()
            job.finish(block, run_block(job.spec, block, report))


# ---------------------------------------------------------------------- worker processes

# Set in each worker process by the pool initializer: where progress goes, which runs stopped.
_PROGRESS: Any = None
_CANCELLED: Any = None


def _init_worker(progress: Any, cancelled: Any) -> None:
    global _PROGRESS, _CANCELLED
    _PROGRESS, _CANCELLED = progress, cancelled
    # The pool already runs one process per core: keep the compiled kernels single-threaded.
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def _pool_block(run_id: str, spec: ExperimentSpec, block: Block) -> tuple[Block, Curves]:
    """Run one block in a worker; report progress and stop when the run is cancelled."""

    def emit(n: int) -> None:
        _PROGRESS.put((run_id, block.name, n))
        # Checked as often as progress is sent: a cancelled block stops within ~0.2 s.
        if _CANCELLED.get(run_id):
            raise ExperimentCancelled(f"run {run_id} cancelled")

    return block, run_block(spec, block, ThrottledProgress(emit, 0.2))


class WorkerPool:
    """An :class:`Executor` on a pool of ``workers`` spawned processes; a context manager.

    The processes start on first use and serve any number of runs, also concurrently (each
    :meth:`run` is one job with its own progress and cancellation). A pool whose worker
    died is replaced at the next use.

    Args:
        workers: Worker processes.
        poll_s: How often a run checks its stop token and collects progress [s].
    """

    def __init__(self, workers: int, *, poll_s: float = 0.2) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        self.poll_s = poll_s
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None
        self._manager: Any = None
        self._progress: Any = None
        self._cancelled: Any = None
        self._drain: threading.Thread | None = None
        self._inboxes: dict[str, queue_module.SimpleQueue[tuple[str, int]]] = {}

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._manager is None:
                ctx = get_context("spawn")
                self._manager = ctx.Manager()
                self._progress = self._manager.Queue()
                self._cancelled = self._manager.dict()
                self._drain = threading.Thread(
                    target=self._drain_progress, name="worker-progress", daemon=True
                )
                self._drain.start()
            if self._pool is not None and getattr(self._pool, "_broken", False):
                self._pool.shutdown(wait=False, cancel_futures=True)  # a worker died
                self._pool = None
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    max_workers=self.workers,
                    mp_context=get_context("spawn"),
                    initializer=_init_worker,
                    initargs=(self._progress, self._cancelled),
                )
            return self._pool

    def _drain_progress(self) -> None:
        """Route the workers' progress reports to the inbox of their run."""
        while True:
            try:
                item = self._progress.get()
            except (EOFError, OSError):
                return
            if item is None:
                return
            run_id, block_name, n = item
            inbox = self._inboxes.get(run_id)
            if inbox is not None:
                inbox.put((block_name, n))

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future[Any]:
        """Run ``fn(*args)`` in a worker (e.g. writing a finished experiment's outputs)."""
        return self._executor().submit(fn, *args)

    def run(self, job: Job) -> None:
        """Run every block of the job in the workers (see :class:`Executor`).

        Progress is collected in this thread; a finished block tops its count up to
        :meth:`~coachlab.teaching.experiments.blocks.Block.n_rollouts`, so the counts are
        exact whatever arrives late.

        Raises:
            ExperimentCancelled: If ``job.stop`` was set first; running blocks see it within
                about ``poll_s`` + 0.2 s.
            concurrent.futures.process.BrokenProcessPool: If a worker died (the pool is
                replaced at the next use).
        """
        pool = self._executor()
        run_id = secrets.token_hex(8)
        inbox: queue_module.SimpleQueue[tuple[str, int]] = queue_module.SimpleQueue()
        self._inboxes[run_id] = inbox
        reported: dict[str, int] = {}

        def collect() -> None:
            while not inbox.empty():
                name, n = inbox.get()
                if name in reported:
                    reported[name] += n
                    job.progress(n)

        futures: set[Future[tuple[Block, Curves]]] = set()
        try:
            for block in job.todo:
                reported[block.name] = 0
                futures.add(pool.submit(_pool_block, run_id, job.spec, block))
            job.submitted()
            while futures:
                job.stop.check()
                done, futures = wait(futures, timeout=self.poll_s, return_when=FIRST_COMPLETED)
                collect()
                for fut in done:
                    block, curves = fut.result()
                    # Nothing to top up when every count already arrived (a progress sink
                    # is told only of rollouts done, never of 0).
                    if (rest := block.n_rollouts(job.spec) - reported.pop(block.name)) > 0:
                        job.progress(rest)
                    job.finish(block, curves)
        finally:
            if futures:
                with contextlib.suppress(Exception):
                    self._cancelled[run_id] = True
                for fut in futures:
                    fut.cancel()
                wait(futures, timeout=10)  # running blocks see the flag within ~0.2 s
            with contextlib.suppress(Exception):
                self._cancelled.pop(run_id, None)
            self._inboxes.pop(run_id, None)

    def close(self) -> None:
        """Stop the workers (after the blocks they run) and the progress queue."""
        with self._lock:
            pool, self._pool = self._pool, None
            manager, self._manager = self._manager, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if manager is not None:
            with contextlib.suppress(Exception):
                self._progress.put(None)
            if self._drain is not None:
                self._drain.join(2)
            manager.shutdown()
