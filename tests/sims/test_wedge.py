"""Reaction-wheel wedge: linearisation, the LQR expert balances it, it falls without control."""

from __future__ import annotations

import numpy as np
import pytest

from coachlab.learners.features import RBFGrid
from coachlab.sims import wedge
from coachlab.sims.wedge import Wedge, WedgeParams, expert
from coachlab.teaching.episodes import run_batch


def _rollout(task: Wedge, controller, n_steps: int | None = None) -> tuple[float, int | None]:  # type: ignore[no-untyped-def]
    """Mean |theta| over the horizon and the step of failure (None if it stayed up)."""
    states = task.reset(1)
    total = 0.0
    horizon = n_steps or task.spec.max_steps
    for t in range(horizon):
        actions = controller(task.observe(states))
        total += float(task.step_cost(states, actions)[0])
        states = task.step(states, actions)
        if task.is_failed(states)[0]:
            return total / horizon, t
    return total / horizon, None


def test_linearisation_matches_finite_differences() -> None:
    p = WedgeParams()
    a, b = wedge.linearisation(p)
    eps = 1e-6
    observed = [0, 1, 3]
    for j, col in enumerate(observed):
        plus, minus = np.zeros((1, 4)), np.zeros((1, 4))
        plus[0, col], minus[0, col] = eps, -eps
        d = wedge.derivatives(p, plus, np.zeros(1)) - wedge.derivatives(p, minus, np.zeros(1))
        np.testing.assert_allclose(d[0, [0, 1, 3]] / (2 * eps), a[:, j], rtol=1e-6, atol=1e-6)
    d_u = wedge.derivatives(p, np.zeros((1, 4)), np.array([1.0]))
    np.testing.assert_allclose(d_u[0, [0, 1, 3]], b[:, 0], rtol=1e-12)


def test_upright_is_unstable_and_motor_can_hold_small_tilts() -> None:
    p = WedgeParams()
    a, _ = wedge.linearisation(p)
    assert np.max(np.linalg.eigvals(a).real) > 5.0  # falls with a time constant < 0.2 s
    stall = p.torque_constant / p.resistance * p.volts_max
    assert stall > p.mass_total * p.gravity * p.com_height * np.sin(p.start_theta)


def test_falls_without_control() -> None:
    task = Wedge()
    _, failed_at = _rollout(task, lambda obs: np.zeros((obs.shape[0], 1)))
    assert failed_at is not None and failed_at < 30  # measured: step 21 (0.44 s)


def test_expert_balances() -> None:
    task = Wedge()
    cost, failed_at = _rollout(task, expert)
    assert failed_at is None
    assert cost == pytest.approx(0.00082, abs=0.0001)  # stated in the expert's docstring


@pytest.mark.parametrize("start", [-0.25, -0.1, 0.2, 0.25])
def test_expert_recovers_from_large_tilts(start: float) -> None:
    task = Wedge(WedgeParams(start_theta=start))
    cost, failed_at = _rollout(task, expert)
    assert failed_at is None
    assert cost < 0.02


def test_fall_is_charged_the_failure_angle_for_missing_steps() -> None:
    """In the episode kernel a fall costs more than any balancing rollout (mean over 1000 steps)."""
    task = Wedge()
    grid = RBFGrid.for_task(task.spec)
    theta = np.zeros((2, task.spec.n_features, 1))  # u = 0: falls
    batch = run_batch(task, grid, theta, rng=np.random.default_rng(0))
    assert np.all(batch.failed)
    n = int(batch.n_steps[0])
    assert n < 30
    # The lived steps cost at most the failure angle each, the missing ones exactly it.
    limit = task.params.theta_limit
    assert limit * (1000 - n) / 1000 < batch.costs[0] <= limit
    np.testing.assert_allclose(
        task.fail_cost(np.zeros((2, 4)), np.array([0, 1000])), [1000 * limit, 0.0]
    )
