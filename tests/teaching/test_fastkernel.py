"""The compiled cart-pole kernel computes what the numpy reference computes."""

import numpy as np
import pytest

from coachlab.learners.coach import Coach, CoachConfig
from coachlab.learners.credit import CreditAssigner
from coachlab.learners.features import RBFGrid
from coachlab.sims.registry import make
from coachlab.teaching.episodes import TeacherRun, run_batch
from coachlab.teaching.teachers import load_teacher

pytest.importorskip("numba")


@pytest.mark.parametrize("kind", ["rbf", "expert"])
@pytest.mark.parametrize("delayed", [False, True])
def test_backends_agree_with_coach_and_teacher(kind, delayed):
    task = make("cartpole")
    grid = RBFGrid.for_task(task.spec)
    low, high = task.spec.action_bounds
    teacher, _ = load_teacher("cartpole", kind)
    credit = CreditAssigner.uniform() if delayed else CreditAssigner.immediate()
    out = {}
    for backend in ("numpy", "numba"):
        theta0 = np.random.default_rng(5).normal(0, 3, (6, grid.n_features, 1))
        coach = Coach(CoachConfig(credit=credit), theta0, low, high)
        run = TeacherRun(teacher, np.full(6, 0.6), np.full(6, 0.2), delay_steps=20 * delayed)
        batch = run_batch(
            task,
            grid,
            theta0,
            rng=np.random.default_rng(1),
            coach=coach,
            teacher=run,
            max_steps=400,
            backend=backend,
        )
        out[backend] = (batch, coach)
    a, b = out["numpy"], out["numba"]
    np.testing.assert_array_equal(a[0].n_steps, b[0].n_steps)
    np.testing.assert_array_equal(a[0].n_feedback, b[0].n_feedback)
    np.testing.assert_allclose(a[0].costs, b[0].costs, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(a[1].theta, b[1].theta, atol=1e-9)
    np.testing.assert_allclose(a[1].psi, b[1].psi, atol=1e-12)
    assert a[0].n_feedback.sum() > 0 and np.any(a[1].theta != 0)


def test_backends_agree_without_learning():
    task = make("cartpole")
    grid = RBFGrid.for_task(task.spec)
    theta = np.random.default_rng(2).normal(0, 30, (20, grid.n_features, 1))
    a = run_batch(task, grid, theta, rng=np.random.default_rng(0), backend="numpy")
    b = run_batch(task, grid, theta, rng=np.random.default_rng(0), backend="numba")
    np.testing.assert_array_equal(a.n_steps, b.n_steps)
    np.testing.assert_allclose(a.costs, b.costs, rtol=1e-12)


def test_pendulum_backends_agree_with_expert_teacher():
    task = make("pendulum")
    grid = RBFGrid.for_task(task.spec)
    low, high = task.spec.action_bounds
    teacher, _ = load_teacher("pendulum", "expert")
    out = {}
    for backend in ("numpy", "numba"):
        coach = Coach(
            CoachConfig(credit=CreditAssigner.immediate()),
            np.zeros((4, grid.n_features, 1)),
            low,
            high,
        )
        run = TeacherRun(teacher, np.full(4, 0.6), np.full(4, 0.2))
        batch = run_batch(
            task,
            grid,
            None,
            rng=np.random.default_rng(3),
            coach=coach,
            teacher=run,
            backend=backend,
        )
        out[backend] = (batch, coach.theta.copy())
    np.testing.assert_array_equal(out["numpy"][0].n_feedback, out["numba"][0].n_feedback)
    np.testing.assert_allclose(out["numpy"][0].costs, out["numba"][0].costs, rtol=1e-9)
    np.testing.assert_allclose(out["numpy"][1], out["numba"][1], atol=1e-9)
    assert out["numpy"][0].n_feedback.min() > 100


def test_numba_backend_refuses_tasks_it_cannot_run():
    task = make("arm")
    grid = RBFGrid.for_task(task.spec)
    with pytest.raises(ValueError, match="cart-pole"):
        run_batch(
            task,
            grid,
            np.zeros((1, grid.n_features, 1)),
            rng=np.random.default_rng(0),
            backend="numba",
        )
