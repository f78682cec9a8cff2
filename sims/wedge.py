"""Inverted wedge balanced by a reaction wheel: our model, the paper's cost, a teacher, a drawing.

The paper (Celemin et al. 2019, Sect. 4.3) uses an inverted wedge but gives no model; this one is
ours. A triangular wedge stands on its lower edge (a pivot on the ground) and carries a
motor-driven reaction wheel at its axis. With theta the tilt from upright (positive leans towards
+x) and omega the wheel's angular velocity (same sense as theta):

    (J_b + m_w l^2) theta_ddot = M g l_c sin(theta) - tau,
    J_w omega_dot = tau - b_w omega,
    tau = (K / R) (u - K omega),

J_b the wedge's inertia about its edge, m_w and J_w the wheel's mass and inertia, l the axle's
distance from the edge, M and l_c the total mass and the centre-of-mass distance, K and R the
motor's torque constant and resistance, u the motor voltage (DESIGN.md). The back-EMF and the
bearing friction act on omega rather than on the wheel's speed relative to the wedge (omega -
theta_dot); the difference is tiny because |theta_dot| << |omega| whenever the motor works.

|theta| > 30 deg fails. The cost is the mean |theta| [rad] over the episode (paper Table 2 reports
about 0.07 taught and 0.23 tele-operated); a fall is charged the failure angle for every step it
did not live, so falling early is never cheaper than balancing badly. Integrated with RK4, two
sub-steps per dt.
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
    AlgebraTask,
    Body,
    FloatArray,
    Scene,
    TaskAlgebra,
    TaskSpec,
    axis_angle_wxyz,
    columns_to_rows,
    discrete_lqr,
    quat_mul,
)


@dataclass(frozen=True)
class WedgeParams:
    """Physical constants (ours: a desk-sized wedge with a hobby-motor reaction wheel).

    The wedge is a uniform triangle standing on its apex, 25 cm tall with a 15 cm top (so the
    centre of mass of the wedge is 2/3 up); the wheel is a 150 g disc of radius 6 cm on a small
    12 V DC motor (K = 0.025 N m/A, R = 1 Ohm: 0.3 N m stall torque, 480
    rad/s no-load speed), values typical of reaction-wheel pendulum kits.

    Attributes:
        height: Wedge height from the edge to the top face [m].
        width: Width of the top face [m].
        mass_body: Wedge mass without the wheel [kg].
        mass_wheel: Wheel mass m_w [kg].
        radius_wheel: Wheel radius [m] (a uniform disc: J_w = m_w r^2 / 2).
        axle_height: Distance l from the edge to the wheel axle [m].
        gravity: Gravitational acceleration [m/s^2].
        torque_constant: Motor torque constant K [N m/A] (also the back-EMF constant [V s/rad]).
        resistance: Motor resistance R [Ohm].
        wheel_friction: Bearing friction b_w [N m s/rad].
        volts_max: Largest voltage magnitude [V].
        theta_limit: |theta| beyond this fails [rad] (30 deg).
        start_theta: Initial tilt [rad] (something to balance from the first step).
        start_noise: Half-width of the uniform noise on the start tilt [rad] (ours: 0.02, so
            runs start from different tilts about ``start_theta``).
        dt: Control period [s].
        n_substeps: RK4 sub-steps per control period.
        max_steps: Episode horizon [steps] (20 s).
    """

    height: float = 0.25
    width: float = 0.15
    mass_body: float = 0.4
    mass_wheel: float = 0.15
    radius_wheel: float = 0.06
    axle_height: float = 0.17
    gravity: float = 9.81
    torque_constant: float = 0.025
    resistance: float = 1.0
    wheel_friction: float = 1e-5
    volts_max: float = 12.0
    theta_limit: float = np.deg2rad(30.0)
    start_theta: float = 0.05
    start_noise: float = 0.02
    dt: float = DT
    n_substeps: int = 2
    max_steps: int = 1000

    @property
    def mass_total(self) -> float:
        """M = wedge + wheel [kg]."""
        return self.mass_body + self.mass_wheel

    @property
    def com_body(self) -> float:
        """Distance of the wedge's own centre of mass from the edge [m] (2/3 of a triangle)."""
        return 2.0 * self.height / 3.0

    @property
    def com_height(self) -> float:
        """l_c: distance of the total centre of mass from the edge [m]."""
        moment = self.mass_body * self.com_body + self.mass_wheel * self.axle_height
        return moment / self.mass_total

    @property
    def inertia_body(self) -> float:
        """J_b: the triangle's inertia about its apex [kg m^2], m (w^2 / 4 + 3 h^2) / 6."""
        return self.mass_body * (self.width**2 / 4.0 + 3.0 * self.height**2) / 6.0

    @property
    def inertia_wheel(self) -> float:
        """J_w: the wheel's inertia about its axle [kg m^2] (uniform disc)."""
        return 0.5 * self.mass_wheel * self.radius_wheel**2

    @property
    def inertia_pivot(self) -> float:
        """J_b + m_w l^2: what resists tilting [kg m^2]."""
        return self.inertia_body + self.mass_wheel * self.axle_height**2


