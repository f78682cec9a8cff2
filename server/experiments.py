"""Headless experiments over HTTP: the ``/api/experiments`` router and its bounded queue.

An experiment (an :class:`~coachlab.teaching.experiment.ExperimentSpec`) is submitted with
``POST /api/experiments`` and queued; at most ``max_concurrent_experiments`` run at once. Each
running experiment has one orchestration thread calling
:func:`~coachlab.teaching.experiment.run_experiment` with a :class:`_Checkpointed` executor, and
its blocks run in the server's pool of ``experiment_workers`` spawned processes (or as Ray tasks),
never in the event loop. Workers report progress (rollouts done) through a queue and poll a
cancellation flag, so ``DELETE`` stops an experiment within a fraction of a second. Every finished
block is stored in the database at once, so an experiment interrupted by a restart resumes from
its finished blocks; results (the exact ``curves.csv`` text of the CLI, the same rows as JSON, the
summary and the plots) are produced in a worker process and stored in the database too.

The router also lets a simulated teacher (``coachlab teacher``) mark the live session it drives
(``POST /api/sessions/{id}/simulated-teacher``), so the session log says it was not a person.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import secrets
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import PlainTextResponse, Response
from pydantic import BaseModel, ConfigDict, Field, field_validator
from sqlalchemy import Engine

from coachlab import __version__
from coachlab.server.auth import AUTH_ERRORS, ErrorOut, researcher, session_access
from coachlab.server.settings import Settings
from coachlab.sims.registry import check_name
from coachlab.storage.experiments import (
    ACTIVE,
    UNFINISHED,
    ExperimentResults,
    ExperimentRow,
    ExperimentStore,
    create_tables,
    spec_from_dict,
)
from coachlab.storage.writer import BatchWriter
from coachlab.teaching.agents import AGENTS, Curves
from coachlab.teaching.experiment import (
    Block,
    BlockExecutor,
    ExperimentCancelled,
    ExperimentSpec,
    Finish,
    Results,
    ThrottledProgress,
    blocks,
    run_block,
    run_experiment,
)

log = logging.getLogger(__name__)

AgentName = Literal["cem", "pibb", "pibb-cma", "coach", "sequential", "simultaneous", "teacher"]
Status = Literal["queued", "running", "done", "failed", "cancelled", "interrupted"]


# ---------------------------------------------------------------------- API models


#: Largest count field of an experiment spec (runs, rollouts, episodes).
MAX_FIELD = 1_000_000


class ExperimentCreate(BaseModel):
    """Body of ``POST /api/experiments`` (fields as ``coachlab experiment``'s options)."""

    model_config = ConfigDict(extra="forbid")

    task: str = Field(description="cartpole, pendulum, wedge or arm.", examples=["cartpole"])
    agents: list[AgentName] = Field(
        min_length=1,
        max_length=len(AGENTS) + 1,
        description="Agents to run; 'teacher' adds the teacher's own cost as a reference line.",
        examples=[["coach", "pibb-cma"]],
    )
    etas: list[Annotated[float, Field(ge=0, le=1)]] = Field(
        default=[0.0],
        min_length=1,
        max_length=10,
        description="Mistake probabilities of the simulated teacher (PS agents run once).",
    )
    # Upper bounds keep the budget check (which walks the blocks) cheap on absurd input; the
    # budget cap (COACHLAB_MAX_EXPERIMENT_ROLLOUTS) is the real limit.
    n_runs: int = Field(
        default=10, ge=1, le=MAX_FIELD, description="Independent runs per agent and eta."
    )
    n_rollouts: int = Field(default=100, ge=1, le=MAX_FIELD, description="Rollouts per run.")
    seed: int = Field(
        default=0, ge=0, le=2**63 - 1, description="Master seed (same seed = same curves)."
    )
    runs_per_block: int = Field(
        default=25,
        ge=1,
        le=MAX_FIELD,
        description="Runs per work unit; part of the experiment's identity.",
    )
    sigma0: float | None = Field(default=None, gt=0, description="PS exploration std.")
    n_coach_episodes: int = Field(
        default=50, ge=0, le=MAX_FIELD, description="Sequential: COACH rollouts."
    )
    advice_rollouts: int | None = Field(
        default=None,
        ge=0,
        le=MAX_FIELD,
        description="Teacher advises only in the first this-many rollouts.",
    )
    epsilon0: float = Field(default=0.6, ge=0, le=1, description="Initial advice probability.")
    delay_steps: int = Field(default=0, ge=0, le=100, description="Reaction delay [steps].")
    teacher: Literal["auto", "rbf", "expert"] = Field(default="auto")
    executor: Literal["local", "ray"] = Field(
        default="local", description="The server's worker processes, or a Ray cluster."
    )
    ray_address: str | None = Field(
        default=None,
        max_length=200,
        description="Ray cluster address; None = the server's COACHLAB_RAY_ADDRESS or a local "
        "Ray instance.",
    )

    @field_validator("task")
    @classmethod
    def _known_task(cls, value: str) -> str:
        return check_name(value)

    def to_spec(self) -> ExperimentSpec:
        """The experiment spec (raises ValueError for combinations pydantic cannot see)."""
        data = self.model_dump(exclude={"executor", "ray_address"})
        data["agents"] = tuple(dict.fromkeys(data["agents"]))
        data["etas"] = tuple(data["etas"])
        return ExperimentSpec(**data)


class Progress(BaseModel):
    """How far an experiment is."""

    done: int = Field(description="Rollouts done (runs x rollouts, all agents and etas).")
    total: int = Field(description="Rollouts of the whole experiment.")
    fraction: float = Field(description="done / total.")
    elapsed_s: float | None = Field(description="Time since it (last) started running [s].")
    eta_s: float | None = Field(description="Estimated time to completion [s]; None if unknown.")


class ExperimentPublic(BaseModel):
    """An experiment's state."""

    id: str
    status: Status = Field(
        description="queued, running, done, failed, cancelled, or interrupted (the server "
        "stopped while it ran; resumed at the next start unless COACHLAB_RESUME_EXPERIMENTS=0)."
    )
    created_at: float = Field(description="Seconds since the epoch.")
    started_at: float | None
    finished_at: float | None
    spec: dict[str, Any] = Field(description="The full experiment spec, defaults filled in.")
    executor: str
    progress: Progress
    error: str | None = Field(description="Why it failed, was cancelled or interrupted.")
    n_resumes: int = Field(description="Times it was resumed after a server restart.")
    wall_time_s: float | None = Field(description="Compute time of the finished run [s].")
    plots: list[str] = Field(description="Plot names (GET .../plots/{name}.png), once done.")
    links: dict[str, str] = Field(description="Paths of its result endpoints.")


class CurvesPublic(BaseModel):
    """``curves.csv`` as JSON: the same rows and values as the CSV (and the CLI's file)."""

    columns: list[str] = Field(
        description="agent, eta, run, rollout, cost, policy_cost, n_feedback."
    )
    rows: list[tuple[str, float, int, int, float, float | None, int]] = Field(
        description="One row per (agent, eta, run, rollout); policy_cost null where the mean "
        "policy was not evaluated (between PS updates)."
    )


class AgentSummary(BaseModel):
    """Summary of one agent at one eta (plus ``speedup_vs_<reference>`` when computable)."""

    model_config = ConfigDict(extra="allow")

    final_cost_mean: float
    final_cost_std: float
    final_policy_cost_mean: float | None = None
    rollouts_to_threshold: int | None = None
    feedback_steps_total_mean: float


class Threshold(BaseModel):
    """The cost threshold speed-ups are measured at."""

    value: float
    definition: str
    reference_agent: str
    reference_rollouts: int | None


class EtaSummary(BaseModel):
    """Results at one mistake probability."""

    agents: dict[str, AgentSummary]
    threshold: Threshold | None = None


class SummaryPublic(BaseModel):
    """The content of ``summary.json``."""

    coachlab_version: str
    python: str
    numpy: str
    spec: dict[str, Any]
    teacher_cost: float | None
    wall_time_s: float
    results: dict[str, EtaSummary] = Field(description="Keyed by eta as written in the CSV.")


class PlotList(BaseModel):
    """Plot names of an experiment."""

    plots: list[str]


class SimulatedTeacherIn(BaseModel):
    """Body of ``POST /api/sessions/{id}/simulated-teacher``: the teacher's parameters."""

    model_config = ConfigDict(extra="forbid")

    client: str = Field(default="unknown", max_length=64, description="e.g. coachlab-teacher/0.1")
    eta: float = Field(ge=0, le=1, description="Mistake probability (eq. 13).")
    epsilon0: float = Field(default=0.6, ge=0, le=1, description="Initial advice probability.")
    epsilon_decay: float = Field(default=0.95, gt=0, le=1, description="Per-episode decay.")
    delay_ms: float = Field(default=0.0, ge=0, le=5000, description="Reaction delay [ms].")
    jitter_ms: float = Field(default=0.0, ge=0, le=5000, description="Delay jitter [ms].")
    max_rate: float = Field(default=10.0, gt=0, le=50, description="Most presses per second.")
    hold_ms: float = Field(default=40.0, ge=0, le=1000, description="Key hold time [ms].")
    teacher: str = Field(default="auto", max_length=32, description="Teacher policy kind.")
    seed: int | None = Field(default=None, description="Seed of the teacher's randomness.")


class SimulatedTeacherPublic(BaseModel):
    """A simulated teacher recorded for a session."""

    session_id: str
    created_at: float
    client: str
    config: dict[str, Any]


ERRORS: dict[int | str, dict[str, Any]] = AUTH_ERRORS
NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorOut, "description": "No experiment with this id."}
}
NOT_DONE: dict[int | str, dict[str, Any]] = {
    409: {"model": ErrorOut, "description": "Results exist only once the experiment is done."}
}


