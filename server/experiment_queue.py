"""The server's experiment queue: bounded, durable, resumable; the runner does the work.

At most ``max_concurrent_experiments`` run at once, each in its own orchestration thread calling
:func:`~coachlab.teaching.experiments.runner.run_experiment` (the one runner, also the CLI's) with
the service's shared :class:`~coachlab.teaching.experiments.executors.WorkerPool` of
``experiment_workers`` processes or a Ray executor, never in the event loop. A
:class:`_Running` entry is the run's stop token and progress sink; :class:`DbCheckpoints` stores
every finished block in the database at once, so an experiment interrupted by a restart resumes
from its finished blocks. The outputs (curves.csv, its JSON twin, summary, plots) are made in a
worker process and stored too.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field

from sqlalchemy import Engine

from coachlab import __version__
from coachlab.server.settings import Settings
from coachlab.storage.experiments import (
    UNFINISHED,
    ExperimentRow,
    ExperimentStore,
    create_tables,
)
from coachlab.teaching.agents import Curves
from coachlab.teaching.experiments.blocks import Block, blocks, total_rollouts
from coachlab.teaching.experiments.executors import (
    Executor,
    ExperimentCancelled,
    StopToken,
    WorkerPool,
)
from coachlab.teaching.experiments.report import outputs
from coachlab.teaching.experiments.runner import run_experiment
from coachlab.teaching.experiments.spec import ExperimentSpec, spec_from_dict

log = logging.getLogger(__name__)


@dataclass
class _Running:
    """A running experiment: its thread, stop token and progress (the runner's sink)."""

    thread: threading.Thread
    stop: StopToken = field(default_factory=StopToken)
    started: float = field(default_factory=time.monotonic)
    done_at_start: int = 0
    done: int = 0
    reason: str = "cancelled"
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self, total: int, done: int) -> None:
        """The runner starts: ``done`` rollouts were finished before (resumed)."""
        with self._lock:
            self.started = time.monotonic()
            self.done_at_start = self.done = done

    def __call__(self, n: int) -> None:
        """``n`` more rollouts done."""
        with self._lock:
            self.done += n

    def snapshot(self) -> tuple[int, int, float]:
        """``(done, done at start, seconds running)``."""
        with self._lock:
            return self.done, self.done_at_start, time.monotonic() - self.started


class DbCheckpoints:
    """The runner's checkpoints in the database (table ``experiment_blocks``)."""

    def __init__(self, store: ExperimentStore, experiment_id: str) -> None:
        self.store = store
        self.experiment_id = experiment_id
        self._done = 0

    def load(self, spec: ExperimentSpec) -> dict[str, Curves]:
        """The experiment's stored blocks."""
        stored = self.store.load_blocks(self.experiment_id)
        self._done = sum(b.n_rollouts(spec) for b in blocks(spec) if b.name in stored)
        return stored

    def save(self, spec: ExperimentSpec, block: Block, curves: Curves) -> None:
        """Store a finished block and the rollouts done so far (one transaction)."""
        self._done += block.n_rollouts(spec)
        self.store.save_block(self.experiment_id, block.name, curves, self._done)


