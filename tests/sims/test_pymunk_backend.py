"""pymunk backends against the analytic models over short horizons, with stated tolerances.

Measured (this machine, default SolverSettings: 20 sub-steps, 50 iterations):
- cart-pole, 0.5 s of +-10 N bang-bang from theta = 0.05 and -0.03: pymunk vs the same ODE
  integrated finely (explicit Euler at dt / 100) max |d theta| = 1.1e-3 rad; vs the task's
  explicit Euler at dt the difference is the Euler error itself, 0.072 rad (0.027 rad with +-2 N).
- wedge, 0.4 s at a constant 1 V from 0.05 and -0.03 rad (reaching 0.28 / -0.45 rad): max
  |d theta| = 1.6e-3 rad, |d theta_dot| = 1.4e-3 rad/s, |d omega| = 0.017 rad/s; 1 s balanced by
  the LQR expert, each model in its own loop: max |d theta| = 8e-5 rad.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pymunk")

from coachlab.sims import cartpole, wedge  # noqa: E402
from coachlab.sims.pymunk_backend import PymunkCartPole, PymunkWedge  # noqa: E402


def _bang_bang(t: int, amplitude: float, period: int) -> float:
    return amplitude if (t // period) % 2 == 0 else -amplitude


def _max_theta_gap(amplitude: float, period: int, fine: bool) -> float:
    task = cartpole.CartPole()
    backend = PymunkCartPole()
    fine_params = cartpole.CartPoleParams(dt=task.params.dt / 100)
    ours = np.array([[0.0, 0.0, 0.05, 0.0], [0.1, -0.2, -0.03, 0.1]])
    theirs = ours.copy()
    gap = 0.0
    for t in range(25):
        force = _bang_bang(t, amplitude, period)
        if fine:
            for _ in range(100):
                ours = cartpole.step(fine_params, ours, np.full(2, force))
        else:
            ours = task.step(ours, np.full((2, 1), force))
        theirs = backend.step(theirs, np.full((2, 1), force))
        gap = max(gap, float(np.max(np.abs(ours[:, 2] - theirs[:, 2]))))
    return gap


def test_cartpole_matches_the_continuous_equations() -> None:
    assert _max_theta_gap(10.0, 5, fine=True) < 2e-3


def test_cartpole_matches_the_euler_task_within_its_step_error() -> None:
    assert _max_theta_gap(2.0, 10, fine=False) < 0.04
    assert _max_theta_gap(10.0, 5, fine=False) < 0.1


def test_wedge_open_loop_fall_matches() -> None:
    task, backend = wedge.Wedge(), PymunkWedge()
    ours = task.reset(2)
    ours[1, 0] = -0.03
    theirs = ours.copy()
    gap = np.zeros(4)
    for _ in range(20):
        actions = np.full((2, 1), 1.0)
        ours, theirs = task.step(ours, actions), backend.step(theirs, actions)
        gap = np.maximum(gap, np.abs(ours - theirs).max(axis=0))
    assert abs(ours[0, 0]) > 0.2  # it really moved
    assert gap[0] < 3e-3 and gap[1] < 1e-2 and gap[3] < 0.05


def test_wedge_closed_loop_matches() -> None:
    task, backend = wedge.Wedge(), PymunkWedge()
    ours = task.reset(1)
    theirs = ours.copy()
    gap = 0.0
    for _ in range(50):
        ours = task.step(ours, wedge.expert(task.observe(ours)))
        theirs = backend.step(theirs, wedge.expert(task.observe(theirs)))
        gap = max(gap, float(abs(ours[0, 0] - theirs[0, 0])))
    assert gap < 5e-4
    assert abs(theirs[0, 0]) < 0.01  # the expert balances the pymunk wedge too


def test_backends_are_deterministic_and_validate_input() -> None:
    backend = PymunkWedge()
    states = wedge.Wedge().reset(3)
    actions = np.array([[1.0], [-30.0], [5.0]])
    first = backend.step(states, actions)
    np.testing.assert_array_equal(first, backend.step(states, actions))
    np.testing.assert_array_equal(first[1], backend.step(states[1:2], np.array([[-12.0]]))[0])
    with pytest.raises(ValueError):
        backend.step(states, np.zeros((2, 1)))
    with pytest.raises(ValueError):
        PymunkCartPole().step(np.zeros((1, 3)), np.zeros((1, 1)))
