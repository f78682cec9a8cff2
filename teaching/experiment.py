"""Headless experiment runner: agents x mistake probabilities x seeded runs -> learning curves.

An experiment is split into *blocks* (one agent, one eta, up to ``runs_per_block`` runs), each
with its own random stream derived from ``(seed, agent, eta, first run)``. Blocks run in a process
pool and are checkpointed to ``parts/`` as they finish, so results are identical for any number
of jobs and an interrupted experiment resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import zlib
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from coachlab import __version__
from coachlab.learners.search import SearchConfig
from coachlab.sims.registry import check_name, is_gym, make
from coachlab.teaching.agents import AGENTS, PS_AGENTS, AgentConfig, Curves, run_agent
from coachlab.teaching.defaults import PS_SIGMA0
from coachlab.teaching.teachers import load_teacher, teacher_cost

CURVE_COLUMNS = ("agent", "eta", "run", "rollout", "cost", "policy_cost", "n_feedback")


@dataclass(frozen=True)
class ExperimentSpec:
    """What to run.

    Attributes:
        task: Registered task name.
        agents: Agent names (see :data:`coachlab.teaching.agents.AGENTS`).
        etas: Mistake probabilities of the simulated teacher; PS agents ignore them and run once.
        n_runs: Independent runs per (agent, eta).
        n_rollouts: Rollouts per run.
        seed: Master seed.
        runs_per_block: Runs batched together in one block (fixed so results do not depend on jobs).
        sigma0: PS exploration std [action units]; None uses the task default.
        n_coach_episodes: Sequential hybrid's COACH phase length [rollouts].
        advice_rollouts: Teacher advises only in the first this-many rollouts (None = always).
        epsilon0: Teacher's initial advice probability.
        epsilon_decay: Factor on epsilon after each rollout (paper: 0.95).
        delay_steps: Simulated reaction delay [steps]; with a delay the credit window matches it.
        teacher: "auto", "rbf" or "expert" (see :func:`coachlab.teaching.teachers.load_teacher`).
    """

    task: str
    agents: tuple[str, ...]
    etas: tuple[float, ...] = (0.0,)
    n_runs: int = 50
    n_rollouts: int = 500
    seed: int = 0
    runs_per_block: int = 25
    sigma0: float | None = None
    n_coach_episodes: int = 50
    advice_rollouts: int | None = None
    epsilon0: float = 0.6
    epsilon_decay: float = 0.95
    delay_steps: int = 0
    teacher: str = "auto"

    def __post_init__(self) -> None:
        check_name(self.task)  # ValueError naming what is wrong (gym: tasks included)
        advised = [a for a in self.agents if a not in PS_AGENTS]
        if is_gym(self.task) and advised:
            raise ValueError(
                f"{self.task} has no simulated teacher, so {', '.join(advised)} cannot run "
                f"headless; use policy search ({', '.join(PS_AGENTS)}) or teach it live"
            )
        if not self.agents:
            raise ValueError("at least one agent is needed")
        unknown = [a for a in self.agents if a not in (*AGENTS, "teacher")]
        if unknown:
            raise ValueError(
                f"unknown agent(s) {', '.join(unknown)}; known: {', '.join((*AGENTS, 'teacher'))}"
            )
        if not self.etas or any(not 0 <= e <= 1 for e in self.etas):
            raise ValueError(f"eta values must be in [0, 1], got {self.etas}")
        for name in ("n_runs", "n_rollouts", "runs_per_block"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.sigma0 is not None and self.sigma0 <= 0:
            raise ValueError(f"sigma0 must be positive, got {self.sigma0}")
        if not 0 <= self.epsilon0 <= 1:
            raise ValueError(f"epsilon0 must be in [0, 1], got {self.epsilon0}")
        if not 0 < self.epsilon_decay <= 1:
            raise ValueError(f"epsilon_decay must be in (0, 1], got {self.epsilon_decay}")
        if self.delay_steps < 0 or self.n_coach_episodes < 0:
            raise ValueError("delay_steps and n_coach_episodes must be >= 0")
        if self.teacher not in ("auto", "rbf", "expert"):
            raise ValueError(f"teacher must be auto, rbf or expert, got {self.teacher!r}")

    @property
    def learning_agents(self) -> tuple[str, ...]:
        """Agents that learn (the 'teacher' reference line excluded)."""
        return tuple(a for a in self.agents if a != "teacher")

    def resolved_sigma0(self) -> float:
        """PS exploration std used."""
        if self.sigma0 is not None:
            return self.sigma0
        if self.task in PS_SIGMA0:
            return PS_SIGMA0[self.task]
        low, high = make(self.task).spec.action_bounds  # other tasks: half the action range
        return float(np.max(0.5 * (high - low)))

    def agent_config(self) -> AgentConfig:
        """The agents' configuration implied by this spec."""
        from coachlab.learners.coach import CoachConfig
        from coachlab.learners.credit import CreditAssigner
        from coachlab.learners.hybrid import SequentialConfig
        from coachlab.learners.teacher import TeacherConfig

        credit = (
            CreditAssigner.immediate()
            if self.delay_steps == 0
            else CreditAssigner.uniform(
                max(0.0, (self.delay_steps - 10) * 0.02), (self.delay_steps + 10) * 0.02
            )
        )
        return AgentConfig(
            coach=CoachConfig(credit=credit),
            search=SearchConfig(sigma0=self.resolved_sigma0()),
            teacher=TeacherConfig(
                epsilon0=self.epsilon0,
                epsilon_decay=self.epsilon_decay,
                delay_steps=self.delay_steps,
            ),
            sequential=SequentialConfig(n_coach_episodes=self.n_coach_episodes),
            advice_rollouts=self.advice_rollouts,
        )

    def key(self) -> str:
        """Hash of everything that determines the results (for resuming)."""
        payload = json.dumps(asdict(self), sort_keys=True) + __version__
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Block:
    """One unit of work: runs ``first_run .. first_run + n_runs - 1`` of an agent at one eta."""

    agent: str
    eta: float
    first_run: int
    n_runs: int

    @property
    def name(self) -> str:
        """File-safe identity."""
        return (
            f"{self.agent}_eta{self.eta:g}_runs{self.first_run}-{self.first_run + self.n_runs - 1}"
        )

    def seed(self, master: int) -> np.random.SeedSequence:
        """The block's own seed, independent of scheduling."""
        agent_id = zlib.crc32(self.agent.encode())
        return np.random.SeedSequence(
            [master, agent_id, int(round(self.eta * 1e6)), self.first_run]
        )


