"""The robust hybrid's trust test and its agent rule, checked against values worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from coachlab.learners.agent import Plan, advised, after, is_taught, next_thetas, start
from coachlab.learners.robust import RobustConfig, displacement, trusts
from coachlab.learners.search import Gaussian, SearchConfig, tell


def test_displacement_is_the_l1_distance_in_full_size_corrections():
    start_w = np.zeros((2, 2, 3))
    end_w = np.array(
        [
            [[1.0, -2.0, 0.0], [0.5, 0.0, 0.0]],  # |1| + |-2| + |0.5| = 3.5
            [[0.0, 0.0, 0.0], [-4.0, 4.0, 2.0]],  # 10
        ]
    )
    # Divided by e = 2: 1.75 and 5.
    assert displacement(start_w, end_w, 2.0).tolist() == pytest.approx([1.75, 5.0])


def test_trust_needs_enough_corrections_and_enough_coherence():
    config = RobustConfig(min_coherence=0.05, min_corrections=20, error=1.0)
    moved = np.array([2.0, 0.9, 1.0, 3.0, 0.0])
    n = np.array([40.0, 20.0, 20.0, 19.0, 0.0])
    # kappa = 2/40 = 0.05 (tie earns trust); 0.9/20 = 0.045 < 0.05; 1/20 = 0.05 with exactly
    # the minimum count; 3/19 is coherent but 19 < 20 corrections; no corrections: no trust.
    assert trusts(config, moved, n).tolist() == [True, False, True, False, False]


def test_config_and_plan_reject_impossible_trials():
    with pytest.raises(ValueError, match="n_trial"):
        RobustConfig(n_trial=0)
    with pytest.raises(ValueError, match="error"):
        RobustConfig(error=0.0)
    with pytest.raises(ValueError, match="fit in one iteration"):
        Plan("robust", SearchConfig(n_samples=2, n_elite=1), robust=RobustConfig(n_trial=3))


def _plan() -> Plan:
    search = SearchConfig(n_samples=3, n_elite=1, sigma0=2.0)
    robust = RobustConfig(n_trial=2, min_coherence=0.25, min_corrections=4, error=1.0)
    return Plan("robust", search, robust=robust)


def test_trial_decides_per_run_and_a_distrusted_run_goes_on_as_pure_policy_search():
    plan = _plan()
    rng = np.random.default_rng(0)
    origin = np.zeros((2, 2))
    state = start(plan, origin, rng)
    assert is_taught(state) and advised(state).tolist() == [True, True]
    # Trial rollout 1: run 0 moved 1.0 with 2 corrections, run 1 moved 0.2 with 2 corrections.
    t1 = next_thetas(state)
    np.testing.assert_array_equal(t1[:, 0], origin)  # Alg. 4 line 2: the mean first
    e1 = t1 + np.array([[[1.0, 0.0]], [[0.1, -0.1]]])
    s1 = after(
        plan, state, t1, e1, np.array([[-5.0], [-5.0]]), rng=rng, n_feedback=np.full((2, 1), 2)
    )
    assert s1.trusted is None  # still on trial
    np.testing.assert_array_equal(next_thetas(s1)[:, 0], e1[:, 0])  # both corrected: handed on
    # Trial rollout 2: run 0 moved 0.5 in 3 corrections; run 1 moved 0.3 in 3.
    t2 = next_thetas(s1)
    e2 = t2 + np.array([[[0.0, 0.5]], [[0.3, 0.0]]])
    s2 = after(plan, s1, t2, e2, np.array([[-7.0], [-1.0]]), rng=rng, n_feedback=np.full((2, 1), 3))
    # Run 0: kappa = (1.0 + 0.5) / 5 = 0.3 >= 0.25: trusted. Run 1: (0.2 + 0.3) / 5 = 0.1: not.
    assert s2.trusted is not None and s2.trusted.tolist() == [True, False]
    assert advised(s2).tolist() == [True, False]
    assert s2.evidence is not None
    np.testing.assert_allclose(s2.evidence, [[1.5, 5.0], [0.5, 5.0]])
    # Run 0 carries on with theta'; run 1 samples N(origin, sigma0^2 I), the first iteration's
    # distribution.
    assert s2.dist is not None
    np.testing.assert_array_equal(next_thetas(s2)[0, 0], e2[0, 0])
    np.testing.assert_array_equal(s2.dist.mean[1], origin[1])
    np.testing.assert_array_equal(s2.dist.cov[1], [4.0, 4.0])
    assert not np.allclose(next_thetas(s2)[1, 0], e2[1, 0])
    # Rollout 3 ends the iteration. Run 1's teacher is silent now (no advice: end = start).
    t3 = next_thetas(s2)
    e3 = t3 + np.array([[[0.25, 0.0]], [[0.0, 0.0]]])
    s3 = after(plan, s2, t3, e3, np.array([[-9.0], [-2.0]]), rng=rng, n_feedback=np.zeros((2, 1)))
    assert s3.n_updates == 1
    search = plan.search
    # Run 0: Alg. 4's update on its three (theta', cost) pairs, next rollout at the new mean.
    done0 = np.concatenate([e1[:1], e2[:1], e3[:1]], axis=1)
    dist0 = Gaussian.isotropic(origin[:1], 2.0)
    want0 = tell(search, dist0, done0, np.array([[-5.0, -7.0, -9.0]]))
    assert s3.dist is not None
    np.testing.assert_allclose(s3.dist.mean[0], want0.mean[0])
    np.testing.assert_allclose(s3.dist.cov[0], want0.cov[0])
    np.testing.assert_array_equal(next_thetas(s3)[0, 0], s3.dist.mean[0])
    # Run 1: its trial rollouts are left out, so the update is on its one PS sample alone
    # (weight 1): the mean moves onto it, eq. 6's new covariance is 0, low-passed with rate 0.5:
    # 0.5 * 4 = 2 per weight (the floor (0.01 * 2)^2 is far below).
    np.testing.assert_allclose(s3.dist.mean[1], t3[1, 0])
    np.testing.assert_allclose(s3.dist.cov[1], [2.0, 2.0])
    # ... and its next rollout is a sample of the new distribution, not the mean.
    assert not np.allclose(next_thetas(s3)[1, 0], s3.dist.mean[1])


def test_a_distrusted_run_never_hands_on_theta_prime():
    plan = _plan()
    rng = np.random.default_rng(1)
    state = start(plan, np.zeros((1, 2)), rng)
    for _ in range(2):  # two incoherent trial rollouts: 0.1 moved per 2 corrections
        t = next_thetas(state)
        state = after(
            plan, state, t, t + 0.05, np.array([[-1.0]]), rng=rng, n_feedback=np.full((1, 1), 2)
        )
    assert state.trusted is not None and state.trusted.tolist() == [False]
    t = next_thetas(state)
    # Even if a caller corrected it anyway, the PS run keeps its sample and the update uses it
    # (alone: the trial's entries are left out).
    s = after(plan, state, t, t + 1.0, np.array([[-3.0]]), rng=rng, n_feedback=np.ones((1, 1)))
    assert s.dist is not None
    np.testing.assert_allclose(s.dist.mean[0], t[0, 0])


def test_with_every_run_trusted_it_is_simultaneous_bit_for_bit():
    search = SearchConfig(n_samples=3, n_elite=1, sigma0=2.0)
    robust = Plan("robust", search, robust=RobustConfig(n_trial=2, min_coherence=0.0, error=1.0))
    simultaneous = Plan("simultaneous", search)
    theta0 = np.zeros((2, 2))
    rng_r, rng_s = np.random.default_rng(5), np.random.default_rng(5)
    r, s = start(robust, theta0, rng_r), start(simultaneous, theta0, rng_s)
    shift = np.array([[[0.5, 0.0]], [[0.0, 0.0]]])  # run 0 corrected, run 1 not (a fresh sample)
    for i in range(7):  # two updates and a bit, the trial inside the first iteration
        t_r, t_s = next_thetas(r), next_thetas(s)
        np.testing.assert_array_equal(t_r, t_s)
        costs = np.array([[-1.0 - i], [-2.0 + i]])
        fb = np.full((2, 1), 30)
        r = after(robust, r, t_r, t_r + shift, costs, rng=rng_r, n_feedback=fb)
        s = after(simultaneous, s, t_s, t_s + shift, costs, rng=rng_s)
    assert r.trusted is not None and r.trusted.all()
    assert r.dist is not None and s.dist is not None
    np.testing.assert_array_equal(r.dist.cov, s.dist.cov)


def test_the_trial_needs_the_correction_counts():
    plan = _plan()
    state = start(plan, np.zeros((1, 2)), np.random.default_rng(0))
    t = next_thetas(state)
    with pytest.raises(ValueError, match="n_feedback"):
        after(plan, state, t, t, np.array([[-1.0]]), rng=np.random.default_rng(0))