# ---------------------------------------------------------------------- worker processes

# Set in each worker by the pool initializer.
_PROGRESS: Any = None
_CANCELLED: Any = None


def _init_worker(progress: Any, cancelled: Any) -> None:
    global _PROGRESS, _CANCELLED
    _PROGRESS, _CANCELLED = progress, cancelled
    # Experiments share the cores with the live loop: compiled kernels stay single-threaded.
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def _pool_block(experiment_id: str, spec: ExperimentSpec, block: Block) -> tuple[Block, Curves]:
    """Run one block in a worker; report progress and stop when the experiment is cancelled."""

    def emit(n: int) -> None:
        if _PROGRESS is not None:
            _PROGRESS.put((experiment_id, block.name, n))
        # Checked as often as progress is sent: cancellation stops a block within ~0.2 s.
        if _CANCELLED is not None and _CANCELLED.get(experiment_id):
            raise ExperimentCancelled(f"{experiment_id} cancelled")

    return block, run_block(spec, block, ThrottledProgress(emit, 0.2))


def _postprocess(results: Results) -> ExperimentResults:
    """curves.csv (via the CLI's own writer), its JSON twin, the summary and plots (in a worker)."""
    from coachlab.teaching.plots import write_plots
    from coachlab.teaching.report import summarise, write_curves

    with tempfile.TemporaryDirectory(prefix="coachlab-exp-") as tmp:
        out = Path(tmp)
        write_curves(results, out / "curves.csv")
        csv_text = (out / "curves.csv").read_text()
        summary = summarise(results)
        plots = write_plots([("", results.curves, summary)], out)
        pngs = {p.stem: p.read_bytes() for p in plots}
    return ExperimentResults(
        curves_csv=csv_text,
        curves_json=curves_csv_to_json(csv_text),
        summary=summary,
        plots=pngs,
        teacher_cost=results.teacher_cost,
        wall_time=results.wall_time,
    )