class WedgeCoeffs(NamedTuple):
    """What the wedge equations read (floats derived from :class:`WedgeParams`).

    ``gain`` is the expert's LQR gain K on (theta, theta_dot, omega).
    """

    gravity_moment: float
    inertia_pivot: float
    inertia_wheel: float
    torque_constant: float
    resistance: float
    wheel_friction: float
    volts_max: float
    theta_limit: float
    dt: float
    n_substeps: int
    gain: tuple[float, float, float]


def coeffs(params: WedgeParams, gain: FloatArray | None = None) -> WedgeCoeffs:
    """The coefficient record of ``params`` (the LQR gain is computed unless given)."""
    p = params
    k = _gain(p)[0] if gain is None else gain
    return WedgeCoeffs(
        p.mass_total * p.gravity * p.com_height,
        p.inertia_pivot,
        p.inertia_wheel,
        p.torque_constant,
        p.resistance,
        p.wheel_friction,
        p.volts_max,
        float(p.theta_limit),
        p.dt,
        int(p.n_substeps),
        (float(k[0]), float(k[1]), float(k[2])),
    )


def torque(c: WedgeCoeffs, volts: Any, omega: Any) -> Any:
    """Motor torque tau = (K / R)(u - K omega) [N m] on the wheel (and -tau on the wedge)."""
    return (c.torque_constant / c.resistance) * (volts - c.torque_constant * omega)


def rates(c: WedgeCoeffs, s0: Any, s1: Any, s2: Any, s3: Any, volts: Any) -> tuple[Any, ...]:
    """Time derivatives of (theta, theta_dot, wheel angle, wheel speed) (elementwise)."""
    tau = torque(c, volts, s3)
    return (
        s1,
        (c.gravity_moment * np.sin(s0) - tau) / c.inertia_pivot,
        s3,
        (tau - c.wheel_friction * s3) / c.inertia_wheel,
    )


def dynamics(c: WedgeCoeffs, s: Any, u: Any) -> tuple[Any, Any, Any, Any]:
    """One control period (elementwise): RK4 sub-steps, then wrap the wheel angle to (-pi, pi].

    Args:
        c: Coefficients.
        s: Columns theta [rad], theta_dot [rad/s], wheel angle [rad], wheel speed [rad/s].
        u: Column 0 is the motor voltage [V], already within bounds.
    """
    h = c.dt / c.n_substeps
    volts = u[0]
    a, b, w, z = s[0], s[1], s[2], s[3]
    for _ in range(c.n_substeps):
        k1 = rates(c, a, b, w, z, volts)
        k2 = rates(
            c, a + 0.5 * h * k1[0], b + 0.5 * h * k1[1], w + 0.5 * h * k1[2], z + 0.5 * h * k1[3],
            volts,
        )  # fmt: skip
        k3 = rates(
            c, a + 0.5 * h * k2[0], b + 0.5 * h * k2[1], w + 0.5 * h * k2[2], z + 0.5 * h * k2[3],
            volts,
        )  # fmt: skip
        k4 = rates(c, a + h * k3[0], b + h * k3[1], w + h * k3[2], z + h * k3[3], volts)
        a = a + h / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        b = b + h / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        w = w + h / 6.0 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
        z = z + h / 6.0 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
    return a, b, ops.wrap(w), z


def step_cost(c: WedgeCoeffs, s: Any, u: Any) -> Any:
    """|theta| [rad]; the episode cost is its mean."""
    return np.abs(s[0])


def failed(c: WedgeCoeffs, s: Any) -> Any:
    """|theta| > 30 deg."""
    return np.abs(s[0]) > c.theta_limit


def observe(c: WedgeCoeffs, s: Any) -> tuple[Any, Any, Any]:
    """(theta, theta_dot, wheel speed)."""
    return (s[0], s[1], s[3])