def blocks(spec: ExperimentSpec) -> list[Block]:
    """All blocks of an experiment (PS agents only at the first eta: they ignore eta)."""
    out = []
    for agent in spec.learning_agents:
        etas = spec.etas[:1] if agent in PS_AGENTS else spec.etas
        for eta in etas:
            for first in range(0, spec.n_runs, spec.runs_per_block):
                out.append(Block(agent, eta, first, min(spec.runs_per_block, spec.n_runs - first)))
    return out


Finish = Callable[[Block, Curves], None]
"""Called by an executor with each finished block's curves (in any order)."""


class ExperimentCancelled(Exception):
    """An executor stopped before every block was done (the finished ones were reported)."""


class BlockExecutor(Protocol):
    """Where an experiment's blocks run: this process, a local process pool, a cluster, ...

    Blocks carry their own random streams (:meth:`Block.seed`), so any executor that runs
    :func:`run_block` on every block gives bit-for-bit the same results.
    """

    def run_blocks(
        self,
        spec: ExperimentSpec,
        todo: Sequence[Block],
        finish: Finish,
        progress: Callable[[int], None],
    ) -> None:
        """Run every block of ``todo``.

        Args:
            spec: The experiment.
            todo: Blocks still to run.
            finish: Call with each block and its curves as soon as it is done.
            progress: Call with the number of rollouts (runs x rollouts) done since the last call.

        Raises:
            ExperimentCancelled: If stopped early.
        """
        ...


def run_block(
    spec: ExperimentSpec, block: Block, progress: Callable[[int], None] | None = None
) -> Curves:
    """Run one block (in this process)."""
    task = make(spec.task)
    teacher, _ = load_teacher(spec.task, spec.teacher)
    rng = np.random.default_rng(block.seed(spec.seed))
    return run_agent(
        task,
        block.agent,
        block.eta,
        block.n_runs,
        spec.n_rollouts,
        config=spec.agent_config(),
        teacher=teacher,
        rng=rng,
        progress=progress or (lambda n: None),
    )


# Worker-side progress queue (set by the pool initializer).
_QUEUE: Any = None


def _init_worker(queue: Any) -> None:
    global _QUEUE
    _QUEUE = queue
    # The pool already runs one process per core: keep the compiled kernels single-threaded.
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")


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


def _worker(spec: ExperimentSpec, block: Block) -> tuple[Block, Curves]:
    queue = _QUEUE
    progress = ThrottledProgress(lambda n: None if queue is None else queue.put(n), 0.25)
    curves = run_block(spec, block, progress)
    progress.flush()
    return block, curves


@dataclass
class Results:
    """All curves of an experiment, keyed by (agent, eta); runs are rows."""

    spec: ExperimentSpec
    curves: dict[tuple[str, float], Curves] = field(default_factory=dict)
    teacher_cost: float | None = None
    wall_time: float = 0.0

    def rows(self) -> Iterator[tuple[str, float, int, int, float, float, int]]:
        """Rows of curves.csv (PS agents are repeated at every eta so each eta is complete)."""
        for agent in self.spec.learning_agents:
            for eta in self.spec.etas:
                source = self.curves[(agent, self.spec.etas[0] if agent in PS_AGENTS else eta)]
                for run in range(source.cost.shape[0]):
                    for i in range(source.cost.shape[1]):
                        yield (
                            agent,
                            eta,
                            run,
                            i,
                            float(source.cost[run, i]),
                            float(source.policy_cost[run, i]),
                            int(source.n_feedback[run, i]),
                        )