def curves_csv_to_json(csv_text: str) -> str:
    """The :class:`CurvesPublic` JSON of a curves.csv text: the same rows, values parsed."""
    lines = csv_text.splitlines()
    columns = lines[0].split(",")
    rows = []
    for line in lines[1:]:
        agent, eta, run, rollout, cost, policy, n_fb = line.split(",")
        rows.append(
            [
                agent,
                float(eta),
                int(run),
                int(rollout),
                float(cost),
                float(policy) if policy else None,
                int(n_fb),
            ]
        )
    return json.dumps({"columns": columns, "rows": rows}, separators=(",", ":"))


# ---------------------------------------------------------------------- executors


class _ServicePool:
    """Executor of one experiment on the service's shared worker pool."""

    def __init__(self, service: ExperimentService, experiment_id: str, stop: threading.Event):
        self.service = service
        self.experiment_id = experiment_id
        self.stop = stop

    def run_blocks(
        self,
        spec: ExperimentSpec,
        todo: Sequence[Block],
        finish: Finish,
        progress: Callable[[int], None],
    ) -> None:
        pool = self.service.pool()
        futures: dict[Future[tuple[Block, Curves]], Block] = {
            pool.submit(_pool_block, self.experiment_id, spec, b): b for b in todo
        }
        try:
            while futures:
                if self.stop.is_set():
                    raise ExperimentCancelled("stopped")
                done, _ = wait(futures, timeout=0.2, return_when=FIRST_COMPLETED)
                for fut in done:
                    del futures[fut]
                    block, curves = fut.result()
                    finish(block, curves)
        finally:
            if futures:
                self.service.flag_cancelled(self.experiment_id)
                for fut in futures:
                    fut.cancel()
                wait(futures, timeout=10)  # running blocks see the flag within ~0.2 s