def expert_rule(c: WedgeCoeffs, o: Any) -> tuple[Any]:
    """LQR balance u = -K (theta, theta_dot, omega) [V], clipped to +-volts_max (elementwise)."""
    k = c.gain
    u = -(k[0] * o[0] + k[1] * o[1] + k[2] * o[2])
    return (ops.clip(u, -c.volts_max, c.volts_max),)


def motor_torque(params: WedgeParams, volts: FloatArray, omega: FloatArray) -> FloatArray:
    """Motor torque tau = (K / R)(u - K omega) [N m] on the wheel (and -tau on the wedge)."""
    out: FloatArray = torque(coeffs(params, np.zeros(3)), volts, omega)
    return out


def derivatives(params: WedgeParams, states: FloatArray, volts: FloatArray) -> FloatArray:
    """Time derivative of ``(n_runs, 4)`` states under ``(n_runs,)`` voltages [V]."""
    s = states.T
    cols = rates(coeffs(params, np.zeros(3)), s[0], s[1], s[2], s[3], volts)
    out: FloatArray = columns_to_rows(cols, states.shape[0])
    return out


def step(params: WedgeParams, states: FloatArray, volts: FloatArray) -> FloatArray:
    """One control period of ``(n_runs, 4)`` states under ``(n_runs,)`` voltages [V]."""
    cols = dynamics(coeffs(params, np.zeros(3)), states.T, (volts,))
    out: FloatArray = columns_to_rows(cols, states.shape[0])
    return out


def linearisation(params: WedgeParams) -> tuple[FloatArray, FloatArray]:
    """Continuous-time (A, B) about upright at rest, observed state (theta, theta_dot, omega).

    Returns:
        ``A (3, 3)`` and ``B (3, 1)`` with x_dot = A x + B u, u in volts.
    """
    p = params
    k_r = p.torque_constant / p.resistance
    a = np.array(
        [
            [0.0, 1.0, 0.0],
            [p.mass_total * p.gravity * p.com_height / p.inertia_pivot, 0.0, 0.0],
            [0.0, 0.0, -(k_r * p.torque_constant + p.wheel_friction) / p.inertia_wheel],
        ]
    )
    a[1, 2] = k_r * p.torque_constant / p.inertia_pivot
    b = np.array([[0.0], [-k_r / p.inertia_pivot], [k_r / p.inertia_wheel]])
    return a, b


