"""The robust hybrid's gate and exploration floor, checked against values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from coachlab.learners.agent import Plan, after, is_taught, next_thetas, start
from coachlab.learners.robust import RobustConfig, gate, next_scale, reference_cost
from coachlab.learners.search import SearchConfig


def test_gate_hands_on_only_corrected_rollouts_no_worse_than_the_reference():
    corrected = np.array([True, True, False, True])
    cost = np.array([-50.0, -10.0, -90.0, -20.0])
    reference = np.array([-40.0, -40.0, -40.0, -20.0])
    # -50 <= -40 yes; -10 <= -40 no; uncorrected never; -20 <= -20 yes (ties pass).
    assert gate(corrected, cost, reference).tolist() == [True, False, False, True]


def test_reference_is_the_pibb_weighted_cost():
    costs = np.array([[0.0, 10.0]])
    # eq. 4 with h = 10: weights exp(0), exp(-10), normalised.
    w0, w1 = 1.0, math.exp(-10.0)
    expected = (w0 * 0.0 + w1 * 10.0) / (w0 + w1)
    assert reference_cost(costs, 10.0)[0] == pytest.approx(expected, rel=1e-12)


def test_scale_shrinks_when_the_best_cost_holds_and_grows_when_it_worsens():
    config = RobustConfig(low=0.01, start=0.01, shrink=0.5, grow=4.0, tolerance=0.0)
    scale = np.array([0.04, 0.015, 0.5, 0.01])
    best = np.array([-10.0, -10.0, -10.0, -10.0])
    previous = np.array([-5.0, -10.0, -20.0, -11.0])
    # held (-10 <= -5): 0.04 * 0.5 = 0.02; held (tie): max(0.01, 0.0075) = 0.01;
    # worse: min(1, 0.5 * 4) = 1; worse: 0.01 * 4 = 0.04.
    assert next_scale(config, scale, best, previous).tolist() == pytest.approx(
        [0.02, 0.01, 1.0, 0.04]
    )


def test_scale_tolerates_noise_within_a_fraction_of_the_previous_best():
    config = RobustConfig(low=0.01, start=0.01, shrink=0.5, grow=4.0, tolerance=0.1)
    scale = np.array([0.2, 0.2, 0.2])
    best = np.array([-95.0, -85.0, -1.0])
    previous = np.array([-100.0, -100.0, np.inf])
    # -95 <= -100 + 10: held -> 0.1; -85 > -90: worse -> 0.8; no previous iteration: held -> 0.1.
    assert next_scale(config, scale, best, previous).tolist() == pytest.approx([0.1, 0.8, 0.1])


def test_agent_step_applies_the_gate_and_the_floor():
    search = SearchConfig(n_samples=2, n_elite=1, sigma0=2.0)
    plan = Plan("robust", search, robust=RobustConfig(low=0.1, start=0.5, shrink=0.5, grow=4.0))
    rng = np.random.default_rng(0)
    state = start(plan, np.zeros((2, 3)), rng)
    assert is_taught(state)
    # Starts at N(0, sigma0^2 I) = variance 4 (the floor (0.5 * 2)^2 = 1 is below it).
    assert state.dist is not None and np.allclose(state.dist.cov, 4.0)
    theta = next_thetas(state)
    ends = theta + np.array([[[1.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]]])  # run 0 corrected
    state1 = after(plan, state, theta, ends, np.array([[-5.0], [-5.0]]), rng=rng)
    # Before any update the reference is +inf: run 0's theta' is handed on; run 1 (uncorrected)
    # gets a fresh sample, which differs from its start.
    assert state1.theta[0].tolist() == [1.0, 0.0, 0.0]
    assert not np.allclose(state1.theta[1], 0.0)
    theta2 = next_thetas(state1)
    state2 = after(plan, state1, theta2, theta2, np.array([[-7.0], [-3.0]]), rng=rng)
    assert state2.n_updates == 1
    # Best -7 (run 0) vs +inf: held -> 0.25; run 1 best -5 vs +inf: held -> 0.25.
    assert state2.scale is not None and state2.scale.tolist() == pytest.approx([0.25, 0.25])
    assert state2.dist is not None and np.all(state2.dist.cov >= (0.25 * 2.0) ** 2 - 1e-12)
    w = np.exp(-10.0 * np.array([1.0, 0.0]))  # run 0 costs (-5, -7): -7 is the best
    assert state2.reference is not None
    assert state2.reference[0] == pytest.approx((w[0] * -5 + w[1] * -7) / w.sum())
    # Next iteration: a corrected rollout worse than the reference is not handed on.
    theta3 = next_thetas(state2)
    ends3 = theta3 + 1.0
    state3 = after(plan, state2, theta3, ends3, np.array([[0.0], [0.0]]), rng=rng)
    assert not np.allclose(state3.theta, ends3[:, 0, :])


def test_robust_rejects_a_full_covariance():
    with pytest.raises(ValueError, match="diagonal"):
        Plan("robust", SearchConfig(full_covariance=True))