class _Checkpointed:
    """Wraps an executor: stored blocks are taken from the database, new ones are stored."""

    def __init__(
        self,
        inner: BlockExecutor,
        service: ExperimentService,
        experiment_id: str,
        stored: dict[str, Curves],
    ) -> None:
        self.inner = inner
        self.service = service
        self.experiment_id = experiment_id
        self.stored = stored

    def run_blocks(
        self,
        spec: ExperimentSpec,
        todo: Sequence[Block],
        finish: Finish,
        progress: Callable[[int], None],
    ) -> None:
        rest = []
        for block in todo:
            if block.name in self.stored:
                finish(block, self.stored[block.name])
            else:
                rest.append(block)

        def save(block: Block, curves: Curves) -> None:
            self.service.block_finished(self.experiment_id, spec, block, curves)
            finish(block, curves)

        def ignore(n: int) -> None:
            """Progress is counted from the workers' reports and finished blocks instead."""

        if rest:
            self.inner.run_blocks(spec, rest, save, ignore)


# ---------------------------------------------------------------------- the service


@dataclass
class _Running:
    """Book-keeping of a running experiment."""

    thread: threading.Thread
    stop: threading.Event = field(default_factory=threading.Event)
    started: float = field(default_factory=time.monotonic)
    done_at_start: int = 0
    done_blocks: int = 0
    partial: dict[str, int] = field(default_factory=dict)
    reason: str = "cancelled"

    def done(self) -> int:
        return self.done_blocks + sum(self.partial.values())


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
        self._lock = threading.RLock()
        self._pending: list[str] = []
        self._running: dict[str, _Running] = {}
        self._pool: ProcessPoolExecutor | None = None
        self._manager: Any = None
        self._progress_queue: Any = None
        self._cancelled: Any = None
        self._drain: threading.Thread | None = None
        self._closing = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> list[str]:
        """Create the tables and resume (or mark) what a previous server left unfinished.

        Returns:
            Ids of the experiments resumed.
        """
        create_tables(self.engine)
        leftover = self.store.ids_with_status(UNFINISHED)
        resumed = []
        for experiment_id in leftover:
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
            running = list(self._running.items())
        for experiment_id, run in running:
            run.reason = "interrupted"
            run.stop.set()
            self.flag_cancelled(experiment_id)
        deadline = time.monotonic() + timeout
        for _, run in running:
            run.thread.join(max(0.1, deadline - time.monotonic()))
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        if self._manager is not None:
            with contextlib.suppress(Exception):
                self._progress_queue.put(None)
            if self._drain is not None:
                self._drain.join(2)
            self._manager.shutdown()

    def pool(self) -> ProcessPoolExecutor:
        """The shared worker pool (started on first use)."""
        with self._lock:
            if self._pool is None:
                ctx = get_context("spawn")
                self._manager = ctx.Manager()
                self._progress_queue = self._manager.Queue()
                self._cancelled = self._manager.dict()
                self._pool = ProcessPoolExecutor(
                    max_workers=self.settings.experiment_workers,
                    mp_context=ctx,
                    initializer=_init_worker,
                    initargs=(self._progress_queue, self._cancelled),
                )
                self._drain = threading.Thread(
                    target=self._drain_progress, name="experiment-progress", daemon=True
                )
                self._drain.start()
            return self._pool

    def _drain_progress(self) -> None:
        while True:
            try:
                item = self._progress_queue.get()
            except (EOFError, OSError, BrokenPipeError):
                return
            if item is None:
                return
            experiment_id, block_name, n = item
            self.add_progress(experiment_id, block_name, n)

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
        self.flag_cancelled(experiment_id)
        return True

    def flag_cancelled(self, experiment_id: str) -> None:
        """Tell the workers to stop this experiment's blocks."""
        if self._cancelled is not None:
            with contextlib.suppress(Exception):
                self._cancelled[experiment_id] = True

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

    # ------------------------------------------------------------------ progress

    def add_progress(self, experiment_id: str, block_name: str, n: int) -> None:
        """Count ``n`` rollouts of an unfinished block."""
        with self._lock:
            run = self._running.get(experiment_id)
            if run is not None:
                run.partial[block_name] = run.partial.get(block_name, 0) + n

    def block_finished(
        self, experiment_id: str, spec: ExperimentSpec, block: Block, curves: Curves
    ) -> None:
        """Store a finished block (the checkpoint) and count it."""
        n = block.n_runs * spec.n_rollouts
        with self._lock:
            run = self._running.get(experiment_id)
            if run is not None:
                run.partial.pop(block.name, None)
                run.done_blocks += n
                done = run.done_blocks
            else:
                done = n
        self.store.save_block(experiment_id, block.name, curves, done)

    def progress(self, row: ExperimentRow) -> Progress:
        """Progress and ETA of an experiment."""
        with self._lock:
            run = self._running.get(row.id)
            if run is None or row.status != "running":
                done = row.total if row.status == "done" else row.done
                return Progress(
                    done=done,
                    total=row.total,
                    fraction=done / row.total if row.total else 1.0,
                    elapsed_s=None,
                    eta_s=0.0 if row.status == "done" else None,
                )
            done = min(run.done(), row.total)
            elapsed = time.monotonic() - run.started
            new = done - run.done_at_start
        eta = (row.total - done) * elapsed / new if new > 0 else None
        return Progress(
            done=done,
            total=row.total,
            fraction=done / row.total if row.total else 1.0,
            elapsed_s=elapsed,
            eta_s=eta,
        )

    # ------------------------------------------------------------------ the run

    def _executor(self, row: ExperimentRow, stop: threading.Event) -> BlockExecutor:
        if row.executor == "ray":
            from coachlab.teaching.ray_executor import RayExecutor

            return RayExecutor(
                address=row.executor_address or self.settings.ray_address,
                num_cpus=self.settings.experiment_workers,
                should_stop=stop.is_set,
                shutdown=False,
            )
        return _ServicePool(self, row.id, stop)

    def _run(self, experiment_id: str) -> None:
        with self._lock:
            run = self._running[experiment_id]
        try:
            row = self.store.get(experiment_id)
            if row is None:
                return
            spec = spec_from_dict(row.spec)
            stored = self.store.load_blocks(experiment_id)
            names = {b.name for b in blocks(spec)}
            stored = {k: v for k, v in stored.items() if k in names}
            done = sum(b.n_runs for b in blocks(spec) if b.name in stored) * spec.n_rollouts
            with self._lock:
                run.done_blocks = run.done_at_start = done
                run.started = time.monotonic()
            self.store.set(experiment_id, status="running", started_at=time.time(), done=done)
            executor = _Checkpointed(self._executor(row, run.stop), self, experiment_id, stored)
            results = run_experiment(spec, None, progress=False, executor=executor)
            if run.stop.is_set():
                raise ExperimentCancelled("stopped")
            if row.executor == "ray":
                post = _postprocess(results)
            else:
                post = self.pool().submit(_postprocess, results).result()
            self.store.save_results(experiment_id, post)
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
            self._reset_pool()
            self._fail(experiment_id, f"a worker process died: {exc}", run)
        except Exception as exc:  # noqa: BLE001 - recorded on the experiment, never lost
            log.exception("experiment %s failed", experiment_id)
            self._fail(experiment_id, f"{type(exc).__name__}: {exc}", run)
        finally:
            with self._lock:
                self._running.pop(experiment_id, None)
                if self._cancelled is not None:
                    with contextlib.suppress(Exception):
                        self._cancelled.pop(experiment_id, None)
            self._schedule()

    def _fail(self, experiment_id: str, message: str, run: _Running) -> None:
        if run.stop.is_set() and run.reason == "interrupted":
            self.store.set(experiment_id, status="interrupted", error=message)
        else:
            self.store.set(experiment_id, status="failed", finished_at=time.time(), error=message)

    def _reset_pool(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)

    # ------------------------------------------------------------------ views

    def public(self, row: ExperimentRow, plots: list[str] | None = None) -> ExperimentPublic:
        """The API view of an experiment."""
        base = f"/api/experiments/{row.id}"
        return ExperimentPublic(
            id=row.id,
            status=row.status,  # type: ignore[arg-type]
            created_at=row.created_at,
            started_at=row.started_at,
            finished_at=row.finished_at,
            spec=row.spec,
            executor=row.executor,
            progress=self.progress(row),
            error=row.error,
            n_resumes=row.n_resumes,
            wall_time_s=row.wall_time,
            plots=plots or [],
            links={
                "self": base,
                "curves": f"{base}/curves",
                "curves_csv": f"{base}/curves?format=csv",
                "summary": f"{base}/summary",
                "plots": f"{base}/plots",
            },
        )