def _discretise(a: FloatArray, b: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """Zero-order-hold discretisation via the truncated exponential series (small, exact enough)."""
    n = a.shape[0]
    big = np.zeros((n + b.shape[1], n + b.shape[1]))
    big[:n, :n] = a * dt
    big[:n, n:] = b * dt
    term = np.eye(big.shape[0])
    expm = np.eye(big.shape[0])
    for k in range(1, 30):
        term = term @ big / k
        expm = expm + term
    return expm[:n, :n], expm[:n, n:]


def lqr_gain(params: WedgeParams, q: FloatArray | None = None, r: float = 1.0) -> FloatArray:
    """Discrete LQR gain ``(1, 3)`` at dt for u = -K (theta, theta_dot, omega).

    Args:
        params: Physical constants.
        q: State weight ``(3, 3)``; defaults to diag(100, 1, 1e-4) [1/rad^2, s^2/rad^2, s^2/rad^2].
        r: Voltage weight [1/V^2].

    Returns:
        The gain ``(1, 3)`` [V/rad, V s/rad, V s/rad].
    """
    q = np.diag([100.0, 1.0, 1e-4]) if q is None else q
    a, b = _discretise(*linearisation(params), params.dt)
    # Riccati value iteration; converges in a few hundred steps here.
    return discrete_lqr(a, b, q, r, max_iter=5000, tol=1e-12, relative=True)


class Wedge(AlgebraTask):
    """The inverted-wedge task (see module docstring). Features: 7 x 7 x 5 RBFs = 245.

    State ``(n_runs, 4)`` = [theta rad, theta_dot rad/s, wheel angle rad, wheel speed rad/s]; the
    wheel angle is kept for drawing only, the policy observes (theta, theta_dot, wheel speed).
    The grid spans theta +-0.3 rad, theta_dot +-1.5 rad/s and the wheel speed +-150 rad/s: the
    region the LQR expert visits when it recovers from tilts up to 0.2 rad (it catches at most
    0.25 rad at rest; beyond that the 0.3 N m motor saturates and the wheel runs away).

    Without control the default start (0.05 rad) falls past 30 deg after 22 steps (0.44 s).
    """

    def __init__(self, params: WedgeParams | None = None) -> None:
        self.params = params or WedgeParams()
        p = self.params
        self.spec = TaskSpec(
            name="wedge",
            state_names=("theta", "theta_dot", "wheel_angle", "wheel_speed"),
            state_units=("rad", "rad/s", "rad", "rad/s"),
            action_names=("voltage",),
            action_units=("V",),
            action_low=(-p.volts_max,),
            action_high=(p.volts_max,),
            max_steps=p.max_steps,
            feature_low=(-0.3, -1.5, -150.0),
            feature_high=(0.3, 1.5, 150.0),
            n_centres=(7, 7, 5),
            aggregate="mean",
            perfect_cost=0.0,
            dt=p.dt,
        )
        self.algebra = TaskAlgebra(
            coeffs(p), dynamics, step_cost, failed, observe, expert_rule, (torque, rates)
        )

    def reset(self, n_runs: int, *, rng: np.random.Generator | None = None) -> FloatArray:
        """Tilted by ``start_theta`` at rest, plus optional uniform noise on the tilt."""
        states = np.zeros((n_runs, 4))
        states[:, 0] = self.params.start_theta
        if rng is not None and self.params.start_noise > 0:
            noise = self.params.start_noise
            states[:, 0] += rng.uniform(-noise, noise, size=n_runs)
        return states

    def fail_cost(self, states: FloatArray, n_steps: NDArray[np.int64]) -> FloatArray:
        """The failure angle (0.5236 rad) for each of the ``max_steps - n_steps`` missing steps."""
        missing = np.maximum(self.params.max_steps - np.asarray(n_steps), 0)
        return self.params.theta_limit * missing.astype(np.float64)

    def scene(self) -> Scene:
        """Ground, wedge (a box stand-in for the prism) and wheel with a spoke, in the x-z plane.

        The wedge is drawn as a thin box from the edge to the top face; the wheel is a cylinder
        whose axis is y, with a spoke box so its spin is visible.
        """
        p = self.params
        bodies = (
            Body("/ground", "box", (1.0, 0.3, 0.01), (90, 90, 90)),
            Body("/wedge", "box", (0.5 * p.width, 0.04, p.height), (40, 110, 200)),
            Body("/wheel", "cylinder", (p.radius_wheel, 0.015), (200, 200, 210)),
            Body("/wheel_spoke", "box", (2.0 * p.radius_wheel, 0.018, 0.01), (220, 120, 30)),
        )
        y_axis = np.array([0.0, 1.0, 0.0])
        # A cylinder's +Z turned onto the y axis.
        cyl_to_y = axis_angle_wxyz(np.array([1.0, 0.0, 0.0]), -0.5 * np.pi)

        def poses(state: FloatArray) -> dict[str, tuple[FloatArray, FloatArray]]:
            theta, phi = float(state[0]), float(state[2])
            up = np.array([np.sin(theta), 0.0, np.cos(theta)])
            tilt = axis_angle_wxyz(y_axis, theta)
            spin = axis_angle_wxyz(y_axis, phi)
            axle = p.axle_height * up + np.array([0.0, -0.03, 0.0])
            return {
                "/ground": (np.array([0.0, 0.0, -0.005]), np.array([1.0, 0.0, 0.0, 0.0])),
                "/wedge": (0.5 * p.height * up, tilt),
                "/wheel": (axle, quat_mul(spin, cyl_to_y)),
                "/wheel_spoke": (axle + np.array([0.0, -0.01, 0.0]), spin),
            }

        return Scene(
            bodies, poses, camera_position=(0.0, -1.0, 0.25), camera_look_at=(0.0, 0.0, 0.12)
        )


def expert(obs: FloatArray, params: WedgeParams | None = None) -> FloatArray:
    """Discrete LQR balance controller u = -K (theta, theta_dot, omega), clipped to +-volts_max.

    Q = diag(100, 1, 1e-4), R = 1 on the zero-order-hold linearisation at dt (``lqr_gain``); the
    small weight on the wheel speed keeps the wheel from running away to its no-load speed.
    Measured from the default 0.05 rad start: mean |theta| = 0.00082 rad over 1000 steps; it
    recovers from any start tilt up to 0.25 rad at rest.

    Args:
        obs: ``(n_runs, 3)`` [theta rad, theta_dot rad/s, wheel speed rad/s].
        params: Physical constants (defaults).

    Returns:
        ``(n_runs, 1)`` voltages [V].
    """
    task = Wedge(params) if params is not None else _default_task()
    return task.expert_actions(obs)


@lru_cache(maxsize=8)
def _gain(params: WedgeParams) -> FloatArray:
    return lqr_gain(params)


@lru_cache(maxsize=1)
def _default_task() -> Wedge:
    return Wedge()