def _assemble(spec: ExperimentSpec, done: dict[str, Curves]) -> dict[tuple[str, float], Curves]:
    by_key: dict[tuple[str, float], list[tuple[int, Curves]]] = {}
    for block in blocks(spec):
        by_key.setdefault((block.agent, block.eta), []).append((block.first_run, done[block.name]))
    out = {}
    for key, parts in by_key.items():
        parts.sort(key=lambda p: p[0])
        out[key] = Curves(
            np.concatenate([p.cost for _, p in parts]),
            np.concatenate([p.policy_cost for _, p in parts]),
            np.concatenate([p.n_feedback for _, p in parts]),
        )
    return out


def _save_part(path: Path, curves: Curves) -> None:
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, cost=curves.cost, policy_cost=curves.policy_cost, n_feedback=curves.n_feedback)
    tmp.replace(path)


def _load_part(path: Path) -> Curves:
    with np.load(path) as data:
        return Curves(data["cost"], data["policy_cost"], data["n_feedback"])


def run_experiment(
    spec: ExperimentSpec,
    out_dir: Path | None = None,
    *,
    jobs: int = 1,
    progress: bool = True,
    executor: BlockExecutor | None = None,
) -> Results:
    """Run (or resume) an experiment.

    Args:
        spec: What to run.
        out_dir: Where block checkpoints go (``out_dir/parts``); None keeps everything in memory.
        jobs: Worker processes of the default executor (1 runs in this process).
        progress: Show a progress bar of rollouts done (runs x rollouts) with an ETA.
        executor: Where the blocks run; None is a :class:`LocalPool` of ``jobs`` processes.
            Results do not depend on it.

    Returns:
        The assembled results.
    """
    from tqdm import tqdm

    start = time.monotonic()
    todo = blocks(spec)
    done: dict[str, Curves] = {}
    parts_dir = None
    if out_dir is not None:
        parts_dir = out_dir / "parts" / spec.key()
        parts_dir.mkdir(parents=True, exist_ok=True)
        (parts_dir / "spec.json").write_text(json.dumps(asdict(spec), indent=1))
        for block in todo:
            path = parts_dir / f"{block.name}.npz"
            if path.exists():
                done[block.name] = _load_part(path)
    remaining = [b for b in todo if b.name not in done]
    total = sum(b.n_runs for b in todo) * spec.n_rollouts
    bar = tqdm(
        total=total,
        initial=total - sum(b.n_runs for b in remaining) * spec.n_rollouts,
        unit="rollout",
        desc=f"{spec.task}",
        disable=not progress,
        smoothing=0.05,
    )

    def finish(block: Block, curves: Curves) -> None:
        done[block.name] = curves
        if parts_dir is not None:
            _save_part(parts_dir / f"{block.name}.npz", curves)

    runner: BlockExecutor = executor if executor is not None else LocalPool(jobs)
    try:
        if remaining:
            runner.run_blocks(spec, remaining, finish, bar.update)
    finally:
        bar.close()
    curves = _assemble(spec, done)
    tcost = teacher_cost(spec.task, spec.teacher) if "teacher" in spec.agents else None
    return Results(spec, curves, tcost, time.monotonic() - start)


@dataclass(frozen=True)
class LocalPool:
    """The default executor: this process for one job, else a spawn process pool of ``jobs``."""

    jobs: int = 1

    def run_blocks(
        self,
        spec: ExperimentSpec,
        todo: Sequence[Block],
        finish: Finish,
        progress: Callable[[int], None],
    ) -> None:
        """Run every block of ``todo`` (see :class:`BlockExecutor`)."""
        if self.jobs <= 1 or len(todo) <= 1:
            for block in todo:
                finish(block, run_block(spec, block, progress))
        else:
            _run_pool(spec, todo, self.jobs, progress, finish)


def _run_pool(
    spec: ExperimentSpec,
    remaining: Sequence[Block],
    jobs: int,
    progress: Callable[[int], None],
    finish: Finish,
) -> None:
    ctx = get_context("spawn")
    with ctx.Manager() as manager:
        queue = manager.Queue()
        with ProcessPoolExecutor(
            max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(queue,)
        ) as pool:
            futures: set[Future[tuple[Block, Curves]]] = {
                pool.submit(_worker, spec, b) for b in remaining
            }
            try:
                while futures:
                    finished, futures = wait(futures, timeout=0.3, return_when=FIRST_COMPLETED)
                    while not queue.empty():
                        progress(queue.get())
                    for fut in finished:
                        block, curves = fut.result()
                        finish(block, curves)
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise


def with_overrides(spec: ExperimentSpec, **changes: Any) -> ExperimentSpec:
    """A copy of ``spec`` with fields replaced (validated)."""
    return replace(spec, **changes)