def total_rollouts(spec: ExperimentSpec) -> int:
    """Rollouts of a whole experiment (the budget the cap applies to).

    Every (agent, eta) pair of :func:`blocks` runs ``n_runs`` runs, so the pairs are counted on a
    one-run spec: the check costs the same for 10 runs as for 10**6.
    """
    pairs = len(blocks(replace(spec, n_runs=1, runs_per_block=1)))
    return pairs * spec.n_runs * spec.n_rollouts


# ---------------------------------------------------------------------- the router


def _service(request: Request) -> ExperimentService:
    service: ExperimentService = request.app.state.experiments
    return service


async def _row(service: ExperimentService, experiment_id: str) -> ExperimentRow:
    row = await asyncio.to_thread(service.store.get, experiment_id)
    if row is None:
        raise HTTPException(404, f"no experiment {experiment_id!r}")
    return row


def _not_done(row: ExperimentRow) -> HTTPException:
    return HTTPException(
        409,
        f"experiment {row.id} is {row.status}; results are available once it is done",
    )


router = APIRouter()
"""The ``/api/experiments`` and simulated-teacher routes (state comes from ``app.state``)."""
admin = [Depends(researcher)]


@router.post(
    "/api/experiments",
    status_code=201,
    tags=["experiments"],
    dependencies=admin,
    responses={
        **ERRORS,
        429: {"model": ErrorOut, "description": "The experiment queue is full."},
    },
    summary="Queue an experiment",
)
async def create_experiment(body: ExperimentCreate, request: Request) -> ExperimentPublic:
    """Queue agents x etas x seeded runs; poll ``GET /api/experiments/{id}`` for progress.

    A spec pydantic cannot reject alone, or a budget (runs x rollouts over every agent and
    eta) above ``COACHLAB_MAX_EXPERIMENT_ROLLOUTS``, gets a 422 naming the field.
    """
    service = _service(request)
    settings = service.settings
    try:
        spec = body.to_spec()
    except ValueError as exc:
        raise _invalid(("body",), str(exc)) from exc
    budget = total_rollouts(spec)
    cap = settings.max_experiment_rollouts
    if budget > cap:
        raise _invalid(
            ("body", "n_rollouts"),
            f"budget of {budget} rollouts (runs x rollouts over every agent and eta) exceeds "
            f"the cap of {cap} rollouts (COACHLAB_MAX_EXPERIMENT_ROLLOUTS)",
        )
    if body.executor == "ray":
        from coachlab.teaching.ray_executor import ray_available

        if not ray_available():
            raise _invalid(
                ("body", "executor"),
                "Ray is not installed on the server: pip install 'coachlab[ray]'",
            )
    address = body.ray_address if body.executor == "ray" else None
    try:
        experiment_id = await asyncio.to_thread(service.submit, spec, body.executor, address)
    except OverflowError as exc:
        raise HTTPException(429, str(exc)) from exc
    return service.public(await _row(service, experiment_id))


