"""DC-motor pendulum swing-up: the TU Delft DCSC setup, the paper's cost, a teacher and a drawing.

Model and constants of Adam, Busoniu & Babuska, "Experience replay for real-time reinforcement
learning control", IEEE Trans. SMC-C 42(2), 2012 (the DCSC inverted pendulum):

    J theta_ddot = -m g l sin(theta) - (b + K^2 / R) theta_dot + (K / R) u,

theta = 0 hangs down, theta = pi is the goal (upright); u in [-2, 2] V. The largest motor torque
(K / R) 2 V = 0.0113 N m is below m g l = 0.0227 N m, so the weight must be swung up. Integrated
with classical RK4 (two sub-steps per dt); after each step the angle is wrapped to (-pi, pi] and
the velocity clipped to +-30 rad/s (as in Adam et al.). 500 steps (10 s); cost per step
-(theta / pi)^4, C = sum_t -(theta_t / pi)^4 (paper Sect. 4.2; -500 would be perfect).
"""

from __future__ import annotations

from dataclasses import dataclass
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
)


@dataclass(frozen=True)
class PendulumParams:
    """Physical constants of the DCSC pendulum (Adam, Busoniu & Babuska 2012, Table I).

    Attributes:
        inertia: Pendulum inertia J about the motor axis [kg m^2].
        mass: Mass m of the weight [kg].
        gravity: Gravitational acceleration g [m/s^2].
        length: Distance l from the axis to the weight's centre of mass [m].
        damping: Viscous damping b [N m s/rad].
        torque_constant: Motor torque constant K [N m/A].
        resistance: Rotor resistance R [Ohm].
        volts_max: Largest voltage magnitude [V] (continuous in [-volts_max, volts_max]).
        speed_max: The angular velocity is clipped to +-speed_max after each step [rad/s].
        dt: Control period [s].
        n_substeps: RK4 sub-steps per control period.
        max_steps: Episode horizon [steps] (10 s).
        start_angle: Half-width of the start distribution [rad]: theta0 ~ U(+-start_angle)
            about hanging down, at rest (ours: 0.1 rad, a pendulum that is never hung exactly
            still; the paper does not give its start).
    """

    inertia: float = 1.91e-4
    mass: float = 0.055
    gravity: float = 9.81
    length: float = 0.042
    damping: float = 3e-6
    torque_constant: float = 0.0536
    resistance: float = 9.5
    volts_max: float = 2.0
    speed_max: float = 30.0
    dt: float = DT
    n_substeps: int = 2
    max_steps: int = 500
    start_angle: float = 0.1

    @property
    def gravity_torque(self) -> float:
        """Gravity torque m g l at horizontal; also the potential energy of the top [N m]."""
        return self.mass * self.gravity * self.length


class PendulumCoeffs(NamedTuple):
    """What the pendulum equations read (floats; see :class:`PendulumParams`)."""

    inertia: float
    mass: float
    gravity: float
    length: float
    damping: float
    torque_constant: float
    resistance: float
    volts_max: float
    speed_max: float
    dt: float
    n_substeps: int


def coeffs(params: PendulumParams) -> PendulumCoeffs:
    """The coefficient record of ``params``."""
    p = params
    return PendulumCoeffs(
        p.inertia,
        p.mass,
        p.gravity,
        p.length,
        p.damping,
        p.torque_constant,
        p.resistance,
        p.volts_max,
        p.speed_max,
        p.dt,
        int(p.n_substeps),
    )


def wrap_angle(theta: FloatArray) -> FloatArray:
    """Wrap angles [rad] to (-pi, pi] (so the goal is exactly +pi)."""
    out: FloatArray = ops.wrap(theta)
    return out


def accel(c: PendulumCoeffs, theta: Any, theta_dot: Any, volts: Any) -> Any:
    """Angular acceleration theta_ddot [rad/s^2] (equation in the module docstring)."""
    k = c.torque_constant
    viscous = c.damping + k * k / c.resistance
    torque = (
        -(c.mass * c.gravity * c.length) * np.sin(theta)
        - viscous * theta_dot
        + (k / c.resistance) * volts
    )
    return torque / c.inertia


def rk4(c: PendulumCoeffs, theta: Any, omega: Any, volts: Any, duration: float) -> tuple[Any, Any]:
    """RK4 over ``duration`` [s] in ``n_substeps`` equal sub-steps, without wrap or clip."""
    h = duration / c.n_substeps
    for _ in range(c.n_substeps):
        k1t, k1w = omega, accel(c, theta, omega, volts)
        k2t = omega + 0.5 * h * k1w
        k2w = accel(c, theta + 0.5 * h * k1t, k2t, volts)
        k3t = omega + 0.5 * h * k2w
        k3w = accel(c, theta + 0.5 * h * k2t, k3t, volts)
        k4t = omega + h * k3w
        k4w = accel(c, theta + h * k3t, k4t, volts)
        theta = theta + h / 6.0 * (k1t + 2.0 * k2t + 2.0 * k3t + k4t)
        omega = omega + h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
    return theta, omega