class ExperimentService:
    """The experiment queue: at most ``max_concurrent_experiments`` run, each in its own thread.

    Args:
        engine: The database.
        settings: Server settings (queue bounds, workers, caps, resume, Ray address).
    """

    def __init__(self, engine: Engine, settings: Settings) -> None:
        self.engine = engine
        self.settings = settings
        self.store = ExperimentStore(engine)
        self.workers = WorkerPool(settings.experiment_workers)
        self._lock = threading.RLock()
        self._pending: list[str] = []
        self._running: dict[str, _Running] = {}
        self._closing = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> list[str]:
        """Create the tables and resume (or mark) what a previous server left unfinished.

        Returns:
            Ids of the experiments resumed.
        """
        create_tables(self.engine)
        resumed = []
        for experiment_id in self.store.ids_with_status(UNFINISHED):
            row = self.store.get(experiment_id)
            if row is None:
                continue
            was_started = row.status != "queued" or row.started_at is not None
            if not self.settings.resume_experiments:
                if row.status != "interrupted":
                    self.store.set(
                        experiment_id,
                        status="interrupted",
                        error="the server stopped while it ran; not resumed "
                        "(COACHLAB_RESUME_EXPERIMENTS is off)",
                    )
                continue
            self.store.set(
                experiment_id,
                status="queued",
                n_resumes=row.n_resumes + (1 if was_started else 0),
                error=None,
            )
            self._pending.append(experiment_id)
            resumed.append(experiment_id)
        if resumed:
            log.info("resuming %d experiment(s): %s", len(resumed), ", ".join(resumed))
        self._schedule()
        return resumed

    def close(self, timeout: float = 15.0) -> None:
        """Stop running experiments (marked interrupted, resumable) and the workers."""
        with self._lock:
            self._closing = True
            self._pending.clear()
            running = list(self._running.values())
        for run in running:
            run.reason = "interrupted"
            run.stop.set()
        deadline = time.monotonic() + timeout
        for run in running:
            run.thread.join(max(0.1, deadline - time.monotonic()))
        self.workers.close()

    # ------------------------------------------------------------------ queue

    def submit(self, spec: ExperimentSpec, executor: str, address: str | None) -> str:
        """Queue an experiment and return its id.

        Raises:
            OverflowError: When ``max_queued_experiments`` are already queued or running.
        """
        with self._lock:
            if self.store.count_active() >= self.settings.max_queued_experiments:
                raise OverflowError(
                    f"{self.settings.max_queued_experiments} experiments are queued or running "
                    "(COACHLAB_MAX_QUEUED_EXPERIMENTS); try again later"
                )
            experiment_id = secrets.token_hex(8)
            self.store.add(
                ExperimentRow(
                    id=experiment_id,
                    created_at=time.time(),
                    status="queued",
                    spec=asdict(spec),
                    spec_key=spec.key(),
                    executor=executor,
                    executor_address=address,
                    code_version=__version__,
                    done=0,
                    total=total_rollouts(spec),
                    n_resumes=0,
                )
            )
            self._pending.append(experiment_id)
        self._schedule()
        return experiment_id

    def cancel(self, experiment_id: str) -> bool:
        """Cancel a queued or running experiment; False if it is not active."""
        with self._lock:
            if experiment_id in self._pending:
                self._pending.remove(experiment_id)
                self.store.set(
                    experiment_id,
                    status="cancelled",
                    finished_at=time.time(),
                    error="cancelled before it started",
                )
                return True
            run = self._running.get(experiment_id)
            if run is None:
                return False
            run.reason = "cancelled"
            run.stop.set()
        return True

    def _schedule(self) -> None:
        with self._lock:
            while (
                not self._closing
                and self._pending
                and len(self._running) < self.settings.max_concurrent_experiments
            ):
                experiment_id = self._pending.pop(0)
                thread = threading.Thread(
                    target=self._run, args=(experiment_id,), name=f"experiment-{experiment_id}"
                )
                self._running[experiment_id] = _Running(thread)
                thread.start()

    def progress(self, row: ExperimentRow) -> tuple[int, float | None, float | None]:
        """``(rollouts done, seconds running, estimated seconds left)`` of an experiment."""
        with self._lock:
            run = self._running.get(row.id)
        if run is None or row.status != "running":
            done = row.total if row.status == "done" else row.done
            return done, None, 0.0 if row.status == "done" else None
        done, at_start, elapsed = run.snapshot()
        done = min(done, row.total)
        new = done - at_start
        return done, elapsed, (row.total - done) * elapsed / new if new > 0 else None

    # ------------------------------------------------------------------ the run

    def _executor(self, row: ExperimentRow) -> Executor:
        if row.executor == "ray":
            from coachlab.teaching.experiments.ray_executor import RayExecutor

            return RayExecutor(
                address=row.executor_address or self.settings.ray_address,
                num_cpus=self.settings.experiment_workers,
                shutdown=False,
            )
        return self.workers

    def _run(self, experiment_id: str) -> None:
        with self._lock:
            run = self._running[experiment_id]
        try:
            row = self.store.get(experiment_id)
            if row is None:
                return
            spec = spec_from_dict(row.spec)
            self.store.set(experiment_id, status="running", started_at=time.time())
            results = run_experiment(
                spec,
                self._executor(row),
                checkpoints=DbCheckpoints(self.store, experiment_id),
                progress=run,
                stop=run.stop,
            )
            if row.executor == "ray":
                made = outputs(results)
            else:
                made = self.workers.submit(outputs, results).result()
            self.store.save_results(experiment_id, made)
            log.info("experiment %s done in %.1f s", experiment_id, results.wall_time)
        except ExperimentCancelled:
            if run.reason == "interrupted":
                self.store.set(
                    experiment_id,
                    status="interrupted",
                    error="the server stopped while it ran; finished blocks are kept and it "
                    "resumes at the next start",
                )
            else:
                self.store.set(
                    experiment_id,
                    status="cancelled",
                    finished_at=time.time(),
                    error="cancelled (DELETE)",
                )
        except BrokenProcessPool as exc:
            self._fail(experiment_id, f"a worker process died: {exc}", run)
        except Exception as exc:  # noqa: BLE001 - recorded on the experiment, never lost
            log.exception("experiment %s failed", experiment_id)
            self._fail(experiment_id, f"{type(exc).__name__}: {exc}", run)
        finally:
            with self._lock:
                self._running.pop(experiment_id, None)
            self._schedule()

    def _fail(self, experiment_id: str, message: str, run: _Running) -> None:
        if run.stop.is_set() and run.reason == "interrupted":
            self.store.set(experiment_id, status="interrupted", error=message)
        else:
            self.store.set(experiment_id, status="failed", finished_at=time.time(), error=message)
