"""Every task starts from a random start distribution that doing nothing cannot solve (issue 10).

The headless cart-pole used to start exactly upright at rest, where the all-zero policy - the one
every agent starts from - already scored the perfect -5000. Here the zero policy and a random
policy must both stay more than 10 % of the task's cost scale away from its perfect cost, from
the same seeded start distribution that headless runs and live sessions use.
"""

from __future__ import annotations

import numpy as np
import pytest

from coachlab.learners.features import RBFGrid
from coachlab.sims.registry import make, task_names
from coachlab.teaching.defaults import PS_SIGMA0
from coachlab.teaching.episodes import run_batch

#: Cost scale per task: |perfect cost| where it is non-zero (cart-pole -5000, pendulum -500);
#: for the tasks whose perfect cost is 0, the cost of failing outright: the wedge's mean angle
#: when it has fallen (theta_limit, 30 deg = 0.5236 rad), and for the arm the reach of its links
#: (30 + 25 cm), the largest error a pose can have towards a reachable target.
SCALES = {"wedge": float(np.deg2rad(30.0)), "arm": 55.0}


def _scale(name: str, perfect: float) -> float:
    return abs(perfect) if perfect != 0 else SCALES[name]


@pytest.mark.parametrize("name", task_names())
def test_zero_and_random_policies_are_far_from_perfect(name: str) -> None:
    task = make(name)
    spec = task.spec
    grid = RBFGrid.for_task(spec)
    n_runs = 16
    rng = np.random.default_rng(123)
    zero = np.zeros((n_runs, grid.n_features, spec.n_action))
    random = rng.normal(0.0, PS_SIGMA0[name], size=zero.shape)
    scale = _scale(name, spec.perfect_cost)
    for label, theta in (("zero", zero), ("random", random)):
        costs = run_batch(task, grid, theta, rng=np.random.default_rng(7)).costs
        gap = float(np.mean(costs)) - spec.perfect_cost
        assert gap > 0.1 * scale, f"{name}: the {label} policy scores {np.mean(costs):.4g}"


@pytest.mark.parametrize("name", task_names())
def test_start_distribution_is_random_and_seeded(name: str) -> None:
    task = make(name)
    a = task.reset(8, rng=np.random.default_rng(5))
    b = task.reset(8, rng=np.random.default_rng(5))
    c = task.reset(8, rng=np.random.default_rng(6))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.unique(a, axis=0).shape[0] == 8  # every run starts somewhere else


def test_cartpole_start_is_a_small_uniform_tilt() -> None:
    task = make("cartpole")
    s = task.reset(20_000, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(s[:, [0, 1, 3]], 0.0)
    assert np.max(np.abs(s[:, 2])) <= 0.05
    assert np.max(np.abs(s[:, 2])) > 0.049
    assert abs(float(np.mean(s[:, 2]))) < 0.002


def test_live_sessions_use_the_task_default_start() -> None:
    from coachlab.teaching.session_config import SessionConfig, build_task

    task = build_task(SessionConfig(task="cartpole"))
    assert task.params == make("cartpole").params  # type: ignore[attr-defined]
