"""The Ray executor gives bit-for-bit the local pool's results (on a local Ray instance)."""

from __future__ import annotations

import numpy as np
import pytest

from coachlab.teaching.experiment import (
    ExperimentCancelled,
    ExperimentSpec,
    LocalPool,
    run_experiment,
)

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'coachlab[ray]')")


@pytest.mark.slow
def test_ray_matches_the_local_pool_and_cancels():
    from coachlab.teaching.ray_executor import RayExecutor

    spec = ExperimentSpec(
        task="cartpole",
        agents=("coach", "pibb-cma"),
        etas=(0.0, 0.2),
        n_runs=4,
        n_rollouts=10,
        runs_per_block=2,
        seed=3,
    )
    local = run_experiment(spec, progress=False, executor=LocalPool(1))
    on_ray = run_experiment(spec, progress=False, executor=RayExecutor(num_cpus=2, shutdown=False))
    assert local.curves.keys() == on_ray.curves.keys()
    for key, curves in local.curves.items():
        other = on_ray.curves[key]
        np.testing.assert_array_equal(curves.cost, other.cost)
        np.testing.assert_array_equal(curves.policy_cost, other.policy_cost)
        np.testing.assert_array_equal(curves.n_feedback, other.n_feedback)
    try:
        stop = RayExecutor(should_stop=lambda: True)
        with pytest.raises(ExperimentCancelled):
            run_experiment(spec, progress=False, executor=stop)
    finally:
        ray.shutdown()
