"""Property tests for the learners' maths (hypothesis)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from coachlab.learners.credit import CreditAssigner
from coachlab.learners.features import RBFGrid
from coachlab.learners.search import Gaussian, SearchConfig, adapted, ask, tell
from coachlab.learners.weighting import cem_weights, pibb_weights

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
cost_rows = arrays(np.float64, st.tuples(st.integers(1, 4), st.integers(2, 12)), elements=finite)


@given(cost_rows, st.floats(0.1, 50))
def test_pibb_weights_are_a_distribution_favouring_low_cost(costs, h):
    w = pibb_weights(costs, h)
    assert np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    # Lower cost never gets a smaller weight.
    for row_c, row_w in zip(costs, w, strict=True):
        order = np.argsort(row_c, kind="stable")
        assert np.all(np.diff(row_w[order]) <= 1e-12)


@given(cost_rows, st.data())
def test_cem_keeps_exactly_the_best_elites(costs, data):
    n_elite = data.draw(st.integers(1, costs.shape[1]))
    w = cem_weights(costs, n_elite)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    assert np.all((w == 0) | np.isclose(w, 1 / n_elite))
    assert np.all((w > 0).sum(axis=1) == n_elite)
    for row_c, row_w in zip(costs, w, strict=True):
        kept = row_c[row_w > 0]
        dropped = row_c[row_w == 0]
        if dropped.size:
            assert kept.max() <= dropped.min()


def test_cem_rejects_bad_elite_count():
    with pytest.raises(ValueError, match="n_elite"):
        cem_weights(np.zeros((1, 5)), 6)


@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_uniform_credit_weights_sum_to_one(a, b):
    lo, hi = min(a, b), max(a, b)
    credit = CreditAssigner.uniform(lo, hi)
    w = np.asarray(credit.weights)
    assert np.all(w >= 0)
    assert np.isclose(w.sum(), 1.0)
    assert credit.n_taps == round(hi / 0.02) + 1


def test_default_credit_window_is_steps_10_to_30():
    w = np.asarray(CreditAssigner.uniform().weights)
    assert np.flatnonzero(w).tolist() == list(range(10, 31))


def test_credit_from_pdf_matches_uniform_interior():
    credit = CreditAssigner.from_pdf(lambda d: ((d >= 0.2) & (d <= 0.6)) / 0.4, 0.8)
    w = np.asarray(credit.weights)
    assert np.isclose(w.sum(), 1.0)
    assert w[:9].sum() == 0 and w[32:].sum() == 0
    np.testing.assert_allclose(w[11:30], 1 / 20, rtol=0.02)


def test_credited_features_pick_the_right_past_steps():
    credit = CreditAssigner((0.0, 0.25, 0.75))
    history = np.zeros((1, 3, 2))
    # Ring positions: newest at index 1 -> one step ago at 0, two steps ago at 2.
    history[0, 1] = [1.0, 0.0]
    history[0, 0] = [0.0, 1.0]
    history[0, 2] = [2.0, 2.0]
    np.testing.assert_allclose(credit.credited(history, newest=1), [[1.5, 1.75]])


@given(arrays(np.float64, st.tuples(st.integers(1, 6), st.just(3)), elements=st.floats(-5, 5)))
def test_rbf_features_are_normalised_and_factorise(obs):
    grid = RBFGrid((-1.0, -2.0, 0.0), (1.0, 2.0, 3.0), (3, 4, 2))
    f = grid(obs)
    assert f.shape == (obs.shape[0], 24)
    assert np.all(f >= 0)
    np.testing.assert_allclose(f.sum(axis=1), 1.0)
    fs = grid.factors(obs)
    np.testing.assert_allclose(f, np.einsum("ri,rj,rk->rijk", *fs).reshape(len(obs), -1))


def test_rbf_far_from_the_grid_stays_finite():
    grid = RBFGrid((-1.0,), (1.0,), (4,))
    f = grid(np.array([[1e4], [-1e4]]))
    np.testing.assert_allclose(f, [[0, 0, 0, 1], [1, 0, 0, 0]], atol=1e-12)


def test_rbf_width_is_the_centre_spacing():
    grid = RBFGrid((0.0,), (3.0,), (4,))
    assert grid.widths == (1.0,)
    np.testing.assert_allclose(grid.centres[0], [0, 1, 2, 3])


@settings(deadline=None, max_examples=30)
@given(st.integers(0, 2**31 - 1), st.booleans(), st.floats(0.05, 1.0))
def test_covariance_stays_positive_definite(seed, full, rate):
    rng = np.random.default_rng(seed)
    cfg = SearchConfig(sigma0=2.0, adapt_rate=rate, floor=0.1, full_covariance=full)
    dist = Gaussian.isotropic(rng.normal(size=(2, 6)), cfg.sigma0, full=full)
    for _ in range(5):
        thetas = ask(dist, cfg.n_samples, rng=rng)
        dist = tell(cfg, dist, thetas, rng.normal(size=(2, cfg.n_samples)))
        if full:
            assert np.all(np.linalg.eigvalsh(dist.cov) >= (0.1 * 2.0) ** 2 * (1 - 1e-9))
        else:
            assert np.all(dist.cov >= (0.1 * 2.0) ** 2)


def test_eq6_adapts_about_the_new_mean():
    thetas = np.array([[[0.0], [2.0]]])
    w = np.array([[0.5, 0.5]])
    cov = adapted(thetas, w, np.array([[1.0]]), np.array([[9.0]]), rate=1.0, floor_var=0.0)
    np.testing.assert_allclose(cov, [[1.0]])
    low_passed = adapted(thetas, w, np.array([[1.0]]), np.array([[9.0]]), rate=0.5, floor_var=0.0)
    np.testing.assert_allclose(low_passed, [[5.0]])


def test_pibb_decays_covariance_and_moves_to_weighted_mean():
    cfg = SearchConfig(method="pibb", decay=0.9, sigma0=1.0)
    dist = Gaussian.isotropic(np.zeros((1, 2)), 1.0)
    thetas = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    new = tell(cfg, dist, thetas, np.array([[0.0, 1.0]]))
    w = pibb_weights(np.array([[0.0, 1.0]]), 10.0)[0]
    np.testing.assert_allclose(new.mean, [[w[0], w[1]]])
    np.testing.assert_allclose(new.cov, 0.9 * dist.cov)


def test_ask_is_deterministic_for_a_seed():
    dist = Gaussian.isotropic(np.zeros((3, 4)), 2.0)
    a = ask(dist, 5, rng=np.random.default_rng(7))
    b = ask(dist, 5, rng=np.random.default_rng(7))
    assert a.shape == (3, 5, 4)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"method": "nope"},
        {"n_samples": 1},
        {"sigma0": 0},
        {"decay": 1.5},
        {"floor": -1},
        {"n_elite": 20},
    ],
)
def test_search_config_rejects_out_of_range(kwargs):
    with pytest.raises(ValueError):
        SearchConfig(**kwargs)


def test_tell_rejects_nan_costs_and_bad_shapes():
    cfg = SearchConfig()
    dist = Gaussian.isotropic(np.zeros((1, 3)), 1.0)
    thetas = np.zeros((1, cfg.n_samples, 3))
    with pytest.raises(ValueError, match="finite"):
        tell(cfg, dist, thetas, np.full((1, cfg.n_samples), np.nan))
    with pytest.raises(ValueError, match="share"):
        tell(cfg, dist, thetas, np.zeros((1, 3)))


def test_advice_follows_eq_12_13():
    from coachlab.learners.teacher import advice

    teacher = np.array([[1.0, -1.0], [0.0, 0.0], [2.0, 2.0]])
    learner = np.zeros((3, 2))
    give = np.array([0.1, 0.1, 0.9])  # epsilon 0.5: rows 0 and 1 are advised, row 2 is not
    flip = np.array([[0.9, 0.1], [0.0, 0.0], [0.0, 0.0]])  # eta 0.2: row 0 dim 1 is a mistake
    h = advice(teacher, learner, 0.5, 0.2, give, flip)
    np.testing.assert_array_equal(h, [[1.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