@router.get(
    "/api/experiments",
    tags=["experiments"],
    dependencies=admin,
    responses=ERRORS,
    summary="List experiments",
)
async def list_experiments(
    request: Request, limit: Annotated[int, Query(ge=1, le=1000)] = 100
) -> list[ExperimentPublic]:
    """The newest experiments first."""
    service = _service(request)
    rows = await asyncio.to_thread(service.store.recent, limit)
    return [service.public(r) for r in rows]


@router.get(
    "/api/experiments/{experiment_id}",
    tags=["experiments"],
    dependencies=admin,
    responses={**ERRORS, **NOT_FOUND},
    summary="Status, progress and ETA",
)
async def get_experiment(experiment_id: str, request: Request) -> ExperimentPublic:
    """Status, progress (rollouts done / total) with an ETA, errors, links to results."""
    service = _service(request)
    row = await _row(service, experiment_id)
    plots = await asyncio.to_thread(service.store.plot_names, experiment_id)
    return service.public(row, plots)


@router.delete(
    "/api/experiments/{experiment_id}",
    status_code=202,
    tags=["experiments"],
    dependencies=admin,
    responses={
        **ERRORS,
        **NOT_FOUND,
        409: {"model": ErrorOut, "description": "The experiment is not queued or running."},
    },
    summary="Cancel an experiment",
)
async def cancel_experiment(experiment_id: str, request: Request) -> ExperimentPublic:
    """Cancel a queued or running experiment (its workers stop within about 0.2 s)."""
    service = _service(request)
    row = await _row(service, experiment_id)
    if row.status not in ACTIVE or not await asyncio.to_thread(service.cancel, experiment_id):
        raise HTTPException(409, f"experiment {experiment_id} is {row.status}; not cancelled")
    return service.public(await _row(service, experiment_id))


