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

import numpy as np
from numpy.typing import NDArray

from coachlab.sims.base import (
    DT,
    IDENTITY_WXYZ,
    Body,
    BoolArray,
    FloatArray,
    Scene,
    TaskSpec,
    axis_angle_wxyz,
    check_actions,
    check_states,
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
    steps_per_target: int = 25
    dt: float = DT


def forward_kinematics(q: FloatArray, params: ArmParams | None = None) -> FloatArray:
    """End-effector positions for joint angles.

    Args:
        q: ``(..., 3)`` joint angles (yaw, shoulder, elbow) [rad].
        params: Geometry (defaults).

    Returns:
        ``(..., 3)`` end-effector positions (x, y, z) [m], +z up, origin on the table under the
        yaw axis.
    """
    p = params or ArmParams()
    q = np.asarray(q, dtype=np.float64)
    yaw, shoulder, elbow = q[..., 0], q[..., 1], q[..., 2]
    reach = p.upper_length * np.cos(shoulder) + p.fore_length * np.cos(shoulder + elbow)
    height = p.upper_length * np.sin(shoulder) + p.fore_length * np.sin(shoulder + elbow)
    return np.stack([reach * np.cos(yaw), reach * np.sin(yaw), p.base_height + height], axis=-1)


def inverse_kinematics(points: FloatArray, params: ArmParams | None = None) -> FloatArray:
    """Closed-form elbow-up IK, clipped to the joint limits.

    Unreachable points get the pose pointing straight at them (the elbow cosine is clipped to
    [-1, 1]), which is the closest reachable point when the point is too far.

    Args:
        points: ``(..., 3)`` target positions (x, y, z) [m].
        params: Geometry and limits (defaults).

    Returns:
        ``(..., 3)`` joint angles (yaw, shoulder, elbow) [rad] within the limits.
    """
    p = params or ArmParams()
    points = np.asarray(points, dtype=np.float64)
    x, y, z = points[..., 0], points[..., 1], points[..., 2] - p.base_height
    l1, l2 = p.upper_length, p.fore_length
    yaw = np.arctan2(y, x)
    reach = np.hypot(x, y)
    cos_elbow = (reach**2 + z**2 - l1**2 - l2**2) / (2.0 * l1 * l2)
    elbow = -np.arccos(np.clip(cos_elbow, -1.0, 1.0))
    shoulder = np.arctan2(z, reach) - np.arctan2(l2 * np.sin(elbow), l1 + l2 * np.cos(elbow))
    q = np.stack([yaw, shoulder, elbow], axis=-1)
    return np.clip(q, np.asarray(p.q_low), np.asarray(p.q_high))


def target_points(params: ArmParams | None = None) -> FloatArray:
    """The episode's fixed targets ``(n_targets, 3)`` [m].

    Joint angles from the additive quasi-random R3 sequence (Roberts 2018: frac(0.5 + i alpha),
    alpha = (1/phi3, 1/phi3^2, 1/phi3^3) with phi3 = 1.2207...) spread evenly over the target joint
    box, mapped through the forward kinematics. Plain arithmetic, so identical on every platform
    and numpy version.
    """
    p = params or ArmParams()
    phi3 = 1.2207440846057594  # real root of x^3 = x + 1
    alpha = np.array([1.0 / phi3, 1.0 / phi3**2, 1.0 / phi3**3])
    i = np.arange(p.n_targets, dtype=np.float64)[:, None]
    u = np.mod(0.5 + i * alpha, 1.0)
    low, high = np.asarray(p.target_q_low), np.asarray(p.target_q_high)
    return forward_kinematics(low + u * (high - low), p)


class Arm3DoF:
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

    def _states_at(self, index: NDArray[np.int64], q: FloatArray) -> FloatArray:
        out = np.empty((index.shape[0], 7))
        target = (index // self.params.steps_per_target) % self.params.n_targets
        out[:, :3] = self.targets[target]
        out[:, 3:6] = q
        out[:, 6] = index
        return out

    def reset(self, n_runs: int, *, rng: np.random.Generator | None = None) -> FloatArray:
        """First target, joints at home (no start noise; ``rng`` is accepted for the protocol)."""
        q = np.broadcast_to(np.asarray(self.params.q_home), (n_runs, 3))
        return self._states_at(np.zeros(n_runs, dtype=np.int64), q)

    def step(self, states: FloatArray, actions: FloatArray) -> FloatArray:
        """Set the joints to the clipped actions ``(n_runs, 3)`` [rad]; advance the step counter.

        After the last target the counter keeps counting and the target wraps to the first one.
        """
        states = check_states(states, self.spec)
        q = check_actions(actions, self.spec, states.shape[0])
        index = np.rint(states[:, 6]).astype(np.int64) + 1
        return self._states_at(index, q)

    def step_cost(self, states: FloatArray, actions: FloatArray) -> FloatArray:
        """End-effector error [cm] of the clipped joint angles ``actions`` for the target."""
        low, high = self.spec.action_bounds
        reached = forward_kinematics(np.clip(actions, low, high), self.params)
        err: FloatArray = 100.0 * np.linalg.norm(reached - states[:, :3], axis=1)
        return err

    def is_failed(self, states: FloatArray) -> BoolArray:
        """The arm never fails."""
        return np.zeros(states.shape[0], dtype=bool)

    def fail_cost(self, states: FloatArray, n_steps: NDArray[np.int64]) -> FloatArray:
        """Never charged (no failure)."""
        return np.zeros(states.shape[0])

    def observe(self, states: FloatArray) -> FloatArray:
        """The requested point (x, y, z) ``(n_runs, 3)`` [m]."""
        return states[:, :3]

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
    return inverse_kinematics(obs, params)
