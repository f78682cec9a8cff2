"""Simultaneous COACH+PS follows Algorithm 4's rule for corrected vs. uncorrected rollouts."""

import numpy as np

from coachlab.learners.hybrid import Simultaneous
from coachlab.learners.search import Gaussian, SearchConfig, ask, tell


def test_algorithm_4_chains_corrected_and_samples_uncorrected():
    cfg = SearchConfig(n_samples=3, n_elite=2, sigma0=1.0)
    dist = Gaussian.isotropic(np.zeros((2, 4)), 1.0)
    hybrid = Simultaneous(cfg, dist)
    first = hybrid.first()
    np.testing.assert_array_equal(first, dist.mean)  # line 2: first rollout with theta_k

    corrected_end = first.copy()
    corrected_end[0] += 0.5  # run 0 was corrected, run 1 was not
    rng = np.random.default_rng(3)
    expected_fresh = ask(dist, 1, rng=np.random.default_rng(3))[:, 0, :]
    nxt = hybrid.after_rollout(first, corrected_end, np.array([1.0, 2.0]), rng=rng)
    np.testing.assert_array_equal(nxt[0], corrected_end[0])  # line 6: continue from theta'
    np.testing.assert_array_equal(nxt[1], expected_fresh[1])  # line 8: fresh N(theta_k, Sigma_k)

    second_end = nxt.copy()
    second_end[1] += 1.0
    nxt2 = hybrid.after_rollout(nxt, second_end, np.array([0.5, 3.0]), rng=rng)
    third_end = nxt2 + 0.25
    recorded = np.stack([corrected_end, second_end, third_end], axis=1)
    costs = np.array([[1.0, 0.5, 0.2], [2.0, 3.0, 0.1]])
    mean_after = hybrid.after_rollout(nxt2, third_end, costs[:, 2], rng=rng)
    # line 13: the update uses the (theta', cost) pairs, then the next iteration starts at theta_k+1
    expected = tell(cfg, dist, recorded, costs)
    np.testing.assert_allclose(mean_after, expected.mean)
    np.testing.assert_allclose(hybrid.dist.cov, expected.cov)
    assert hybrid.slot == 0 and hybrid.n_updates == 1
