"""3-DoF arm: forward/inverse kinematics round trips, targets, stepping, the IK expert."""

from __future__ import annotations

import numpy as np

from coachlab.sims.arm import (
    Arm3DoF,
    ArmParams,
    expert,
    forward_kinematics,
    inverse_kinematics,
    target_points,
)


def test_ik_inverts_fk_on_the_target_joint_box() -> None:
    p = ArmParams()
    rng = np.random.default_rng(0)
    q = rng.uniform(p.target_q_low, p.target_q_high, size=(2000, 3))
    np.testing.assert_allclose(inverse_kinematics(forward_kinematics(q)), q, atol=1e-9)


def test_fk_of_ik_reaches_reachable_points() -> None:
    p = ArmParams()
    rng = np.random.default_rng(1)
    q = rng.uniform(p.q_low, p.q_high, size=(2000, 3))
    q[:, 1] = np.clip(q[:, 1], -0.3, 1.5)  # keep the reach positive so yaw is unambiguous
    points = forward_kinematics(q)
    np.testing.assert_allclose(forward_kinematics(inverse_kinematics(points)), points, atol=1e-9)


def test_fk_known_poses() -> None:
    p = ArmParams()
    straight = forward_kinematics(np.array([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(straight, [p.upper_length + p.fore_length, 0, p.base_height])
    up = forward_kinematics(np.array([[np.pi / 2, np.pi / 2, 0.0]]))
    np.testing.assert_allclose(up, [[0, 0, p.base_height + 0.55]], atol=1e-12)
    sideways = forward_kinematics(np.array([np.pi / 2, 0.0, -np.pi / 2]))
    np.testing.assert_allclose(
        sideways, [0, p.upper_length, p.base_height - p.fore_length], atol=1e-12
    )


def test_targets_are_fixed_reachable_and_inside_the_grid() -> None:
    task = Arm3DoF()
    targets = target_points()
    assert targets.shape == (20, 3)
    np.testing.assert_array_equal(targets, Arm3DoF().targets)
    assert len(np.unique(targets.round(6), axis=0)) == 20
    assert np.all(targets[:, 2] > 0)  # above the table
    low, high = np.array(task.spec.feature_low), np.array(task.spec.feature_high)
    assert np.all((targets > low) & (targets < high))


def test_step_sets_joints_and_advances_targets() -> None:
    task = Arm3DoF()
    states = task.reset(2)
    np.testing.assert_array_equal(states[:, :3], task.targets[[0, 0]])
    q = np.array([[0.1, 0.5, -1.0], [9.0, 9.0, 9.0]])
    new = task.step(states, q)
    hold = task.params.steps_per_target
    np.testing.assert_array_equal(new[:, :3], task.targets[[0, 0]])  # target held for `hold`
    np.testing.assert_array_equal(new[0, 3:6], q[0])
    np.testing.assert_array_equal(new[1, 3:6], task.spec.action_high)  # clipped
    np.testing.assert_array_equal(new[:, 6], [1, 1])
    for _ in range(hold - 1):
        new = task.step(new, q)
    np.testing.assert_array_equal(new[:, :3], task.targets[[1, 1]])
    assert task.spec.max_steps == task.params.n_targets * hold


def test_cost_is_error_in_cm() -> None:
    task = Arm3DoF()
    states = task.reset(1)
    q = inverse_kinematics(states[:, :3])
    states_off = states.copy()
    states_off[0, 2] += 0.03  # target 3 cm higher than the pose reaches
    np.testing.assert_allclose(task.step_cost(states_off, q), [3.0], rtol=1e-9)


def test_expert_is_exact() -> None:
    task = Arm3DoF()
    states = task.reset(3)
    total = np.zeros(3)
    for _ in range(task.spec.max_steps):
        actions = expert(task.observe(states))
        total += task.step_cost(states, actions)
        states = task.step(states, actions)
    assert np.all(total / task.spec.max_steps < 1e-9)  # stated: round-off, about 2e-15 cm
