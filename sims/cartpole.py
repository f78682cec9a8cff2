"""Cart-pole balancing: Barto-Sutton-Anderson dynamics, the paper's cost, and its drawing.

Equations and constants of Barto, Sutton & Anderson (1983), as in Gymnasium CartPole-v1
(``gymnasium/envs/classic_control/cartpole.py``), with a continuous force and the explicit Euler
integrator (positions advance with the old velocities, then the velocities). Failure limits
(|x| > 4 m, |theta| > 45 deg) and the 5000-step horizon follow the MATLAB source the paper used;
the cost C = sum_t (|x_t| - 1) is the paper's (Sect. 4.1, -5000 is perfect).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from coachlab.sims import ops
from coachlab.sims.base import (
    DT,
    IDENTITY_WXYZ,
    AlgebraTask,
    Body,
    FloatArray,
    Scene,
    TaskAlgebra,
    TaskSpec,
    axis_angle_wxyz,
    columns_to_rows,
    discrete_lqr,
)


@dataclass(frozen=True)
class CartPoleParams:
    """Physical constants (Barto, Sutton & Anderson 1983; same as Gymnasium CartPole-v1).

    Attributes:
        gravity: Gravitational acceleration [m/s^2].
        mass_cart: Cart mass [kg].
        mass_pole: Pole mass [kg].
        half_length: Distance from the pivot to the pole's centre of mass [m].
        force_max: Largest force magnitude [N] (continuous in [-force_max, force_max]).
        dt: Integration step [s].
        x_limit: |x| beyond this fails [m] (paper's MATLAB source).
        theta_limit: |theta| beyond this fails [rad] (45 deg, paper's MATLAB source).
        max_steps: Episode horizon [steps] (paper Sect. 4.1).
        start_tilt: Half-width of the start distribution of the pole angle [rad]: theta0 ~
            U(-start_tilt, start_tilt), the cart at rest at the centre, the pole at rest. The
            paper's MATLAB source (footnote 1) starts the pole slightly off upright ([0, 0, 0,
            0.01]); a random tilt of up to 0.05 rad (2.9 deg, inside the RBF grid's +-0.126 rad
            and recoverable by the LQR within +-10 N) makes every run start off balance, so the
            all-zero policy falls within a few seconds (cost about -100, perfect -5000).
        start_noise: Half-width of an optional extra uniform noise on every state variable.
    """

    gravity: float = 9.8
    mass_cart: float = 1.0
    mass_pole: float = 0.1
    half_length: float = 0.5
    force_max: float = 10.0
    dt: float = DT
    x_limit: float = 4.0
    theta_limit: float = np.deg2rad(45.0)
    max_steps: int = 5000
    start_tilt: float = 0.05
    start_noise: float = 0.0


class CartPoleCoeffs(NamedTuple):
    """What the cart-pole equations read (floats; see :class:`CartPoleParams`).

    ``gain`` is the expert's LQR gain K (u = -K s) [N/m, N s/m, N/rad, N s/rad].
    """

    gravity: float
    mass_cart: float
    mass_pole: float
    half_length: float
    force_max: float
    dt: float
    x_limit: float
    theta_limit: float
    gain: tuple[float, float, float, float]


def dynamics(c: CartPoleCoeffs, s: Any, u: Any) -> tuple[Any, Any, Any, Any]:
    """One explicit-Euler step (elementwise; see :mod:`coachlab.sims.ops`).

    Args:
        c: Coefficients.
        s: Columns x [m], x_dot [m/s], theta [rad], theta_dot [rad/s]; theta = 0 is upright,
            positive theta leans towards +x.
        u: Column 0 is the horizontal force on the cart [N], already within bounds.

    Returns:
        The next state's columns.
    """
    x, x_dot, theta, theta_dot = s[0], s[1], s[2], s[3]
    total_mass = c.mass_cart + c.mass_pole
    polemass_length = c.mass_pole * c.half_length
    cos_t = np.cos(theta)
    sin_t = np.sin(theta)
    temp = (u[0] + polemass_length * (theta_dot * theta_dot) * sin_t) / total_mass
    theta_acc = (c.gravity * sin_t - cos_t * temp) / (
        c.half_length * (4.0 / 3.0 - c.mass_pole * (cos_t * cos_t) / total_mass)
    )
    x_acc = temp - polemass_length * theta_acc * cos_t / total_mass
    return (
        x + c.dt * x_dot,
        x_dot + c.dt * x_acc,
        theta + c.dt * theta_dot,
        theta_dot + c.dt * theta_acc,
    )


def step_cost(c: CartPoleCoeffs, s: Any, u: Any) -> Any:
    """Paper cost per step: |x| - 1 [m]."""
    return np.abs(s[0]) - 1.0


def failed(c: CartPoleCoeffs, s: Any) -> Any:
    """|x| > 4 m or |theta| > 45 deg."""
    return (np.abs(s[0]) > c.x_limit) | (np.abs(s[2]) > c.theta_limit)


def observe(c: CartPoleCoeffs, s: Any) -> tuple[Any, Any, Any, Any]:
    """The full state is observed."""
    return (s[0], s[1], s[2], s[3])


def expert_rule(c: CartPoleCoeffs, o: Any) -> tuple[Any]:
    """LQR teacher u = -K s [N], clipped to +-force_max (elementwise)."""
    k = c.gain
    u = -(k[0] * o[0] + k[1] * o[1] + k[2] * o[2] + k[3] * o[3])
    return (ops.clip(u, -c.force_max, c.force_max),)


def coeffs(params: CartPoleParams, gain: FloatArray | None = None) -> CartPoleCoeffs:
    """The coefficient record of ``params`` (the LQR gain is computed unless given)."""
    p = params
    k = lqr_gain(p) if gain is None else gain
    return CartPoleCoeffs(
        p.gravity,
        p.mass_cart,
        p.mass_pole,
        p.half_length,
        p.force_max,
        p.dt,
        p.x_limit,
        float(p.theta_limit),
        (float(k[0]), float(k[1]), float(k[2]), float(k[3])),
    )


def step(params: CartPoleParams, states: FloatArray, forces: FloatArray) -> FloatArray:
    """One explicit-Euler step of ``(n_runs, 4)`` states under ``(n_runs,)`` forces [N]."""
    c = coeffs(params, gain=np.zeros(4))
    out: FloatArray = columns_to_rows(dynamics(c, states.T, (forces,)), states.shape[0])
    return out


class CartPole(AlgebraTask):
    """The cart-pole task (see module docstring). Features: 4 RBFs per variable = 256.

    The RBF grid spans x +-1.44 m, x_dot +-0.12 m/s, theta +-0.126 rad, theta_dot +-0.4 rad/s: the
    tight ranges of the paper group's own COACH code (DESIGN.md; with wide ranges COACH does not
    learn in 40 rollouts).
    """

    def __init__(self, params: CartPoleParams | None = None) -> None:
        self.params = params or CartPoleParams()
        p = self.params
        self.spec = TaskSpec(
            name="cartpole",
            state_names=("x", "x_dot", "theta", "theta_dot"),
            state_units=("m", "m/s", "rad", "rad/s"),
            action_names=("force",),
            action_units=("N",),
            action_low=(-p.force_max,),
            action_high=(p.force_max,),
            max_steps=p.max_steps,
            feature_low=(-1.44, -0.12, -0.126, -0.4),
            feature_high=(1.44, 0.12, 0.126, 0.4),
            n_centres=(4, 4, 4, 4),
            aggregate="sum",
            perfect_cost=-float(p.max_steps),
            dt=p.dt,
        )
        self.algebra = TaskAlgebra(coeffs(p), dynamics, step_cost, failed, observe, expert_rule)

    def reset(self, n_runs: int, *, rng: np.random.Generator | None = None) -> FloatArray:
        """Draw ``(n_runs, 4)`` starts: theta0 ~ U(+-start_tilt), the rest 0 (+ ``start_noise``).

        Without ``rng`` the centre of the distribution (upright at rest) is returned, for
        drawing only: every rollout (headless and live) passes its run's generator.
        """
        states = np.zeros((n_runs, 4))
        if rng is None:
            return states
        if self.params.start_tilt > 0:
            tilt = self.params.start_tilt
            states[:, 2] = rng.uniform(-tilt, tilt, size=n_runs)
        if self.params.start_noise > 0:
            noise = self.params.start_noise
            states += rng.uniform(-noise, noise, size=states.shape)
        return states

    def fail_cost(self, states: FloatArray, n_steps: NDArray[np.int64]) -> FloatArray:
        """No extra charge: a fallen pole simply stops collecting the -1 per step."""
        return np.zeros(states.shape[0])

    def scene(self) -> Scene:
        """Track, cart and pole; the pole pivots about the cart's top (y axis)."""
        half = self.params.half_length
        bodies = (
            Body("/track", "box", (2 * self.params.x_limit, 0.05, 0.02), (90, 90, 90)),
            Body("/cart", "box", (0.4, 0.25, 0.2), (40, 110, 200)),
            Body("/pole", "box", (0.04, 0.04, 2 * half), (220, 120, 30)),
        )
        cart_z = 0.12

        def poses(state: FloatArray) -> dict[str, tuple[FloatArray, FloatArray]]:
            x, theta = float(state[0]), float(state[2])
            pivot = np.array([x, 0.0, cart_z + 0.1])
            q = axis_angle_wxyz(np.array([0.0, 1.0, 0.0]), theta)
            centre = pivot + half * np.array([np.sin(theta), 0.0, np.cos(theta)])
            return {
                "/track": (np.array([0.0, 0.0, 0.01]), IDENTITY_WXYZ),
                "/cart": (np.array([x, 0.0, cart_z]), IDENTITY_WXYZ),
                "/pole": (centre, q),
            }

        return Scene(bodies, poses, camera_position=(0.0, -5.0, 1.5), camera_look_at=(0, 0, 0.6))


