"""Run (or resume) an experiment: its blocks on an executor, checkpoints, the assembled results.

:func:`run_experiment` is the one runner of ``coachlab experiment`` and of the server's queue.
Finished blocks go to a :class:`Checkpoints` store as they finish (files under ``--out`` for the
CLI, the database for the server), so an interrupted experiment resumes where it stopped and
gives the same results as an uninterrupted one.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from coachlab.teaching.agents import PS_AGENTS, Curves
from coachlab.teaching.experiments.blocks import Block, blocks, total_rollouts
from coachlab.teaching.experiments.executors import Executor, InProcess, Job, StopToken
from coachlab.teaching.experiments.spec import ExperimentSpec
from coachlab.teaching.teachers import teacher_cost

#: Columns of curves.csv (and of its JSON twin), in order.
CURVE_COLUMNS = ("agent", "eta", "run", "rollout", "cost", "policy_cost", "n_feedback")

CurveRow = tuple[str, float, int, int, float, float, int]
"""One row of curves.csv: agent, eta, run, rollout, cost, policy_cost (NaN: not evaluated),
n_feedback."""


class Progress(Protocol):
    """Where a run's progress goes: told the size first, then called with rollouts done."""

    def start(self, total: int, done: int) -> None:
        """Before any block runs: rollouts of the experiment, and already done (resumed)."""
        ...

    def __call__(self, n: int) -> None:
        """``n`` more rollouts done."""
        ...


class NoProgress:
    """A :class:`Progress` that ignores everything."""

    def start(self, total: int, done: int) -> None:
        """Ignored."""

    def __call__(self, n: int) -> None:
        """Ignored."""


class Checkpoints(Protocol):
    """Where finished blocks are kept, so a run can resume."""

    def load(self, spec: ExperimentSpec) -> dict[str, Curves]:
        """Finished blocks of this spec by block name."""
        ...

    def save(self, spec: ExperimentSpec, block: Block, curves: Curves) -> None:
        """Keep a finished block (durably, before returning)."""
        ...


@dataclass(frozen=True)
class FolderCheckpoints:
    """Blocks as ``root/parts/<spec key>/<block>.npz`` (with the spec as ``spec.json``)."""

    root: Path

    def _dir(self, spec: ExperimentSpec) -> Path:
        path = self.root / "parts" / spec.key()
        path.mkdir(parents=True, exist_ok=True)
        return path

    def load(self, spec: ExperimentSpec) -> dict[str, Curves]:
        """Finished blocks found in the spec's folder."""
        parts = self._dir(spec)
        (parts / "spec.json").write_text(json.dumps(asdict(spec), indent=1))
        done = {}
        for block in blocks(spec):
            path = parts / f"{block.name}.npz"
            if path.exists():
                with np.load(path) as data:
                    done[block.name] = Curves(data["cost"], data["policy_cost"], data["n_feedback"])
        return done

    def save(self, spec: ExperimentSpec, block: Block, curves: Curves) -> None:
        """Write the block's npz (atomically: a killed run leaves no half file)."""
        path = self._dir(spec) / f"{block.name}.npz"
        tmp = path.with_suffix(".tmp.npz")
        np.savez(
            tmp, cost=curves.cost, policy_cost=curves.policy_cost, n_feedback=curves.n_feedback
        )
        tmp.replace(path)


@dataclass
class Results:
    """All curves of an experiment, keyed by (agent, eta); runs are rows."""

    spec: ExperimentSpec
    curves: dict[tuple[str, float], Curves] = field(default_factory=dict)
    teacher_cost: float | None = None
    wall_time: float = 0.0

    def rows(self) -> Iterator[CurveRow]:
        """Rows of curves.csv (PS agents are repeated at every eta so each eta is complete)."""
        for agent in self.spec.learning_agents:
            for eta in self.spec.eta:
                source = self.curves[(agent, self.spec.eta[0] if agent in PS_AGENTS else eta)]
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


def run_experiment(
    spec: ExperimentSpec,
    executor: Executor | None = None,
    *,
    checkpoints: Checkpoints | None = None,
    progress: Progress | None = None,
    stop: StopToken | None = None,
    submitted: Callable[[], None] | None = None,
) -> Results:
    """Run (or resume) an experiment.

    Args:
        spec: What to run.
        executor: Where the blocks run (None: this thread). Results do not depend on it.
        checkpoints: Where finished blocks are kept and found again (None: nowhere).
        progress: Told the total, then every rollout done (runs x rollouts).
        stop: Set it to stop early (:class:`ExperimentCancelled`; finished blocks are kept).
        submitted: Called once every remaining block is queued on the executor (at once when
            none remain).

    Returns:
        The assembled results.

    Raises:
        ExperimentCancelled: If ``stop`` was set before every block was done.
    """
    start = time.monotonic()
    sink = progress if progress is not None else NoProgress()
    todo = blocks(spec)
    names = {b.name for b in todo}
    done = {k: v for k, v in (checkpoints.load(spec) if checkpoints else {}).items() if k in names}
    remaining = [b for b in todo if b.name not in done]
    total = total_rollouts(spec)
    sink.start(total, total - sum(b.n_rollouts(spec) for b in remaining))

    def finish(block: Block, curves: Curves) -> None:
        if checkpoints is not None:
            checkpoints.save(spec, block, curves)
        done[block.name] = curves

    queued = submitted if submitted is not None else (lambda: None)
    if remaining:
        runner = executor if executor is not None else InProcess()
        runner.run(Job(spec, remaining, finish, sink, stop or StopToken(), queued))
    else:
        queued()
    curves = _assemble(spec, done)
    tcost = teacher_cost(spec.task, spec.teacher) if "teacher" in spec.agents else None
    return Results(spec, curves, tcost, time.monotonic() - start)
