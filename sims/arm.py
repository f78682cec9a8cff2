"""3-DoF arm inverse kinematics: our arm, the paper's cost, closed-form IK and a drawing.

The paper (Celemin et al. 2019, Sect. 4.4) teaches a robot arm to reach requested points; the
arm here is ours: a yaw joint about the vertical axis, then a shoulder and an elbow pitch joint,
links of 30 cm and 25 cm, the shoulder 20 cm above the table. The policy maps a requested 3-D
point to 3 joint angles; an episode is a fixed sequence of 20 target points and its cost is the
mean Euclidean end-effector error in cm (the paper's hybrids reach about 7 mm).

There are no dynamics: a step sets the joints to the action and moves on to the next target.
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
    quat_mul,
)


@dataclass(frozen=True)
class ArmParams:
    """Geometry, joint limits and targets of the arm (ours; a desk-top 3-DoF arm).

    Angles: yaw q1 about +z (0 points along +x); shoulder q2 is the upper arm's elevation above
    the horizontal; elbow q3 is the forearm's angle relative to the upper arm (0 = straight,
    negative = folded downwards, "elbow up").

    Attributes:
        base_height: Height of the shoulder above the table [m].
        upper_length: Shoulder-to-elbow length L1 [m].
        fore_length: Elbow-to-end-effector length L2 [m].
        q_low: Lower joint limits (yaw, shoulder, elbow) [rad].
        q_high: Upper joint limits (yaw, shoulder, elbow) [rad].
        q_home: Joint angles at reset [rad].
        target_q_low: Lower corner of the joint box the targets are drawn from [rad].
        target_q_high: Upper corner of that box [rad] (inside the limits, so every target is
            reachable with an elbow-up pose and stays above the table).
        n_targets: Targets per episode.
        start_q_noise: Half-width of the start distribution of each joint about ``q_home``
            [rad] (ours: 0.05 rad, so no two runs start in exactly the same pose).
        steps_per_target: Control steps each target is held (25 = 0.5 s at 50 Hz), so a
            teacher - a person or the simulated one - can correct the arm at every target.
        dt: Step period [s].
    """

    base_height: float = 0.20
    upper_length: float = 0.30
    fore_length: float = 0.25
    q_low: tuple[float, float, float] = (-0.5 * np.pi, -0.3, -2.8)
    q_high: tuple[float, float, float] = (0.5 * np.pi, 1.8, 0.0)
    q_home: tuple[float, float, float] = (0.0, 0.8, -1.6)
    target_q_low: tuple[float, float, float] = (-1.0, 0.2, -2.0)
    target_q_high: tuple[float, float, float] = (1.0, 1.2, -0.6)
    n_targets: int = 20
    start_q_noise: float = 0.05
    steps_per_target: int = 25
    dt: float = DT


#: Real root of x^3 = x + 1 (the R3 sequence's phi3, Roberts 2018).
PHI3 = 1.2207440846057594


class ArmCoeffs(NamedTuple):
    """What the arm equations read (floats; see :class:`ArmParams`)."""

    base_height: float
    upper_length: float
    fore_length: float
    q_low: tuple[float, float, float]
    q_high: tuple[float, float, float]
    target_low: tuple[float, float, float]
    target_high: tuple[float, float, float]
    alpha: tuple[float, float, float]
    n_targets: float
    steps_per_target: float


def coeffs(params: ArmParams) -> ArmCoeffs:
    """The coefficient record of ``params``."""
    p = params

    def floats(v: tuple[float, float, float]) -> tuple[float, float, float]:
        return (float(v[0]), float(v[1]), float(v[2]))

    return ArmCoeffs(
        p.base_height,
        p.upper_length,
        p.fore_length,
        floats(p.q_low),
        floats(p.q_high),
        floats(p.target_q_low),
        floats(p.target_q_high),
        (1.0 / PHI3, 1.0 / PHI3**2, 1.0 / PHI3**3),
        float(p.n_targets),
        float(p.steps_per_target),
    )


def fk(c: ArmCoeffs, yaw: Any, shoulder: Any, elbow: Any) -> tuple[Any, Any, Any]:
    """End-effector (x, y, z) [m] of joint angles [rad] (elementwise)."""
    reach = c.upper_length * np.cos(shoulder) + c.fore_length * np.cos(shoulder + elbow)
    height = c.upper_length * np.sin(shoulder) + c.fore_length * np.sin(shoulder + elbow)
    return reach * np.cos(yaw), reach * np.sin(yaw), c.base_height + height


def ik(c: ArmCoeffs, x: Any, y: Any, z_table: Any) -> tuple[Any, Any, Any]:
    """Closed-form elbow-up IK of a point [m], clipped to the joint limits (elementwise)."""
    z = z_table - c.base_height
    l1, l2 = c.upper_length, c.fore_length
    yaw = ops.arctan2(y, x)
    reach = np.hypot(x, y)
    cos_elbow = (reach * reach + z * z - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    elbow = -ops.arccos(ops.clip(cos_elbow, -1.0, 1.0))
    shoulder = ops.arctan2(z, reach) - ops.arctan2(l2 * np.sin(elbow), l1 + l2 * np.cos(elbow))
    return (
        ops.clip(yaw, c.q_low[0], c.q_high[0]),
        ops.clip(shoulder, c.q_low[1], c.q_high[1]),
        ops.clip(elbow, c.q_low[2], c.q_high[2]),
    )


def target(c: ArmCoeffs, index: Any) -> tuple[Any, Any, Any]:
    """The requested point [m] at step ``index`` (a float holding an integer; elementwise).

    Target i = (index // steps_per_target) mod n_targets has the joint angles of the additive
    quasi-random R3 sequence frac(0.5 + i alpha) spread over the target joint box.
    """
    i = np.mod(np.floor(index / c.steps_per_target), c.n_targets)
    lo, hi, al = c.target_low, c.target_high, c.alpha
    q0 = lo[0] + np.mod(0.5 + i * al[0], 1.0) * (hi[0] - lo[0])
    q1 = lo[1] + np.mod(0.5 + i * al[1], 1.0) * (hi[1] - lo[1])
    q2 = lo[2] + np.mod(0.5 + i * al[2], 1.0) * (hi[2] - lo[2])
    return fk(c, q0, q1, q2)


def dynamics(c: ArmCoeffs, s: Any, u: Any) -> tuple[Any, ...]:
    """Set the joints to the action [rad]; advance the step counter and the target."""
    index = s[6] + 1.0
    x, y, z = target(c, index)
    return (x, y, z, u[0], u[1], u[2], index)


def step_cost(c: ArmCoeffs, s: Any, u: Any) -> Any:
    """End-effector error [cm] of the joint angles ``u`` (within limits) for the target."""
    yaw = ops.clip(u[0], c.q_low[0], c.q_high[0])
    shoulder = ops.clip(u[1], c.q_low[1], c.q_high[1])
    elbow = ops.clip(u[2], c.q_low[2], c.q_high[2])
    x, y, z = fk(c, yaw, shoulder, elbow)
    dx, dy, dz = x - s[0], y - s[1], z - s[2]
    return 100.0 * np.sqrt(dx * dx + dy * dy + dz * dz)


def failed(c: ArmCoeffs, s: Any) -> Any:
    """The arm never fails."""
    return np.abs(s[0]) < 0.0


def observe(c: ArmCoeffs, s: Any) -> tuple[Any, Any, Any]:
    """The requested point (x, y, z) [m]."""
    return (s[0], s[1], s[2])


def expert_rule(c: ArmCoeffs, o: Any) -> tuple[Any, Any, Any]:
    """Closed-form IK teacher: target point [m] -> joint angles [rad] (elementwise)."""
    return ik(c, o[0], o[1], o[2])


def forward_kinematics(q: FloatArray, params: ArmParams | None = None) -> FloatArray:
    """End-effector positions ``(..., 3)`` [m] for joint angles ``(..., 3)`` [rad]."""
    q = np.asarray(q, dtype=np.float64)
    out = fk(coeffs(params or ArmParams()), q[..., 0], q[..., 1], q[..., 2])
    return np.stack(out, axis=-1)


def inverse_kinematics(points: FloatArray, params: ArmParams | None = None) -> FloatArray:
    """Closed-form elbow-up IK ``(..., 3)`` [rad] of points ``(..., 3)`` [m], within limits.

    Unreachable points get the pose pointing straight at them (the elbow cosine is clipped to
    [-1, 1]), which is the closest reachable point when the point is too far.
    """
    points = np.asarray(points, dtype=np.float64)
    out = ik(coeffs(params or ArmParams()), points[..., 0], points[..., 1], points[..., 2])
    return np.stack(np.broadcast_arrays(*out), axis=-1)


def target_points(params: ArmParams | None = None) -> FloatArray:
    """The episode's fixed targets ``(n_targets, 3)`` [m] (see :func:`target`)."""
    p = params or ArmParams()
    steps = np.arange(p.n_targets, dtype=np.float64) * p.steps_per_target
    return np.stack(target(coeffs(p), steps), axis=-1)


class Arm3DoF(AlgebraTask):
    """The arm IK task (see module docstring). Features: 5 x 5 x 5 RBFs on the target = 125.

    State ``(n_runs, 7)`` = [target x, y, z m, q1, q2, q3 rad, step index]: the requested point,
    the joint angles of the last action and the step counter (a float holding an integer; the
    target is ``targets[(index // steps_per_target) % n_targets]``). Actions are the 3 joint
    angles [rad], clipped to the joint limits. ``step`` sets the joints and advances the counter;
    the step cost is the end-effector error of the action in cm, averaged over the episode's
    20 x 25 steps (aggregate "mean"). No failure.

    The feature grid covers the bounding box of everything the target joint box can reach:
    x 0.10..0.55 m, y -0.45..0.45 m, z 0.0..0.65 m (measured 0.13..0.53, -0.44..0.44,
    0.01..0.62; the 20 targets span x 0.20..0.48, y -0.39..0.29, z 0.06..0.54).

    Corrections (later, in ``teaching``) are per joint: keys select a joint and the sign of h on
    that joint's action dimension; the other dimensions get h = 0.
    """

    def __init__(self, params: ArmParams | None = None) -> None:
        self.params = params or ArmParams()
        p = self.params
        self.targets = target_points(p)
        self.spec = TaskSpec(
            name="arm",
            state_names=("target_x", "target_y", "target_z", "q1", "q2", "q3", "index"),
            state_units=("m", "m", "m", "rad", "rad", "rad", "1"),
            action_names=("yaw", "shoulder", "elbow"),
            action_units=("rad", "rad", "rad"),
            action_low=tuple(float(v) for v in p.q_low),
            action_high=tuple(float(v) for v in p.q_high),
            max_steps=p.n_targets * p.steps_per_target,
            feature_low=(0.10, -0.45, 0.0),
            feature_high=(0.55, 0.45, 0.65),
            n_centres=(5, 5, 5),
            aggregate="mean",
            perfect_cost=0.0,
            dt=p.dt,
        )
        self.algebra = TaskAlgebra(
            coeffs(p), dynamics, step_cost, failed, observe, expert_rule, (fk, ik, target)
        )

    def _states_at(self, index: NDArray[np.int64], q: FloatArray) -> FloatArray:
        out = np.empty((index.shape[0], 7))
        target = (index // self.params.steps_per_target) % self.params.n_targets
        out[:, :3] = self.targets[target]
        out[:, 3:6] = q
        out[:, 6] = index
        return out

    def reset(self, n_runs: int, *, rng: np.random.Generator | None = None) -> FloatArray:
        """First target, joints ~ q_home + U(+-start_q_noise) ``(n_runs, 7)``.

        Without ``rng`` the joints are exactly at home (for drawing only).
        """
        q = np.broadcast_to(np.asarray(self.params.q_home), (n_runs, 3))
        if rng is not None and self.params.start_q_noise > 0:
            noise = self.params.start_q_noise
            q = q + rng.uniform(-noise, noise, size=(n_runs, 3))
        return self._states_at(np.zeros(n_runs, dtype=np.int64), q)

    def fail_cost(self, states: FloatArray, n_steps: NDArray[np.int64]) -> FloatArray:
        """Never charged (no failure)."""
        return np.zeros(states.shape[0])

    def scene(self) -> Scene:
        """Table, base, upper arm, forearm, end effector and the requested point."""
        p = self.params
        bodies = (
            Body("/table", "box", (1.4, 1.4, 0.02), (120, 100, 80)),
            Body("/base", "cylinder", (0.05, p.base_height), (70, 70, 80)),
            Body("/upper_arm", "box", (p.upper_length, 0.04, 0.04), (40, 110, 200)),
            Body("/forearm", "box", (p.fore_length, 0.03, 0.03), (60, 150, 230)),
            Body("/effector", "sphere", (0.02,), (220, 120, 30)),
            Body("/target", "sphere", (0.015,), (220, 40, 40)),
        )
        z_axis = np.array([0.0, 0.0, 1.0])
        y_axis = np.array([0.0, 1.0, 0.0])

        def poses(state: FloatArray) -> dict[str, tuple[FloatArray, FloatArray]]:
            yaw, shoulder, elbow = (float(v) for v in state[3:6])
            heading = np.array([np.cos(yaw), np.sin(yaw), 0.0])
            shoulder_pos = np.array([0.0, 0.0, p.base_height])
            upper_dir = np.cos(shoulder) * heading + np.array([0.0, 0.0, np.sin(shoulder)])
            fore_dir = np.cos(shoulder + elbow) * heading + np.array(
                [0.0, 0.0, np.sin(shoulder + elbow)]
            )
            elbow_pos = shoulder_pos + p.upper_length * upper_dir
            tip = elbow_pos + p.fore_length * fore_dir
            q_yaw = axis_angle_wxyz(z_axis, yaw)
            # A box's +x turned up by the pitch: rotation about y by -pitch, then the yaw.
            q_upper = quat_mul(q_yaw, axis_angle_wxyz(y_axis, -shoulder))
            q_fore = quat_mul(q_yaw, axis_angle_wxyz(y_axis, -(shoulder + elbow)))
            return {
                "/table": (np.array([0.2, 0.0, -0.01]), IDENTITY_WXYZ),
                "/base": (np.array([0.0, 0.0, 0.5 * p.base_height]), q_yaw),
                "/upper_arm": (shoulder_pos + 0.5 * p.upper_length * upper_dir, q_upper),
                "/forearm": (elbow_pos + 0.5 * p.fore_length * fore_dir, q_fore),
                "/effector": (tip, IDENTITY_WXYZ),
                "/target": (np.asarray(state[:3], dtype=np.float64), IDENTITY_WXYZ),
            }

        return Scene(
            bodies, poses, camera_position=(0.3, -1.2, 0.7), camera_look_at=(0.25, 0.0, 0.2)
        )


def expert(obs: FloatArray, params: ArmParams | None = None) -> FloatArray:
    """Closed-form IK teacher: ``(n_runs, 3)`` target points [m] -> ``(n_runs, 3)`` angles [rad].

    Every target is reachable, so its episode cost is round-off: measured mean error 2e-15 cm.
    """
    task = Arm3DoF(params) if params is not None else _default_task()
    return task.expert_actions(obs)


@lru_cache(maxsize=1)
def _default_task() -> Arm3DoF:
    return Arm3DoF()
