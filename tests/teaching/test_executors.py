"""The one job runner: executors give the same curves, progress reaches the sink, stop stops."""

from __future__ import annotations

import numpy as np
import pytest

from coachlab.teaching.experiments.blocks import blocks, total_rollouts
from coachlab.teaching.experiments.executors import (
    ExperimentCancelled,
    InProcess,
    StopToken,
    WorkerPool,
)
from coachlab.teaching.experiments.runner import FolderCheckpoints, run_experiment
from coachlab.teaching.experiments.spec import ExperimentSpec

#: coach at 2 etas + pibb once (PS ignores eta), 4 runs x 6 rollouts each: 3 x 24 = 72 rollouts.
SMALL = ExperimentSpec(
    task="cartpole", agents=("coach", "pibb"), eta=(0.0, 0.2), runs=4, rollouts=6, block_runs=2
)
#: Long enough to be stopped mid-run: its blocks take far longer than a progress report
#: (short cart-pole episodes from the random starts run at about a million steps per second).
LONG = ExperimentSpec(task="cartpole", agents=("pibb-cma",), runs=4, rollouts=200_000, block_runs=1)


class Sink:
    """A progress sink that records what it is told and can stop the run at the first count."""

    def __init__(self, stop: StopToken | None = None) -> None:
        self.started: tuple[int, int] | None = None
        self.counts: list[int] = []
        self.stop = stop

    def start(self, total: int, done: int) -> None:
        self.started = (total, done)

    def __call__(self, n: int) -> None:
        self.counts.append(n)
        if self.stop is not None:
            self.stop.set()


@pytest.mark.parametrize("agents", [("coach", "pibb", "teacher"), ("cem",), ("sequential",)])
@pytest.mark.parametrize("eta", [(0.0,), (0.0, 0.2, 0.4)])
@pytest.mark.parametrize(("runs", "block_runs"), [(1, 1), (7, 3), (50, 25), (4, 25)])
def test_the_budget_is_the_sum_over_the_blocks(agents, eta, runs, block_runs):
    spec = ExperimentSpec(
        task="cartpole", agents=agents, eta=eta, runs=runs, rollouts=7, block_runs=block_runs
    )
    assert total_rollouts(spec) == sum(b.n_runs for b in blocks(spec)) * 7


@pytest.fixture(scope="module")
def pool():
    with WorkerPool(2) as workers:
        yield workers


def _same(a, b) -> None:
    assert a.curves.keys() == b.curves.keys()
    for key, curves in a.curves.items():
        np.testing.assert_array_equal(curves.cost, b.curves[key].cost)
        np.testing.assert_array_equal(curves.policy_cost, b.curves[key].policy_cost)
        np.testing.assert_array_equal(curves.n_feedback, b.curves[key].n_feedback)


def test_progress_adds_up_and_the_pool_matches_in_process(pool):
    in_process, pooled = Sink(), Sink()
    a = run_experiment(SMALL, InProcess(), progress=in_process)
    b = run_experiment(SMALL, pool, progress=pooled)
    for sink in (in_process, pooled):
        assert sink.started == (72, 0)
        assert sum(sink.counts) == 72 and all(n > 0 for n in sink.counts)
    # In process every rollout of a run batch is reported: coach 6 x 2 runs, pibb per PS batch.
    assert len(in_process.counts) > len(blocks(SMALL))
    _same(a, b)


@pytest.mark.parametrize("where", ["in_process", "pool"])
def test_the_stop_token_cancels_a_run(where, pool):
    stop = StopToken()
    finished = []
    executor = InProcess() if where == "in_process" else pool
    with pytest.raises(ExperimentCancelled):
        run_experiment(
            LONG,
            executor,
            checkpoints=_Recorder(finished),
            progress=Sink(stop),
            stop=stop,
        )
    assert finished == []  # stopped at its first progress report, inside the first blocks
    # The executor is free again: a small run on it still completes with exact progress.
    sink = Sink()
    run_experiment(SMALL, executor, progress=sink)
    assert sum(sink.counts) == 72


def test_a_set_token_runs_nothing():
    stop = StopToken()
    stop.set()
    sink = Sink()
    with pytest.raises(ExperimentCancelled):
        run_experiment(SMALL, InProcess(), progress=sink, stop=stop)
    assert sink.counts == []


def test_resume_from_checkpoints_matches_an_uninterrupted_run(tmp_path):
    full = run_experiment(SMALL, InProcess())
    stop = StopToken()
    saved: list[str] = []

    class StopAfterFirstBlock(FolderCheckpoints):
        def save(self, spec, block, curves):
            super().save(spec, block, curves)
            saved.append(block.name)
            stop.set()

    with pytest.raises(ExperimentCancelled):
        run_experiment(SMALL, InProcess(), checkpoints=StopAfterFirstBlock(tmp_path), stop=stop)
    assert len(saved) == 1
    sink = Sink()
    resumed = run_experiment(
        SMALL, InProcess(), checkpoints=FolderCheckpoints(tmp_path), progress=sink
    )
    first = next(b for b in blocks(SMALL) if b.name == saved[0])
    assert sink.started == (72, first.n_runs * SMALL.rollouts)
    assert sum(sink.counts) == 72 - first.n_runs * SMALL.rollouts
    _same(full, resumed)


class _Recorder:
    """Checkpoints that only note which blocks finished."""

    def __init__(self, names: list[str]) -> None:
        self.names = names

    def load(self, spec):
        return {}

    def save(self, spec, block, curves):
        self.names.append(block.name)
