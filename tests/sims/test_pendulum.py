"""DC-motor pendulum: against scipy's solve_ivp, energy identities, the expert, the key rule."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from coachlab.sims import pendulum
from coachlab.sims.pendulum import Pendulum, PendulumParams, energy, expert, key_to_h, wrap_angle


def _reference(params: PendulumParams, state: np.ndarray, volts: float, n_steps: int) -> np.ndarray:
    def rhs(_t: float, y: np.ndarray) -> list[float]:
        acc = pendulum.acceleration(params, y[:1], y[1:], np.array([volts]))[0]
        return [y[1], acc]

    sol = solve_ivp(rhs, (0.0, n_steps * params.dt), state, rtol=1e-10, atol=1e-12)
    return sol.y[:, -1]


@pytest.mark.parametrize("volts", [-2.0, 0.0, 0.8, 2.0])
def test_rk4_matches_solve_ivp(volts: float) -> None:
    """Constant voltage for 0.2 s (10 steps) from varied states.

    Measured max error (RK4, h = 0.01 s): 3.6e-6 rad and 1.8e-5 rad/s; tolerance about 3x.
    """
    task = Pendulum()
    rng = np.random.default_rng(1)
    states = np.column_stack([rng.uniform(-np.pi, np.pi, 8), rng.uniform(-12, 12, 8)])
    ours = states.copy()
    for _ in range(10):
        ours = task.step(ours, np.full((8, 1), volts))
    for s, o in zip(states, ours, strict=True):
        ref = _reference(task.params, s, volts, 10)
        assert abs(wrap_angle(np.array([o[0] - ref[0]]))[0]) < 1e-5
        assert abs(o[1] - ref[1]) < 5e-5


def test_energy_conserved_without_input_or_damping() -> None:
    params = PendulumParams(damping=0.0, torque_constant=0.0)
    task = Pendulum(params)
    states = np.array([[0.5, 0.0], [2.5, 3.0], [-1.0, -8.0]])
    e0 = energy(params, states)
    for _ in range(250):
        states = task.step(states, np.zeros((3, 1)))
    drift = np.abs(energy(params, states) - e0) / params.gravity_torque
    assert np.all(drift < 1e-5)


def test_energy_decreases_with_damping() -> None:
    task = Pendulum()
    states = np.array([[0.5, 0.0], [2.5, 3.0], [-1.0, -8.0], [0.0, 20.0]])
    previous = energy(task.params, states)
    for _ in range(250):
        states = task.step(states, np.zeros((4, 1)))
        now = energy(task.params, states)
        assert np.all(now <= previous + 1e-15)
        previous = now


def test_wrap_and_clip() -> None:
    task = Pendulum()
    wrapped = wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, 0.0, -3.5]))
    np.testing.assert_allclose(wrapped, [np.pi, np.pi, np.pi, 0.0, 2 * np.pi - 3.5])
    out = task.step(np.array([[3.1, 29.9], [0.0, -40.0]]), np.array([[2.0], [-2.0]]))
    assert np.all(np.abs(out[:, 1]) <= 30.0)
    assert np.all((out[:, 0] > -np.pi) & (out[:, 0] <= np.pi))


def test_cannot_hold_horizontal() -> None:
    """Max motor torque 0.0113 N m < m g l 0.0227 N m: it must swing (DESIGN.md)."""
    p = PendulumParams()
    assert p.torque_constant / p.resistance * p.volts_max < p.gravity_torque
    assert p.torque_constant / p.resistance * p.volts_max == pytest.approx(0.0113, abs=1e-4)


def test_expert_swings_up() -> None:
    task = Pendulum()
    states = task.reset(1)
    cost = 0.0
    for _ in range(task.spec.max_steps):
        actions = expert(task.observe(states))
        cost += float(task.step_cost(states, actions)[0])
        states = task.step(states, actions)
    assert cost == pytest.approx(-445.4, abs=0.5)  # stated in the expert's docstring
    assert abs(wrap_angle(states[:, 0] - np.pi)[0]) < 1e-3


def test_key_rule() -> None:
    # Weight at the right (theta = pi/2): "up" raises it (positive torque), "right" does nothing.
    right_side = np.array([np.pi / 2 - 0.1, 0.0])
    assert key_to_h("up", right_side) == 1.0
    assert key_to_h("down", right_side) == -1.0
    assert key_to_h("ArrowRight", right_side) == 1.0
    # Hanging down: right pushes towards +x (positive torque), up is ambiguous (theta = 0: h = 0).
    down = np.array([[0.0, 0.0], [0.2, 0.0]])
    np.testing.assert_array_equal(key_to_h("right", down), [1.0, 1.0])
    np.testing.assert_array_equal(key_to_h("left", down), [-1.0, -1.0])
    np.testing.assert_array_equal(key_to_h("up", down), [0.0, 1.0])
    # Near the top, right means a negative torque.
    assert key_to_h("right", np.array([3.0, 0.0])) == -1.0
    with pytest.raises(ValueError, match="unknown key"):
        key_to_h("space", down)
