"""Optional pymunk (7.x) backends for the cart-pole and the wedge, to cross-check the models.

Each backend offers the analytic task's ``step(states, actions)`` with the same state layout and
units, but integrates with pymunk's rigid-body solver: the cart slides in a groove joint and the
pole hangs on a pivot joint; the wedge is a triangle standing on its apex on a frictional ground
segment (a real contact that could slip or lift off), and the reaction wheel is a separate body
pinned at the axle, driven by equal and opposite motor torques on wheel and wedge.

Every row of every step is simulated in a freshly built space, so a step is a pure function of
its inputs (no warm-start impulses leak between rows or calls) and runs are bitwise deterministic.
This is slow (tens of microseconds per row and sub-step) and meant for validation, not for
experiments: the analytic models stay the reference (DESIGN.md, "Dependency facts"). pymunk is
imported lazily, inside the functions that need it.

Conventions: pymunk's plane is (x right, y up) with counter-clockwise angles; our theta leans
towards +x, i.e. clockwise, so pymunk angle = -theta (and likewise for the wheel).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from coachlab.sims.base import FloatArray, check_actions, check_states
from coachlab.sims.cartpole import CartPole, CartPoleParams
from coachlab.sims.wedge import Wedge, WedgeParams, motor_torque


@dataclass(frozen=True)
class SolverSettings:
    """pymunk solver settings.

    Attributes:
        n_substeps: pymunk steps per control period dt.
        iterations: Constraint/contact solver iterations per pymunk step.
        collision_slop: Allowed overlap of contacting shapes [m] (pymunk's default, 0.1, is meant
            for pixels and would let the wedge sink by 10 cm).
        friction: Friction coefficient of the wedge's edge and of the ground (pymunk multiplies
            them: the contact's coefficient is friction^2).
    """

    n_substeps: int = 20
    iterations: int = 50
    collision_slop: float = 1e-5
    friction: float = 1.0


def _space(settings: SolverSettings, gravity: float) -> Any:
    import pymunk

    space = pymunk.Space()
    space.gravity = (0.0, -gravity)
    space.iterations = settings.iterations
    space.collision_slop = settings.collision_slop
    return space


@dataclass
class PymunkCartPole:
    """Cart-pole in pymunk: cart in a horizontal groove, uniform pole (I = m l^2 / 3) on a pivot.

    Attributes:
        params: The analytic task's constants (masses, half length, gravity, dt, bounds).
        settings: pymunk solver settings.
    """

    params: CartPoleParams = field(default_factory=CartPoleParams)
    settings: SolverSettings = field(default_factory=SolverSettings)

    def __post_init__(self) -> None:
        self.spec = CartPole(self.params).spec

    def _step_row(self, state: FloatArray, force: float) -> FloatArray:
        import pymunk

        p = self.params
        half = p.half_length
        x, x_dot, theta, theta_dot = (float(v) for v in state)
        space = _space(self.settings, p.gravity)
        cart = pymunk.Body(p.mass_cart, float("inf"))
        cart.position = (x, 0.0)
        cart.velocity = (x_dot, 0.0)
        pole = pymunk.Body(p.mass_pole, p.mass_pole * half**2 / 3.0)
        pole.position = (x + half * np.sin(theta), half * np.cos(theta))
        pole.angle = -theta
        pole.angular_velocity = -theta_dot
        pole.velocity = (
            x_dot + theta_dot * half * np.cos(theta),
            -theta_dot * half * np.sin(theta),
        )
        groove = pymunk.GrooveJoint(space.static_body, cart, (-1e3, 0.0), (1e3, 0.0), (0.0, 0.0))
        pivot = pymunk.PivotJoint(cart, pole, (0.0, 0.0), (0.0, -half))
        space.add(cart, pole, groove, pivot)
        h = p.dt / self.settings.n_substeps
        for _ in range(self.settings.n_substeps):
            cart.force = (force, 0.0)  # pymunk clears forces after every step
            space.step(h)
        return np.array([cart.position.x, cart.velocity.x, -pole.angle, -pole.angular_velocity])

    def step(self, states: FloatArray, actions: FloatArray) -> FloatArray:
        """Advance ``(n_runs, 4)`` states [m, m/s, rad, rad/s] by dt; forces ``(n_runs, 1)`` [N].

        Forces are clipped to the bounds, as in the analytic task.
        """
        states = check_states(states, self.spec)
        forces = check_actions(actions, self.spec, states.shape[0])[:, 0]
        return np.stack([self._step_row(s, float(f)) for s, f in zip(states, forces, strict=True)])


@dataclass
class PymunkWedge:
    """Wedge on its edge with a reaction wheel, in pymunk (geometry and motor of ``WedgeParams``).

    The triangle (apex at the body origin, top face ``width`` wide at ``height``) stands with its
    apex ``settings.collision_slop`` into a static ground segment; contact and friction hold it.
    The wheel (a disc body without a shape) is pinned at the axle. Each pymunk step applies the
    motor torque tau (from the wheel's absolute speed, as in the analytic model) to the wheel and
    -tau to the wedge, and the bearing friction -b_w omega to the wheel only (the analytic model
    has no reaction of it on the wedge).

    The state has no contact position: each step re-places the apex at x = 0, so slip within a
    step shows up as a change of tilt only.

    Attributes:
        params: The analytic task's constants.
        settings: pymunk solver settings.
    """

    params: WedgeParams = field(default_factory=WedgeParams)
    settings: SolverSettings = field(default_factory=SolverSettings)

    def __post_init__(self) -> None:
        self.spec = Wedge(self.params).spec

    def _step_row(self, state: FloatArray, volts: float) -> FloatArray:
        import pymunk

        p, cfg = self.params, self.settings
        theta, theta_dot, phi, omega = (float(v) for v in state)
        space = _space(cfg, p.gravity)
        ground = pymunk.Segment(space.static_body, (-10.0, 0.0), (10.0, 0.0), 0.0)
        ground.friction = cfg.friction
        sink = cfg.collision_slop
        com = p.com_body
        wedge = pymunk.Body(p.mass_body, p.inertia_body - p.mass_body * com**2)
        wedge.center_of_gravity = (0.0, com)
        # Angle first: pymunk turns a body about its centre of gravity, which would move the apex.
        wedge.angle = -theta
        wedge.position = (0.0, -sink)
        wedge.angular_velocity = -theta_dot
        # pymunk's body velocity is that of the centre of gravity, turning about the apex.
        wedge.velocity = (theta_dot * com * np.cos(theta), -theta_dot * com * np.sin(theta))
        half_top = 0.5 * p.width
        shape = pymunk.Poly(wedge, [(0.0, 0.0), (half_top, p.height), (-half_top, p.height)])
        shape.friction = cfg.friction
        wheel = pymunk.Body(p.mass_wheel, p.inertia_wheel)
        arm = p.axle_height
        wheel.position = (arm * np.sin(theta), arm * np.cos(theta) - sink)
        wheel.velocity = (theta_dot * arm * np.cos(theta), -theta_dot * arm * np.sin(theta))
        wheel.angle = -phi
        wheel.angular_velocity = -omega
        axle = pymunk.PivotJoint(wedge, wheel, (0.0, arm), (0.0, 0.0))
        space.add(ground, wedge, shape, wheel, axle)
        h = p.dt / cfg.n_substeps
        u = np.array([volts])
        for _ in range(cfg.n_substeps):
            w = -wheel.angular_velocity
            tau = float(motor_torque(p, u, np.array([w]))[0])
            wheel.torque = -(tau - p.wheel_friction * w)
            wedge.torque = tau
            space.step(h)
        phi_new = -wheel.angle
        return np.array(
            [
                -wedge.angle,
                -wedge.angular_velocity,
                np.pi - np.mod(np.pi - phi_new, 2.0 * np.pi),
                -wheel.angular_velocity,
            ]
        )

    def step(self, states: FloatArray, actions: FloatArray) -> FloatArray:
        """Advance ``(n_runs, 4)`` wedge states by dt under voltages ``(n_runs, 1)`` [V]."""
        states = check_states(states, self.spec)
        volts = check_actions(actions, self.spec, states.shape[0])[:, 0]
        return np.stack([self._step_row(s, float(v)) for s, v in zip(states, volts, strict=True)])
