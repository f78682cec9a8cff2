"""The agent protocol: each of the six agents' rule, checked against the paper's algorithms."""

import numpy as np
import pytest

from coachlab.learners.agent import AGENTS, Plan, after, is_taught, mean_policy, next_thetas, start
from coachlab.learners.search import Gaussian, SearchConfig, ask, tell

CFG = SearchConfig(n_samples=3, n_elite=2, sigma0=1.0)


def _frozen(state):
    return [np.array(a) for a in (state.theta, state.done, state.costs)]


def test_simultaneous_follows_algorithm_4():
    plan = Plan("simultaneous", CFG)
    theta0 = np.zeros((2, 4))
    state = start(plan, theta0, np.random.default_rng(0))
    dist = Gaussian.isotropic(theta0, 1.0)
    first = next_thetas(state)
    np.testing.assert_array_equal(first[:, 0], dist.mean)  # line 2: first rollout with theta_k
    assert is_taught(state)

    end = first.copy()
    end[0, 0] += 0.5  # run 0 was corrected, run 1 was not
    expected_fresh = ask(dist, 1, rng=np.random.default_rng(3))[:, 0, :]
    rng = np.random.default_rng(3)
    before = _frozen(state)
    s1 = after(plan, state, first, end, np.array([[1.0], [2.0]]), rng=rng)
    for a, b in zip(before, _frozen(state), strict=True):
        np.testing.assert_array_equal(a, b)  # the old state is untouched
    nxt = next_thetas(s1)
    np.testing.assert_array_equal(nxt[0, 0], end[0, 0])  # line 6: continue from theta'
    np.testing.assert_array_equal(nxt[1, 0], expected_fresh[1])  # line 8: fresh sample

    end2 = nxt.copy()
    end2[1, 0] += 1.0
    s2 = after(plan, s1, nxt, end2, np.array([[0.5], [3.0]]), rng=rng)
    end3 = next_thetas(s2) + 0.25
    s3 = after(plan, s2, next_thetas(s2), end3, np.array([[0.2], [0.1]]), rng=rng)
    # line 13: the update uses the (theta', cost) pairs; the next iteration starts at theta_k+1
    recorded = np.concatenate([end, end2, end3], axis=1)
    costs = np.array([[1.0, 0.5, 0.2], [2.0, 3.0, 0.1]])
    expected = tell(CFG, dist, recorded, costs)
    np.testing.assert_array_equal(next_thetas(s3)[:, 0], expected.mean)
    np.testing.assert_array_equal(s3.dist.cov, expected.cov)
    assert s3.n_updates == 1 and s3.n_rollouts == 3 and s3.costs.shape == (2, 0)


@pytest.mark.parametrize("agent", ["cem", "pibb", "pibb-cma"])
def test_policy_search_asks_m_samples_and_tells_once_they_are_all_costed(agent):
    plan = Plan(agent, SearchConfig.for_method(agent, n_samples=4, n_elite=2, sigma0=0.5))
    theta0 = np.ones((3, 5))
    state = start(plan, theta0, np.random.default_rng(1))
    dist = Gaussian.isotropic(theta0, 0.5)
    samples = ask(dist, 4, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(next_thetas(state), samples)
    assert not is_taught(state)
    costs = np.arange(12.0).reshape(3, 4)[:, ::-1]
    # One at a time (the live session) ...
    rng = np.random.default_rng(2)
    one = state
    for k in range(4):
        run = next_thetas(one)[:, :1]
        one = after(plan, one, run, run, costs[:, k : k + 1], rng=rng)
    # ... or the whole iteration in one batch (the headless runner): the same update.
    batch = after(plan, state, samples, samples, costs, rng=np.random.default_rng(2))
    expected = tell(plan.search, dist, samples, costs)
    for s in (one, batch):
        np.testing.assert_array_equal(mean_policy(s), expected.mean)
        np.testing.assert_array_equal(s.dist.cov, expected.cov)
        assert s.n_updates == 1 and s.n_rollouts == 4
    np.testing.assert_array_equal(next_thetas(one), next_thetas(batch))
    np.testing.assert_array_equal(
        next_thetas(batch), ask(expected, 4, rng=np.random.default_rng(2))
    )


def test_coach_continues_from_the_corrected_weights():
    plan = Plan("coach", CFG)
    state = start(plan, np.zeros((2, 3)), np.random.default_rng(0))
    end = np.full((2, 1, 3), 0.7)
    s1 = after(plan, state, next_thetas(state), end, np.zeros((2, 1)), rng=np.random.default_rng(0))
    np.testing.assert_array_equal(next_thetas(s1), end)
    assert is_taught(s1) and s1.n_updates == 0


def test_sequential_teaches_n_coach_rollouts_then_searches_from_the_taught_policy():
    plan = Plan("sequential", SearchConfig(n_samples=3, n_elite=2, sigma0=0.01), n_coach=2)
    state = start(plan, np.zeros((1, 3)), np.random.default_rng(0))
    rng = np.random.default_rng(4)
    taught = np.array([[[0.1, 0.2, 0.3]]])
    s1 = after(plan, state, next_thetas(state), taught * 0.5, np.zeros((1, 1)), rng=rng)
    assert s1.phase == "coach"
    s2 = after(plan, s1, next_thetas(s1), taught, np.zeros((1, 1)), rng=rng)
    assert s2.phase == "ps" and not is_taught(s2)
    expected = ask(Gaussian.isotropic(taught[:, 0], 0.01), 3, rng=np.random.default_rng(4))
    np.testing.assert_array_equal(next_thetas(s2), expected)


def test_every_agent_has_a_plan_and_unknown_ones_are_refused():
    for agent in AGENTS:
        start(Plan(agent, CFG, 1), np.zeros((1, 2)), np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown agent"):
        Plan("random", CFG)
