"""Periodic RBF dimensions: centres over one period, distances wrapped, features continuous.

Expected values are computed by hand (the Gaussians of hand-wrapped distances), never by the
grid under test.
"""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from coachlab.learners.features import RBFGrid
from coachlab.sims import ops
from coachlab.sims.registry import make


def _normalised(distances, width):
    g = [math.exp(-0.5 * (d / width) ** 2) for d in distances]
    return [x / sum(g) for x in g]


def test_wrap_period_by_hand():
    # (-P/2, P/2] with P = 3: the half-open end goes to +1.5.
    got = ops.wrap_period(np.array([0.5, 1.5, -1.5, 4.0, -2.0, 3.0]), 3.0)
    np.testing.assert_allclose(got, [0.5, 1.5, 1.5, 1.0, 1.0, 0.0], atol=1e-15)
    # The angle wrap is the 2 pi case: both ends of the pendulum's wrap are +pi.
    assert ops.wrap(np.pi) == np.pi and ops.wrap(-np.pi) == np.pi


def test_three_centre_periodic_grid_by_hand():
    grid = RBFGrid((0.0,), (3.0,), (3,), (3.0,))
    np.testing.assert_allclose(grid.centres[0], [0.0, 1.0, 2.0])  # no duplicate centre at 3
    assert grid.widths == (1.0,)
    f = grid(np.array([[0.5], [2.9], [-0.1]]))
    # x = 0.5: distances 0.5, -0.5 and (0.5 - 2) wrapped = 1.5: [1, 1, 1/e] / (2 + 1/e).
    e1 = math.exp(-1.0)
    np.testing.assert_allclose(f[0], [1 / (2 + e1), 1 / (2 + e1), e1 / (2 + e1)], rtol=1e-12)
    # x = 2.9: distances to 0, 1, 2 wrapped: -0.1, -1.1, 0.9; x = -0.1 is the same angle.
    expected = _normalised([-0.1, -1.1, 0.9], 1.0)
    np.testing.assert_allclose(f[1], expected, rtol=1e-12)
    np.testing.assert_allclose(f[2], expected, rtol=1e-12)


def test_non_periodic_grid_is_unchanged_by_hand():
    grid = RBFGrid((0.0,), (2.0,), (3,))
    np.testing.assert_allclose(grid.centres[0], [0.0, 1.0, 2.0])
    f = grid(np.array([[2.9]]))
    np.testing.assert_allclose(f[0], _normalised([2.9, 1.9, 0.9], 1.0), rtol=1e-12)


def test_pendulum_features_are_continuous_across_the_top():
    spec = make("pendulum").spec
    grid = RBFGrid.for_task(spec)
    n = spec.n_centres[0]
    spacing = 2 * np.pi / n
    np.testing.assert_allclose(grid.centres[0], -np.pi + spacing * np.arange(n), atol=1e-15)
    assert grid.widths[0] == pytest.approx(spacing, rel=1e-15)
    # theta = pi and theta = -pi are one state: identical features.
    f = grid(np.array([[np.pi, 1.5], [-np.pi, 1.5]]))
    np.testing.assert_array_equal(f[0], f[1])
    # Just below the top and just past it (wrapped to -pi + d) mirror about the top's centre
    # (index 0, at -pi): centre k at -pi + k s pairs with centre -k (mod n).
    d = 0.02
    below, past = grid.factors(np.array([[np.pi - d, 0.0], [-np.pi + d, 0.0]]))[0]
    mirror = (-np.arange(n)) % n
    np.testing.assert_allclose(below, past[mirror], atol=1e-15)
    # ... and their features overlap nearly wholly: the top's centre weighs most in both.
    assert np.argmax(below) == np.argmax(past) == 0
    # By hand: from -pi + d, centre k (at -pi + k s) lies d - k s away, or one turn less,
    # d + (n - k) s, past the top (whichever is within half a turn).
    distances = [d - k * spacing if k <= n // 2 else d + (n - k) * spacing for k in range(n)]
    np.testing.assert_allclose(past, _normalised(distances, spacing), rtol=1e-12)
    np.testing.assert_allclose(grid(np.array([[np.pi - 1e-9, 0.0]])),
                               grid(np.array([[-np.pi + 1e-9, 0.0]])), atol=1e-8)  # fmt: skip


def test_top_centre_value_by_hand():
    # 4 centres over 2 pi: -pi, -pi/2, 0, pi/2 (width pi/2). At theta = pi: wrapped distances
    # 0, pi/2 (to -pi/2 going past the top), pi, pi/2 -> z = 0, 1, 2, 1.
    grid = RBFGrid((-np.pi,), (np.pi,), (4,), (2 * np.pi,))
    g = [1.0, math.exp(-0.5), math.exp(-2.0), math.exp(-0.5)]
    f = grid(np.array([[np.pi], [-np.pi]]))
    np.testing.assert_allclose(f, [[x / sum(g) for x in g]] * 2, rtol=1e-12)


@given(
    arrays(np.float64, st.tuples(st.integers(1, 5), st.just(3)), elements=st.floats(-20, 20)),
    st.integers(-3, 3),
)
def test_periodic_grid_rows_sum_to_one_and_repeat_each_period(obs, turns):
    grid = RBFGrid((-1.0, -np.pi, 0.0), (1.0, np.pi, 3.0), (3, 5, 2), (None, 2 * np.pi, None))
    f = grid(obs)
    assert f.shape == (obs.shape[0], 30)
    assert np.all(f >= 0)
    np.testing.assert_allclose(f.sum(axis=1), 1.0)
    shifted = obs.copy()
    shifted[:, 1] += turns * 2 * np.pi
    np.testing.assert_allclose(grid(shifted), f, atol=1e-9)


def test_periodic_variable_needs_its_period_as_the_range():
    with pytest.raises(ValueError, match="period"):
        RBFGrid((-np.pi,), (np.pi,), (4,), (np.pi,))
    with pytest.raises(ValueError, match="periods"):
        RBFGrid((-np.pi, 0.0), (np.pi, 1.0), (4, 2), (2 * np.pi,))