@lru_cache(maxsize=4)
def lqr_gain(params: CartPoleParams = CartPoleParams()) -> FloatArray:
    """Discrete LQR gain ``(4,)`` on the Euler linearisation about upright (Q = I, R = 1).

    u = -K s. Solved by iterating the discrete Riccati equation; DESIGN.md's calibration gives
    K ~ [-0.91, -2.13, -30.6, -7.84] for the default constants.
    """
    eps = 1e-6
    zero = np.zeros((1, 4))
    base = step(params, zero, np.zeros(1))[0]
    a = np.column_stack(
        [(step(params, zero + eps * np.eye(4)[i], np.zeros(1))[0] - base) / eps for i in range(4)]
    )
    b = ((step(params, zero, np.full(1, eps))[0] - base) / eps)[:, None]
    return discrete_lqr(a, b, np.eye(4), np.eye(1), max_iter=10_000, tol=1e-10)[0]


def expert_gain() -> FloatArray:
    """The LQR gain of :func:`expert` for the default constants ``(4,)``."""
    return lqr_gain(CartPoleParams())


def expert(obs: FloatArray) -> FloatArray:
    """Near-optimal LQR teacher ``(n_runs, 1)`` [N], clipped to +-10 N (-5000 from rest upright).

    Args:
        obs: ``(n_runs, 4)`` states [m, m/s, rad, rad/s].
    """
    return _default_task().expert_actions(obs)


@lru_cache(maxsize=1)
def _default_task() -> CartPole:
    return CartPole()