def dynamics(c: PendulumCoeffs, s: Any, u: Any) -> tuple[Any, Any]:
    """One control period (elementwise): RK4 sub-steps, then wrap the angle and clip the speed.

    Args:
        c: Coefficients.
        s: Columns theta [rad] (0 hangs down), theta_dot [rad/s].
        u: Column 0 is the motor voltage [V], already within bounds.
    """
    theta, omega = rk4(c, s[0], s[1], u[0], c.dt)
    return ops.wrap(theta), ops.clip(omega, -c.speed_max, c.speed_max)


def step_cost(c: PendulumCoeffs, s: Any, u: Any) -> Any:
    """Paper cost per step: -(theta / pi)^4 (-1 upright, 0 hanging down)."""
    q = s[0] / np.pi
    q2 = q * q
    return -(q2 * q2)


def failed(c: PendulumCoeffs, s: Any) -> Any:
    """The pendulum never fails."""
    return np.abs(s[0]) < 0.0


def observe(c: PendulumCoeffs, s: Any) -> tuple[Any, Any]:
    """The full state (theta, theta_dot) is observed."""
    return (s[0], s[1])


def expert_rule(c: PendulumCoeffs, o: Any) -> tuple[Any]:
    """Swing-up teacher (elementwise; see :func:`expert`)."""
    theta, theta_dot = o[0], o[1]
    mgl = c.mass * c.gravity * c.length
    error = ops.wrap(theta - np.pi)
    pd = -10.0 * error - 1.0 * theta_dot
    below = 0.5 * c.inertia * (theta_dot * theta_dot) - mgl * np.cos(theta) < mgl
    pump = ops.where(below, c.volts_max * ops.where(theta_dot >= 0.0, 1.0, -1.0), 0.0)
    u = ops.where(np.abs(error) < 0.5, pd, pump)
    return (ops.clip(u, -c.volts_max, c.volts_max),)


def acceleration(
    params: PendulumParams, theta: FloatArray, theta_dot: FloatArray, volts: FloatArray
) -> FloatArray:
    """Angular acceleration theta_ddot [rad/s^2] (equation in the module docstring)."""
    out: FloatArray = accel(coeffs(params), theta, theta_dot, volts)
    return out


def energy(params: PendulumParams, states: FloatArray) -> FloatArray:
    """Mechanical energy ``(n_runs,)`` [J]: 1/2 J theta_dot^2 - m g l cos(theta).

    It is -m g l hanging at rest and +m g l upright at rest.
    """
    theta, theta_dot = states[:, 0], states[:, 1]
    return 0.5 * params.inertia * theta_dot**2 - params.gravity_torque * np.cos(theta)


def integrate(
    params: PendulumParams, states: FloatArray, volts: FloatArray, duration: float
) -> FloatArray:
    """RK4 of ``(n_runs, 2)`` states over ``duration`` [s] under ``(n_runs,)`` volts, no wrap."""
    theta, omega = rk4(coeffs(params), states[:, 0], states[:, 1], volts, duration)
    return np.stack([theta, omega], axis=1)


def step(params: PendulumParams, states: FloatArray, volts: FloatArray) -> FloatArray:
    """One control period of ``(n_runs, 2)`` states under ``(n_runs,)`` voltages [V]."""
    out: FloatArray = columns_to_rows(dynamics(coeffs(params), states.T, (volts,)), states.shape[0])
    return out


