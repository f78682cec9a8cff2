"""The Ray executor gives bit-for-bit the in-process results (on a local Ray instance)."""

from __future__ import annotations

import numpy as np
import pytest

from coachlab.teaching.experiments.executors import ExperimentCancelled, InProcess, StopToken
from coachlab.teaching.experiments.runner import run_experiment
from coachlab.teaching.experiments.spec import ExperimentSpec

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'coachlab[ray]')")


class Counted:
    def __init__(self) -> None:
        self.started: tuple[int, int] | None = None
        self.total = 0

    def start(self, total: int, done: int) -> None:
        self.started = (total, done)

    def __call__(self, n: int) -> None:
        self.total += n


@pytest.mark.slow
def test_ray_matches_in_process_reports_progress_and_stops():
    from coachlab.teaching.experiments.ray_executor import RayExecutor

    spec = ExperimentSpec(
        task="cartpole",
        agents=("coach", "pibb-cma"),
        eta=(0.0, 0.2),
        runs=4,
        rollouts=10,
        block_runs=2,
        seed=3,
    )
    local = run_experiment(spec, InProcess())
    sink = Counted()
    on_ray = run_experiment(spec, RayExecutor(num_cpus=2, shutdown=False), progress=sink)
    # coach at 2 etas + pibb-cma once, 4 runs x 10 rollouts each
    assert sink.started == (120, 0) and sink.total == 120
    assert local.curves.keys() == on_ray.curves.keys()
    for key, curves in local.curves.items():
        other = on_ray.curves[key]
        np.testing.assert_array_equal(curves.cost, other.cost)
        np.testing.assert_array_equal(curves.policy_cost, other.policy_cost)
        np.testing.assert_array_equal(curves.n_feedback, other.n_feedback)
    try:
        stop = StopToken()
        stop.set()
        with pytest.raises(ExperimentCancelled):
            run_experiment(spec, RayExecutor(shutdown=False), stop=stop)
    finally:
        ray.shutdown()