@router.get(
    "/api/experiments/{experiment_id}/curves",
    tags=["experiments"],
    dependencies=admin,
    responses={
        **ERRORS,
        **NOT_FOUND,
        **NOT_DONE,
        200: {
            "description": "JSON (default) or, with ?format=csv, the text of curves.csv "
            "exactly as ``coachlab experiment`` writes it for the same spec and seed.",
            "content": {"text/csv": {"schema": {"type": "string"}}},
        },
    },
    summary="Learning curves",
)
async def get_curves(
    experiment_id: str,
    request: Request,
    format: Annotated[Literal["json", "csv"], Query(description="json or csv")] = "json",
) -> CurvesPublic:
    """Every (agent, eta, run, rollout) cost, mean-policy cost and feedback count."""
    service = _service(request)
    row = await _row(service, experiment_id)
    if row.status != "done":
        raise _not_done(row)
    text = await asyncio.to_thread(service.store.curves, experiment_id, format)
    if text is None:
        raise _not_done(row)
    if format == "csv":
        return PlainTextResponse(  # type: ignore[return-value]
            text,
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{experiment_id}.csv"'},
        )
    return Response(text, media_type="application/json")  # type: ignore[return-value]


@router.get(
    "/api/experiments/{experiment_id}/summary",
    tags=["experiments"],
    dependencies=admin,
    responses={**ERRORS, **NOT_FOUND, **NOT_DONE},
    summary="summary.json",
)
async def get_summary(experiment_id: str, request: Request) -> SummaryPublic:
    """Final costs, rollouts to the threshold and speed-ups vs pure PS, per eta."""
    service = _service(request)
    row = await _row(service, experiment_id)
    if row.status != "done" or row.summary is None:
        raise _not_done(row)
    return SummaryPublic.model_validate(row.summary)


