"""A coachlab task in one file: push a point mass on a rail to the origin and keep it there.

Everything a task is lives here: the dynamics, the cost, the failure test, the start
distribution, the feature bounds, the key map and the 3-D scene. The package's pyproject.toml
registers it in the ``coachlab.tasks`` entry-point group as ``pointmass``, so once installed
``coachlab experiment pointmass``, ``POST /api/sessions {"task": "pointmass"}`` and study files
know it (docs/tasks.md).

Model: a mass m on a frictionless rail under a force u [N], explicit Euler with dt = 0.02 s:
x' = x + dt v, v' = v + dt u / m. Cost per step: x^2 + 0.1 v^2 (quadratic, 0 at rest at the
origin). Failure: |x| > 2 m. Start: x = 1 m at rest, plus optional uniform noise.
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
)
from coachlab.teaching.keymaps import AxisKeyMap, KeyMap


@dataclass(frozen=True)
class PointMassParams:
    """Constants of the example (chosen for the example; no source to cite).

    Attributes:
        mass: Mass [kg].
        force_max: Largest force magnitude [N].
        x_limit: |x| beyond this fails [m].
        x_start: Start position [m].
        start_noise: Half-width of the optional uniform start noise on x and v [m, m/s].
        max_steps: Episode horizon [steps] (10 s at 50 Hz).
        gain: The expert's PD gains (u = -gain[0] x - gain[1] v) [N/m, N s/m].
    """

    mass: float = 1.0
    force_max: float = 2.0
    x_limit: float = 2.0
    x_start: float = 1.0
    start_noise: float = 0.0
    max_steps: int = 500
    gain: tuple[float, float] = (4.0, 4.0)


class Coeffs(NamedTuple):
    """What the equations read (floats)."""

    mass: float
    force_max: float
    x_limit: float
    dt: float
    kp: float
    kd: float


# The equations: elementwise functions of columns (numpy arrays or one row's floats), so the same
# code runs batched in numpy and compiled by coachlab's numba driver.


def dynamics(c: Coeffs, s: Any, u: Any) -> tuple[Any, Any]:
    """Explicit Euler: positions advance with the old velocity."""
    return (s[0] + c.dt * s[1], s[1] + c.dt * u[0] / c.mass)


def step_cost(c: Coeffs, s: Any, u: Any) -> Any:
    """x^2 + 0.1 v^2 [m^2]."""
    return s[0] * s[0] + 0.1 * (s[1] * s[1])


def failed(c: Coeffs, s: Any) -> Any:
    """Off the rail: |x| > x_limit."""
    return np.abs(s[0]) > c.x_limit


def observe(c: Coeffs, s: Any) -> tuple[Any, Any]:
    """The policy sees position and velocity."""
    return (s[0], s[1])


def expert_rule(c: Coeffs, o: Any) -> tuple[Any]:
    """A PD teacher, clipped to the force bounds."""
    return (ops.clip(-(c.kp * o[0] + c.kd * o[1]), -c.force_max, c.force_max),)


class PointMass(AlgebraTask):
    """The point-mass task (see the module docstring). Features: 7 x 7 RBFs."""

    def __init__(self, params: PointMassParams | None = None) -> None:
        self.params = p = params or PointMassParams()
        self.spec = TaskSpec(
            name="pointmass",  # must equal the entry point's name
            state_names=("x", "v"),
            state_units=("m", "m/s"),
            action_names=("force",),
            action_units=("N",),
            action_low=(-p.force_max,),
            action_high=(p.force_max,),
            max_steps=p.max_steps,
            feature_low=(-p.x_limit, -2.0),  # feature bounds: the RBF grid [m, m/s]
            feature_high=(p.x_limit, 2.0),
            n_centres=(7, 7),
            aggregate="sum",
            perfect_cost=0.0,
            dt=DT,
        )
        c = Coeffs(p.mass, p.force_max, p.x_limit, DT, p.gain[0], p.gain[1])
        self.algebra = TaskAlgebra(c, dynamics, step_cost, failed, observe, expert_rule)

    def reset(self, n_runs: int, *, rng: np.random.Generator | None = None) -> FloatArray:
        """Start distribution: x = x_start at rest, plus optional uniform noise."""
        states = np.zeros((n_runs, 2))
        states[:, 0] = self.params.x_start
        if rng is not None and self.params.start_noise > 0:
            noise = self.params.start_noise
            states += rng.uniform(-noise, noise, size=states.shape)
        return states

    def fail_cost(self, states: FloatArray, n_steps: NDArray[np.int64]) -> FloatArray:
        """Falling off charges the worst step cost for every step left."""
        left = self.spec.max_steps - np.asarray(n_steps)
        return left * self.params.x_limit**2

    def keymap(self) -> KeyMap:
        """Left / right: push the mass left / right."""
        return AxisKeyMap(1, what="force on the mass (+ is right)")

    def scene(self) -> Scene:
        """A rail and a ball (the 3-D view; the page's 2-D view draws the same)."""
        rail = Body("/rail", "box", (2 * self.params.x_limit, 0.05, 0.02), (120, 120, 120))
        ball = Body("/mass", "sphere", (0.1,), (200, 60, 60))

        def poses(state: FloatArray) -> dict[str, tuple[FloatArray, FloatArray]]:
            return {
                "/rail": (np.array([0.0, 0.0, 0.0]), IDENTITY_WXYZ),
                "/mass": (np.array([float(state[0]), 0.0, 0.1]), IDENTITY_WXYZ),
            }

        return Scene((rail, ball), poses, camera_position=(0.0, -4.0, 1.0))
