"""The paper's formulas checked against numbers worked out by hand (issue 10, item 7).

Every expected value below is written out from the paper's equation (Celemin, Ruiz-del-Solar &
Kober 2019, /work/shared/paper.txt) with the arithmetic shown, never obtained by calling the code
under test. Mutations these tests were seen to catch (each made by hand, one at a time): the
eliteness h = 10 changed to 1, the epsilon decay dropped (epsilon0 every rollout), Algorithm 4's
corrected / uncorrected branches swapped.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from coachlab.learners.agent import Plan, after, start
from coachlab.learners.search import Gaussian, SearchConfig, tell, weights_for
from coachlab.learners.teacher import TeacherConfig
from coachlab.learners.weighting import cem_weights, pibb_weights
from coachlab.teaching.agents import AgentConfig, _teacher_run

# Eq. 4 with h = 10 (the paper's 1/lambda; Stulp & Sigaud 2012b) on costs [1, 2, 3]: normalised
# to [0, 0.5, 1], exp(-10 x) = [1, e^-5, e^-10] = [1, 0.006737947, 0.0000453999],
# sum 1.006783347, so P = [0.993262357, 0.006692549, 0.0000450940].
EQ4_COSTS = [1.0, 2.0, 3.0]
EQ4_P = [0.9932623568421745, 0.006692549116589288, 4.5094041236354885e-05]


def test_eq4_with_the_default_eliteness_h_10() -> None:
    np.testing.assert_allclose(pibb_weights(np.array([EQ4_COSTS]))[0], EQ4_P, rtol=1e-12)


def test_eq4_is_what_pibb_and_pibb_cma_use_by_default() -> None:
    for method in ("pibb", "pibb-cma"):
        w = weights_for(SearchConfig(method=method), np.array([EQ4_COSTS]))  # type: ignore[arg-type]
        np.testing.assert_allclose(w[0], EQ4_P, rtol=1e-12)


def test_eq4_is_invariant_to_cost_offset_and_scale() -> None:
    # Normalisation to [0, 1] (paper Sect. 2.1.2): 10 + 100 c gives the same P.
    costs = 10.0 + 100.0 * np.array([EQ4_COSTS])
    np.testing.assert_allclose(pibb_weights(costs)[0], EQ4_P, rtol=1e-12)


def test_eq5_and_eq6_one_update_by_hand() -> None:
    # One parameter, M = 3 samples theta = [0, 2, 4] with costs [3, 1, 2]: normalised [1, 0, 0.5],
    # P = [e^-10, 1, e^-5] / (1 + e^-5 + e^-10) = [0.0000450940, 0.993262357, 0.006692549].
    p = [4.5094041236354885e-05, 0.9932623568421745, 0.006692549116589288]
    mean = 0 * p[0] + 2 * p[1] + 4 * p[2]  # eq. 5: 2.013294910
    # eq. 6 about the NEW mean: sum P (theta - mean)^2 = 0.026773818
    cov6 = p[0] * (0 - mean) ** 2 + p[1] * (2 - mean) ** 2 + p[2] * (4 - mean) ** 2
    assert mean == pytest.approx(2.013294910150706, rel=1e-12)
    assert cov6 == pytest.approx(0.026773817995387226, rel=1e-12)
    sigma0 = 3.0  # old covariance 9
    config = SearchConfig(
        method="pibb-cma", n_samples=3, n_elite=2, sigma0=sigma0, adapt_rate=0.5, floor=0.0
    )
    dist = Gaussian(np.array([[1.0]]), np.array([[sigma0**2]]))
    thetas = np.array([[[0.0], [2.0], [4.0]]])
    new = tell(config, dist, thetas, np.array([[3.0, 1.0, 2.0]]))
    assert new.mean[0, 0] == pytest.approx(mean, rel=1e-12)
    # Low-pass filter with rate 0.5: 0.5 * 9 + 0.5 * 0.026773818 = 4.513386909.
    assert new.cov[0, 0] == pytest.approx(0.5 * 9.0 + 0.5 * cov6, rel=1e-12)
    assert new.cov[0, 0] == pytest.approx(4.513386908997694, rel=1e-12)


def test_eq6_default_floor_lets_sigma_shrink_far_below_sigma0() -> None:
    # With the default config, repeated updates on tightly clustered samples must take the
    # variance well below sigma0^2: the floor may not sit at sigma0 (issue 10, item 3).
    config = SearchConfig(method="pibb-cma")
    assert config.floor <= 0.1
    n = config.n_samples
    dist = Gaussian(np.zeros((1, 1)), np.full((1, 1), config.sigma0**2))
    thetas = np.linspace(-0.01, 0.01, n).reshape(1, n, 1)
    costs = np.arange(n, dtype=float).reshape(1, n)
    for _ in range(20):
        dist = tell(config, dist, thetas, costs)
    # Twenty halvings of 900 towards ~0 (rate 0.5): 900 * 0.5^20 < 0.001, so only the floor
    # (floor * sigma0)^2 holds it up.
    assert dist.cov[0, 0] == pytest.approx(max((config.floor * config.sigma0) ** 2, 0.0), abs=1e-3)
    assert dist.cov[0, 0] < 0.01 * config.sigma0**2


def test_cem_keeps_the_me_best_with_weight_one_over_me() -> None:
    # Paper eq. 2-3, M = 5, M_e = 2: costs [5, 1, 4, 2, 3] -> elites are samples 1 and 3.
    w = cem_weights(np.array([[5.0, 1.0, 4.0, 2.0, 3.0]]), 2)
    np.testing.assert_array_equal(w[0], [0.0, 0.5, 0.0, 0.5, 0.0])
    # Their mean: (10 + 30) / 2 = 20; eq. 3 about it: ((10 - 20)^2 + (30 - 20)^2) / 2 = 100.
    config = SearchConfig(method="cem", n_samples=5, n_elite=2, adapt_rate=1.0, floor=0.0)
    thetas = np.array([[[0.0], [10.0], [50.0], [30.0], [70.0]]])
    costs = np.array([[5.0, 1.0, 4.0, 2.0, 3.0]])
    new = tell(config, Gaussian(np.zeros((1, 1)), np.ones((1, 1))), thetas, costs)
    assert new.mean[0, 0] == pytest.approx(20.0)
    assert new.cov[0, 0] == pytest.approx(100.0)


def test_paper_cem_elite_count_is_5_of_10() -> None:
    config = SearchConfig.for_method("cem")
    assert (config.n_samples, config.n_elite) == (10, 5)  # paper Sect. 4: M = 10, M_e = 5


def test_epsilon_decays_by_095_per_rollout() -> None:
    # Paper Sect. 4.1: "diminished after every roll-out with a decay factor of 0.95".
    # 0.6 * 0.95^4 = 0.6 * 0.81450625 = 0.48870375; 0.6 * 0.95^10 = 0.359242164.
    t = TeacherConfig()
    assert float(t.epsilon(0)) == pytest.approx(0.6)
    assert float(t.epsilon(1)) == pytest.approx(0.57)
    assert float(t.epsilon(4)) == pytest.approx(0.48870375)
    assert float(t.epsilon(10)) == pytest.approx(0.3592421635430272)


def _eps(config: AgentConfig, i_rollout: int) -> float:
    run = _teacher_run(config, None, 0.0, i_rollout, 2)  # type: ignore[arg-type]
    return float(run.epsilon[0])


def test_runner_applies_the_epsilon_schedule_per_rollout() -> None:
    config = AgentConfig()
    assert _eps(config, 0) == pytest.approx(0.6)
    assert _eps(config, 4) == pytest.approx(0.48870375)


def test_advice_rollouts_stops_the_teacher_after_that_many_rollouts() -> None:
    config = AgentConfig(advice_rollouts=5)
    # Rollouts 0..4 are advised (0.6 * 0.95^4 = 0.48870375 at the fifth), rollout 5 on: none.
    assert _eps(config, 4) == pytest.approx(0.48870375)
    assert _eps(config, 5) == 0.0
    assert _eps(config, 50) == 0.0


def test_algorithm4_corrected_runs_theta_prime_uncorrected_samples_fresh() -> None:
    # Algorithm 4, lines 5-8: after a rollout whose theta' != theta the next rollout starts from
    # theta' (line 6); after an uncorrected one from a fresh sample of N(theta_k, Sigma_k)
    # (line 8, eq. 1): theta_k + sigma * z with z the generator's next standard normals.
    sigma0 = 2.0
    plan = Plan("simultaneous", SearchConfig(method="pibb-cma", sigma0=sigma0))
    theta0 = np.array([[1.0, -1.0], [3.0, 4.0]])
    state = start(plan, theta0, np.random.default_rng(0))
    begin = theta0[:, None, :]
    end = np.array([[[1.5, -1.0]], [[3.0, 4.0]]])  # run 0 corrected, run 1 not
    out = after(plan, state, begin, end, np.array([[-10.0], [-20.0]]), rng=np.random.default_rng(9))
    z = np.random.default_rng(9).standard_normal((2, 1, 2))[:, 0, :]
    np.testing.assert_array_equal(out.theta[0], [1.5, -1.0])
    np.testing.assert_allclose(out.theta[1], theta0[1] + sigma0 * z[1], rtol=1e-12)
    # Both executed vectors (theta' and the unchanged theta) join the update set (line 10).
    np.testing.assert_array_equal(out.done[:, 0, :], end[:, 0, :])
    assert not math.isclose(float(out.theta[1, 0]), 3.0)