@router.get(
    "/api/experiments/{experiment_id}/plots",
    tags=["experiments"],
    dependencies=admin,
    responses={**ERRORS, **NOT_FOUND, **NOT_DONE},
    summary="Plot names",
)
async def list_plots(experiment_id: str, request: Request) -> PlotList:
    """Names usable in ``/plots/{name}.png`` (one per eta, executed and mean-policy cost)."""
    service = _service(request)
    row = await _row(service, experiment_id)
    if row.status != "done":
        raise _not_done(row)
    return PlotList(plots=await asyncio.to_thread(service.store.plot_names, experiment_id))


@router.get(
    "/api/experiments/{experiment_id}/plots/{name}.png",
    tags=["experiments"],
    dependencies=admin,
    response_class=Response,
    responses={
        **ERRORS,
        404: {"model": ErrorOut, "description": "No such experiment or plot."},
        **NOT_DONE,
        200: {"content": {"image/png": {}}, "description": "The plot."},
    },
    summary="One plot as PNG",
)
async def get_plot(experiment_id: str, name: str, request: Request) -> Response:
    """Mean ± std of cost per rollout for every agent at one eta."""
    service = _service(request)
    row = await _row(service, experiment_id)
    if row.status != "done":
        raise _not_done(row)
    png = await asyncio.to_thread(service.store.plot, experiment_id, name)
    if png is None:
        names = await asyncio.to_thread(service.store.plot_names, experiment_id)
        raise HTTPException(404, f"no plot {name!r}; plots: {', '.join(names)}")
    return Response(png, media_type="image/png")


@router.post(
    "/api/sessions/{session_id}/simulated-teacher",
    status_code=201,
    tags=["sessions"],
    dependencies=[Depends(session_access)],
    responses={
        404: {"model": ErrorOut, "description": "No live session with this id (or not yours)."},
        409: {"model": ErrorOut, "description": "The session has finished."},
    },
    summary="Mark a live session as taught by a simulated teacher",
)
async def mark_simulated(
    session_id: str, body: SimulatedTeacherIn, request: Request
) -> SimulatedTeacherPublic:
    """Record a simulated teacher (with the websocket's access check).

    A study's session needs its participant's token or a researcher's credentials; without
    them it looks exactly like an unknown one.

    ``coachlab teacher`` calls this before it connects, so logs and exports can tell
    simulated from human teaching (table ``simulated_teachers``).
    """
    service = _service(request)
    live = request.app.state.manager.get(session_id)
    if live is None:
        raise HTTPException(404, f"no session {session_id!r}")  # as session_access says
    if live.session.is_finished:
        raise HTTPException(409, f"session {session_id} has finished")
    writer: BatchWriter = request.app.state.writer
    await asyncio.to_thread(writer.flush)  # the session row must exist (foreign key)
    config = body.model_dump(exclude={"client"})
    created = await asyncio.to_thread(service.store.mark_simulated, session_id, body.client, config)
    return SimulatedTeacherPublic(
        session_id=session_id, created_at=created, client=body.client, config=config
    )


@router.get(
    "/api/sessions/{session_id}/simulated-teacher",
    tags=["sessions"],
    dependencies=[Depends(session_access)],
    responses={
        404: {
            "model": ErrorOut,
            "description": "No such session, not yours, or not taught by a simulated teacher.",
        }
    },
    summary="The simulated teachers of a session",
)
async def get_simulated(session_id: str, request: Request) -> list[SimulatedTeacherPublic]:
    """Every simulated teacher that drove this session (404: it was taught by a person)."""
    service = _service(request)
    rows = await asyncio.to_thread(service.store.simulated_teachers, session_id)
    if not rows:
        # The same answer as an unknown or unreachable session (session_access).
        raise HTTPException(404, f"no session {session_id!r}")
    return [
        SimulatedTeacherPublic(
            session_id=r.session_id, created_at=r.created_at, client=r.client, config=r.config
        )
        for r in rows
    ]


def build_router() -> APIRouter:
    """The router to include in the app."""
    return router


def _invalid(loc: tuple[str, ...], message: str) -> HTTPException:
    """A 422 in FastAPI's validation-error shape."""
    return HTTPException(422, [{"loc": list(loc), "msg": message, "type": "value_error"}])