class Pendulum(AlgebraTask):
    """The pendulum swing-up task (see module docstring). Features: 20 x 20 RBFs = 400.

    The RBF grid is periodic in theta: 20 centres over one turn, -pi + k 2 pi / 20 (the goal
    +pi = -pi is one), distances wrapped (``TaskSpec.feature_periods``). The goal sits on the
    angle's wrap, and a non-periodic grid over [-pi, pi] gave the states just below and just past
    the top disjoint features (overlap < 1e-21 at pi -+ 0.02 rad): two separately learned
    policies that the wobble about the top switched between (issue 14: a learned policy's
    voltage jumped by 2-7 V across the top). theta_dot spans the
    whole +-30 rad/s clip range: a swing-up passes the bottom at up to sqrt(4 m g l / J) = 21.8
    rad/s (the expert peaks at 21.4 rad/s) and a bang-bang policy reaches the 30 rad/s clip, so a
    narrower grid would leave the fast swings to the edge features.

    The start state is hanging at rest, [0, 0]; there is no failure.
    """

    def __init__(self, params: PendulumParams | None = None) -> None:
        self.params = params or PendulumParams()
        p = self.params
        self.spec = TaskSpec(
            name="pendulum",
            state_names=("theta", "theta_dot"),
            state_units=("rad", "rad/s"),
            action_names=("voltage",),
            action_units=("V",),
            action_low=(-p.volts_max,),
            action_high=(p.volts_max,),
            max_steps=p.max_steps,
            feature_low=(-np.pi, -p.speed_max),
            feature_high=(np.pi, p.speed_max),
            n_centres=(20, 20),
            feature_periods=(2.0 * np.pi, None),
            aggregate="sum",
            perfect_cost=-float(p.max_steps),
            dt=p.dt,
        )
        self.algebra = TaskAlgebra(
            coeffs(p), dynamics, step_cost, failed, observe, expert_rule, (accel, rk4)
        )

    def reset(self, n_runs: int, *, rng: np.random.Generator | None = None) -> FloatArray:
        """Draw ``(n_runs, 2)`` starts: theta0 ~ U(+-start_angle) about hanging down, at rest.

        Without ``rng`` the centre (hanging still), for drawing only.
        """
        states = np.zeros((n_runs, 2))
        if rng is not None and self.params.start_angle > 0:
            states[:, 0] = rng.uniform(-self.params.start_angle, self.params.start_angle, n_runs)
        return states

    def fail_cost(self, states: FloatArray, n_steps: NDArray[np.int64]) -> FloatArray:
        """Never charged (no failure)."""
        return np.zeros(states.shape[0])

    def scene(self) -> Scene:
        """Motor housing, rod and weight, swinging in the x-z plane (real size: l = 4.2 cm)."""
        length = self.params.length
        bodies = (
            Body("/motor", "cylinder", (0.02, 0.03), (70, 70, 80)),
            Body("/rod", "box", (0.006, 0.004, length), (200, 200, 210)),
            Body("/weight", "sphere", (0.009,), (220, 120, 30)),
        )
        pivot = np.array([0.0, 0.0, 0.1])
        # The motor axis is the y axis: a cylinder's +Z turned by -90 deg about x.
        motor_q = axis_angle_wxyz(np.array([1.0, 0.0, 0.0]), -0.5 * np.pi)

        def poses(state: FloatArray) -> dict[str, tuple[FloatArray, FloatArray]]:
            theta = float(state[0])
            # theta = 0 hangs along -z; positive theta swings the weight towards +x.
            direction = np.array([np.sin(theta), 0.0, -np.cos(theta)])
            q = axis_angle_wxyz(np.array([0.0, 1.0, 0.0]), np.pi - theta)
            return {
                "/motor": (pivot + np.array([0.0, 0.02, 0.0]), motor_q),
                "/rod": (pivot + 0.5 * length * direction, q),
                "/weight": (pivot + length * direction, IDENTITY_WXYZ),
            }

        return Scene(
            bodies, poses, camera_position=(0.0, -0.25, 0.12), camera_look_at=(0.0, 0.0, 0.1)
        )


def expert(obs: FloatArray, params: PendulumParams | None = None) -> FloatArray:
    """Analytic swing-up controller: energy pumping, then PD about the top.

    Within 0.5 rad of the top it applies u = -10 (theta - pi) - 1 theta_dot [V] (stiff enough to
    beat gravity: (K / R) 10 V/rad = 0.056 N m/rad > m g l = 0.023 N m/rad, and close to critically
    damped); elsewhere it pumps energy, u = 2 sign(theta_dot) [V] (sign(0) = +1, so it starts at
    rest), while the energy is below m g l (the energy of the top at rest) and coasts above it.

    Measured from the hanging start: C = -445.4 over 500 steps (DESIGN.md quotes about -448 for a
    prototype of the same rule); within 0.1 rad of the top after 64 steps (1.3 s), then holds it.

    Args:
        obs: ``(n_runs, 2)`` [theta rad, theta_dot rad/s].
        params: Physical constants (defaults).

    Returns:
        ``(n_runs, 1)`` voltages [V] within +-volts_max.
    """
    task = Pendulum(params) if params is not None else _DEFAULT
    return task.expert_actions(obs)


def key_to_h(key: str, states: FloatArray) -> FloatArray:
    """Effector-space key rule: turn an arrow key into a correction h on the voltage.

    Pressing "right" means "push the weight towards +x" and "up" "push it upwards"; since a
    positive torque moves the weight along (cos theta, sin theta) in the x-z plane, right gives
    h = sign(cos theta) and up h = sign(sin theta); left and down negate them (DESIGN.md).

    Args:
        key: "right", "left", "up" or "down" (an "Arrow" prefix, as in browser key names, is
            accepted, case-insensitive).
        states: ``(n_state,)`` or ``(n_runs, n_state)`` states; column 0 is theta [rad].

    Returns:
        h in {-1, 0, +1}, shape ``states.shape[:-1]`` (0 exactly at the rule's dead points).

    Raises:
        ValueError: For any other key.
    """
    name = key.lower().removeprefix("arrow")
    theta = np.asarray(states, dtype=np.float64)[..., 0]
    if name in ("right", "left"):
        h = np.sign(np.cos(theta))
    elif name in ("up", "down"):
        h = np.sign(np.sin(theta))
    else:
        raise ValueError(f"unknown key {key!r}; expected right, left, up or down")
    return -h if name in ("left", "down") else h


_DEFAULT = Pendulum()
