"""The robust hybrid's race: its decision rule and agent rule, against values worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from coachlab.learners.agent import Plan, advised, after, is_taught, mean_policy, next_thetas, start
from coachlab.learners.robust import (
    PS,
    TAUGHT,
    RobustConfig,
    improving,
    patience,
    schedule,
    with_block,
)
from coachlab.learners.search import Gaussian, SearchConfig, tell

# Blocks of M = 4 costs. Each has sample standard deviation sqrt(8/3) = 1.633 (deviations
# 0, +-2, 0 or +-2, 0, +-2, 0 about the mean), so the standard error of a difference of two
# block means is sqrt((8/3 + 8/3) / 4) = 1.155 and z = 2 puts the margin at 2.309.
T_GOOD = [-10.0, -12.0, -8.0, -10.0]  # mean -10
P_BAD = [-2.0, -4.0, -6.0, -4.0]  # mean -4: 6 behind, 6 / 1.633 = 3.67 -> waits 4 blocks
P_CLOSE = [-8.0, -10.0, -12.0, -10.0]  # mean -10: a tie
P_NEAR = [-7.0, -9.0, -11.0, -9.0]  # mean -9: 1 behind, within the margin: open race


def _last(t: list[float], p: list[float]) -> np.ndarray:
    return np.array([[t, p]])


def test_a_stream_far_behind_waits_its_gap_in_its_own_spreads():
    leader, wait = patience(RobustConfig(z=2.0), _last(T_GOOD, P_BAD))
    assert leader.tolist() == [TAUGHT] and wait.tolist() == [4]
    # The same race the other way round: the taught stream is the laggard.
    leader, wait = patience(RobustConfig(z=2.0), _last(P_BAD, T_GOOD))
    assert leader.tolist() == [PS] and wait.tolist() == [4]


def test_within_the_margin_the_race_is_open():
    for p in (P_CLOSE, P_NEAR):
        leader, wait = patience(RobustConfig(z=2.0), _last(T_GOOD, p))
        assert leader.tolist() == [-1] and wait.tolist() == [1]
    # Without a margin 1 behind is behind; in spreads of 1.633 it rounds up to one block.
    leader, wait = patience(RobustConfig(z=0.0), _last(T_GOOD, P_NEAR))
    assert leader.tolist() == [TAUGHT] and wait.tolist() == [1]
    # A margin wider than the gap of 6 (z = 6: 6.93) keeps the race open.
    leader, _ = patience(RobustConfig(z=6.0), _last(T_GOOD, P_BAD))
    assert leader.tolist() == [-1]


def test_a_laggard_whose_costs_never_varied_is_not_run_again():
    _, wait = patience(RobustConfig(), _last(T_GOOD, [-4.0, -4.0, -4.0, -4.0]))
    assert wait[0] > 10**6


def test_trend_sums_add_each_block_at_the_streams_next_rollout_indices():
    # Blocks [4, 0] then [2, 0] at x = 0, 1 and 2, 3: n 4, sum x 6, sum x^2 0 + 1 + 4 + 9 = 14,
    # sum y 6, sum x y 0 + 0 + 2 * 2 + 0 = 4, sum y^2 16 + 4 = 20; a second run stays apart.
    sums = with_block(np.zeros((2, 6)), np.array([[4.0, 0.0], [1.0, 1.0]]))
    sums = with_block(sums, np.array([[2.0, 0.0], [1.0, 1.0]]))
    assert sums[0].tolist() == [4.0, 6.0, 14.0, 6.0, 4.0, 20.0]
    assert sums[1].tolist() == [4.0, 6.0, 14.0, 4.0, 6.0, 4.0]


def _sums(costs: list[float]) -> list[float]:
    """Trend sums written out for the tests: n, sum x, sum x^2, sum y, sum x y, sum y^2."""
    xs = range(len(costs))
    return [
        float(len(costs)),
        float(sum(xs)),
        float(sum(x * x for x in xs)),
        sum(costs),
        sum(x * y for x, y in zip(xs, costs, strict=True)),
        sum(y * y for y in costs),
    ]


def test_improving_is_a_least_squares_slope_below_zero_beyond_z_standard_errors():
    # y = 4, 0, 2, 0 at x = 0..3: Cxx = 5, Cxy = -5, slope -1; Cyy = 11, residual sum of squares
    # 11 - 5 = 6, s^2 = 6 / 2 = 3, se = sqrt(3 / 5) = 0.775: t = 1.29.
    sums = np.array([_sums([4.0, 0.0, 2.0, 0.0])])
    assert improving(RobustConfig(z=1.0), sums).tolist() == [True]
    assert improving(RobustConfig(z=1.5), sums).tolist() == [False]
    # Exactly on a falling line (se 0) it improves; rising, flat or under 3 rollouts it does not.
    rows = np.array([_sums([3.0, 2.0, 1.0]), _sums([1.0, 2.0, 3.0]), _sums([5.0, 5.0, 5.0]),
                     _sums([9.0, 1.0]), [0.0] * 6])  # fmt: skip
    assert improving(RobustConfig(z=2.0), rows).tolist() == [True, False, False, False, False]


NAN = [np.nan] * 4
START = [-2.0, -4.0, -6.0, -4.0]  # the taught stream's first block, mean -4 (as P_BAD)
# Trend sums of the taught stream's rollouts. START then T_GOOD: Cxx = 42, Cxy = -50, slope
# -1.19; Cyy = 88, s^2 = (88 - 59.5) / 6 = 4.75, se = 0.336: t = 3.5, improving at z = 2.
FALLING = _sums(START + T_GOOD)
# START then mean -4.5: Cxy = -9, slope -0.214; Cyy = 19.5, s^2 = 2.93, se = 0.264: t = 0.81.
FLAT = _sums(START + [-3.0, -5.0, -7.0, -3.0])


def _schedule(cfg, t_last, p_last, idle, count, trend):
    return schedule(
        cfg, _last(t_last, p_last), np.array([idle]), np.array([count]), np.array([trend])
    ).tolist()


def test_the_teacher_gets_the_first_blocks_then_has_to_keep_improving():
    cfg = RobustConfig(z=2.0, n_first=2)
    assert _schedule(cfg, NAN, NAN, [0, 0], [0, 0], [0.0] * 6) == [True]
    assert _schedule(cfg, START, NAN, [0, 1], [1, 0], _sums(START)) == [True]  # 1 of 2 first
    # After them, P has not run: T's costs fell (t = 3.5 > 2): T runs on ...
    assert _schedule(cfg, T_GOOD, NAN, [0, 2], [2, 0], FALLING) == [True]
    # ... and did not (t = 0.81): P's first block.
    assert _schedule(cfg, [-3.0, -5.0, -7.0, -3.0], NAN, [0, 2], [2, 0], FLAT) == [False]
    # Improving and level with P: T. Level and not improving: P.
    assert _schedule(cfg, T_GOOD, P_CLOSE, [0, 1], [3, 1], FALLING) == [True]
    assert _schedule(cfg, START, [-3.0, -5.0, -7.0, -5.0], [0, 1], [3, 1], FLAT) == [False]
    # Not improving and ahead of P beyond the margin (z = 0.5: 0.58) but by less than one of
    # P's spreads (mean -4 vs -3: 1 < 1.633, P would catch up in one block): P. (FLAT's t = 0.81
    # is beyond z = 0.5, so here the costs rise: Cxy = +8, slope +0.19.)
    rising = _sums(START + [-4.0, -4.0, -2.0, -2.0])
    assert _schedule(RobustConfig(z=0.5, n_first=2), START, [-1.0, -3.0, -5.0, -3.0],
                     [1, 0], [3, 1], rising) == [False]  # fmt: skip


def test_blocks_after_the_sure_ones_go_on_while_the_costs_point_down_at_all():
    cfg = RobustConfig(z=2.0, n_first=3, n_sure=2)
    # After the 2 sure blocks FLAT's slope is -0.214: below 0, though not beyond z = 2 (t 0.81):
    # the 3rd block is taught; with rising costs (slope +0.19) it is P's.
    rising = _sums(START + [-4.0, -4.0, -2.0, -2.0])
    assert _schedule(cfg, [-3.0, -5.0, -7.0, -3.0], NAN, [0, 2], [2, 0], FLAT) == [True]
    assert _schedule(cfg, [-4.0, -4.0, -2.0, -2.0], NAN, [0, 2], [2, 0], rising) == [False]
    # After n_first = 3 blocks the margin applies again (t 0.81 < 2): P's first block.
    assert _schedule(cfg, [-3.0, -5.0, -7.0, -3.0], NAN, [0, 3], [3, 0], FLAT) == [False]
    # Once P has run, no block is taught for the slope alone: a level race needs the margin.
    assert _schedule(cfg, START, [-3.0, -5.0, -7.0, -5.0], [0, 1], [2, 1], FLAT) == [False]
    # n_sure above n_first: only n_first sure blocks; then the margin decides (FALLING: T).
    one = RobustConfig(z=2.0, n_first=1, n_sure=2)
    assert _schedule(one, START, NAN, [0, 1], [1, 0], FALLING) == [True]
    assert _schedule(one, START, NAN, [0, 1], [1, 0], FLAT) == [False]


def test_a_stream_far_ahead_runs_and_the_laggard_waits_its_gap():
    cfg = RobustConfig(z=2.0, n_first=1)
    # T at -10 is 6 (4 spreads) ahead of P at -4, not improving (T_GOOD alone: slope +0.4): T
    # runs until P has waited 4 blocks.
    for waited, taught_next in [(0, True), (3, True), (4, False), (6, False)]:
        got = _schedule(cfg, T_GOOD, P_BAD, [0, waited], [5, 1], _sums(T_GOOD))
        assert got == [taught_next], waited


def test_a_taught_stream_behind_ps_waits_its_gap():
    cfg = RobustConfig(z=2.0, n_first=1)
    # P at -10 is 6 ahead of T at -4 (4 of T's spreads): T waits 4 blocks of P, however
    # clearly its costs were falling.
    for waited, taught_next in [(1, False), (3, False), (4, True), (6, True)]:
        got = _schedule(cfg, P_BAD, T_GOOD, [waited, 0], [2, 5], FALLING)
        assert got == [taught_next], waited
    # Runs decide independently.
    last = np.concatenate([_last(T_GOOD, P_BAD), _last(P_BAD, T_GOOD)])
    got = schedule(cfg, last, np.array([[0, 1], [1, 0]]), np.array([[3, 1], [3, 1]]),
                   np.array([FLAT, FLAT]))  # fmt: skip
    assert got.tolist() == [True, False]


def test_config_rejects_impossible_races_and_plan_mismatched_blocks():
    with pytest.raises(ValueError, match="z"):
        RobustConfig(z=-1.0)
    with pytest.raises(ValueError, match="n_first"):
        RobustConfig(n_first=0)
    with pytest.raises(ValueError, match="n_sure"):
        RobustConfig(n_sure=0)
    with pytest.raises(ValueError, match="chance_until"):
        RobustConfig(chance_until=-1)
    with pytest.raises(ValueError, match="one block"):
        Plan(
            "robust",
            SearchConfig(n_samples=2, n_elite=1),
            ps_search=SearchConfig(n_samples=3, n_elite=1),
        )


def _run_block(plan, state, rng, costs, shift):
    """One block (M rollouts) with the given costs; corrections add ``shift`` to taught rows."""
    started = []
    for c in costs:
        t = next_thetas(state)
        started.append(t)
        end = t + np.where(advised(state)[:, None, None], shift, 0.0)
        state = after(plan, state, t, end, np.array([[c]] * t.shape[0]), rng=rng)
    return state, started


def test_taught_block_then_ps_block_then_the_stream_far_ahead_runs():
    search = SearchConfig(n_samples=2, n_elite=1, sigma0=2.0)
    plan = Plan("robust", search, robust=RobustConfig(z=2.0, n_first=1))
    rng = np.random.default_rng(0)
    origin = np.zeros((1, 2))
    state = start(plan, origin, rng)
    assert is_taught(state) and advised(state).tolist() == [True]
    np.testing.assert_array_equal(next_thetas(state)[:, 0], origin)  # Alg. 4 line 2: the mean
    shift = np.array([[[0.5, 0.0]]])
    # Block 1, taught: a corrected rollout hands theta' on (Alg. 4 line 6).
    t = next_thetas(state)
    s1 = after(plan, state, t, t + shift, np.array([[-5.0]]), rng=rng)
    np.testing.assert_array_equal(next_thetas(s1)[0, 0], [0.5, 0.0])
    t = next_thetas(s1)
    s2 = after(plan, s1, t, t + shift, np.array([[-7.0]]), rng=rng)
    # The update is Alg. 4's on (theta', cost): (0.5, 0) at -5 and (1.0, 0) at -7.
    done = np.array([[[0.5, 0.0], [1.0, 0.0]]])
    want = tell(search, Gaussian.isotropic(origin, 2.0), done, np.array([[-5.0, -7.0]]))
    assert s2.dist is not None and s2.race is not None
    np.testing.assert_allclose(s2.dist.mean, want.mean)
    np.testing.assert_allclose(s2.dist.cov, want.cov)
    # Block 2 is P's (T's two rollouts are too few for a trend): no advice, the samples of
    # N(origin, sigma0^2 I), kept by the update whatever a caller did to them.
    assert advised(s2).tolist() == [False]
    np.testing.assert_array_equal(s2.race.ps.mean, origin)
    samples = s2.race.ps_samples
    np.testing.assert_array_equal(next_thetas(s2)[:, 0], samples[:, 0])
    s3 = after(plan, s2, next_thetas(s2), next_thetas(s2) + 9.0, np.array([[-1.0]]), rng=rng)
    np.testing.assert_array_equal(next_thetas(s3)[:, 0], samples[:, 1])  # no theta' handed on
    s4 = after(plan, s3, next_thetas(s3), next_thetas(s3), np.array([[-2.0]]), rng=rng)
    want_p = tell(search, Gaussian.isotropic(origin, 2.0), samples, np.array([[-1.0, -2.0]]))
    assert s4.race is not None and s4.dist is not None
    np.testing.assert_allclose(s4.race.ps.mean, want_p.mean)
    np.testing.assert_allclose(s4.race.ps.cov, want_p.cov)
    np.testing.assert_array_equal(s4.dist.mean, s2.dist.mean)  # T waited, unchanged
    # T's block: mean -6, spread sqrt(2); P's: mean -1.5, spread 0.707. T is ahead by 4.5,
    # beyond z se = 2 sqrt((2 + 0.5) / 2) = 2.24, and P would need ceil(4.5 / 0.707) = 7 blocks
    # to catch up: T runs (although it cannot have improved on its one block), from its mean.
    assert advised(s4).tolist() == [True]
    np.testing.assert_array_equal(next_thetas(s4)[:, 0], s4.dist.mean)
    np.testing.assert_array_equal(mean_policy(s4), s4.dist.mean)
    assert s4.n_updates == 2 and s4.n_rollouts == 4


def test_an_improving_teacher_keeps_the_budget_and_ps_never_runs():
    search = SearchConfig(n_samples=2, n_elite=1, sigma0=2.0)
    plan = Plan("robust", search, robust=RobustConfig(z=2.0, n_first=2))
    rng = np.random.default_rng(3)
    state = start(plan, np.zeros((1, 2)), rng)
    shift = np.array([[[0.5, 0.0]]])
    # Costs -1, -2, -10, -11, -19, ...: after two blocks slope -3.8, se 0.99 (Cxy = -19, Cxx = 5,
    # s^2 = (82 - 72.2) / 2): t = 3.8 > 2, and steeper after more.
    for i in range(5):
        assert advised(state).tolist() == [True], i
        state, _ = _run_block(plan, state, rng, [-1.0 - 9 * i, -2.0 - 9 * i], shift)
    assert state.race is not None and state.race.count.tolist() == [[5, 0]]


def test_a_taught_stream_that_gets_worse_hands_over_to_ps():
    search = SearchConfig(n_samples=2, n_elite=1, sigma0=2.0)
    plan = Plan("robust", search, robust=RobustConfig(z=2.0, n_first=2))
    rng = np.random.default_rng(3)
    state = start(plan, np.zeros((1, 2)), rng)
    shift = np.array([[[0.5, 0.0]]])
    state, _ = _run_block(plan, state, rng, [-9.0, -10.0], shift)  # taught: mean -9.5
    state, _ = _run_block(plan, state, rng, [-1.0, -2.0], shift)  # taught: worse, rising
    for _ in range(3):  # P from now on: T (-1.5) is behind P (-9.5) by 8, 12 of its spreads
        assert advised(state).tolist() == [False]
        state, _ = _run_block(plan, state, rng, [-9.0, -10.0], shift)
    assert state.race is not None and state.race.count.tolist() == [[2, 3]]
    np.testing.assert_array_equal(mean_policy(state), state.race.ps.mean)
