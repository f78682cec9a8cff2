"""The headless measurements count the steps they time (no timing assertions)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from coachlab.bench import headless
from coachlab.teaching.teachers import teacher_file


def test_task_weights_are_the_shipped_teacher_for_the_cartpole_and_alike_across_rows():
    theta = headless.task_weights("cartpole", 3)
    shipped = np.asarray(json.loads(teacher_file("cartpole").read_text())["theta"])
    assert theta.shape == (3, *shipped.shape) and np.array_equal(theta[2], shipped)
    wedge = headless.task_weights("wedge", 4)
    assert np.array_equal(wedge[0], wedge[3]) and np.array_equal(
        headless.task_weights("wedge", 1)[0], wedge[0]
    )


def test_task_steps_runs_batches_until_the_minimum():
    # Balancing rows never fail: one batch of 2 rows is 2 x 5000 steps, already >= 10.
    assert headless.task_steps("cartpole", "numpy", 2, 10) == 2 * 5000
    # The wedge's random weights fail within tens of steps: batches are repeated.
    steps = headless.task_steps("wedge", "numpy", 1, 200)
    assert steps >= 200


def test_a_worker_reports_its_steps_and_its_span():
    steps, start, end, cpu = headless.worker_steps("task", ("wedge", "numpy", 1, 50), 0.0)
    assert steps >= 50 and end >= start and cpu >= 0.0
    with pytest.raises(ValueError, match="unknown workload"):
        headless.worker_steps("nope", (), 0.0)


def test_the_gymnasium_loops_count_envs_times_steps():
    assert headless.gymnasium_policy_loop(3)(4) == 12.0
    assert headless.gymnasium_policy_loop(3, vector=True)(4) == 12.0


def test_the_numpy_split_times_every_part():
    parts = headless.numpy_split("pendulum", 2, n_steps=3, repeats=1)
    assert set(parts) == {"features", "policy", "physics"}
    assert all(v >= 0.0 and np.isfinite(v) for v in parts.values())
