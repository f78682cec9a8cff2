"""Robust-hybrid block ownership replayed from costs, against decisions worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from coachlab.bench import robust_blocks
from coachlab.bench.robust_blocks import block_stats, replay
from coachlab.learners.agent import Plan, after, next_thetas, start
from coachlab.learners.robust import REASONS, RobustConfig
from coachlab.learners.search import SearchConfig

# M = 3. Every block below is a mean m with deviations (-1, 0, +1) in some order (sample
# standard deviation 1) unless said otherwise, so two blocks' mean difference has the Welch
# standard error sqrt((1 + 1) / 3) = 0.816, the margin at z = 1. One sure block, no trial
# block (n_first = 1).
CFG = RobustConfig(z=1.0, n_sure=1, n_first=1)
M = 3
# Run A, a flat teacher. B1 (T) -10: slope +0.5, not improving -> B2 hand_over. B2 (P) -8:
# T 2 ahead, in P's spreads ceil(2 / 1) = 2 -> far ahead: T runs while P has waited < 2:
# B3, B4 ahead (P idle 0, 1). B5 ps_chance (P idle 2). B5 (P) -12: P 2 ahead, T waits
# ceil(2 / 1) = 2: B6 lead (T idle 1), B7 chance (T idle 2; 6 blocks run before it). T's 9
# rollouts (B1, B3, B4): deviations from -10 (0, -1, 1, 0, 1, -1, 0, -1, 1), slope +1/60.
RUN_A = [[-10, -11, -9], [-7, -8, -9], [-10, -9, -11], [-10, -11, -9],
         [-11, -12, -13], [-11, -12, -13], [-10, -11, -9]]  # fmt: skip
CODES_A = ["sure", "hand_over", "ahead", "ahead", "ps_chance", "lead", "chance"]
# Run B, a teacher that falls behind and then improves. B1 (T) (-10, -14, -12): mean -12,
# sd 2, slope -1 with se sqrt(6 / 2) = 1.73 -> not improving -> B2 hand_over. B2 (P) -16:
# 4 ahead (se sqrt(5 / 3) = 1.29), T waits ceil(4 / 2) = 2: B3 lead, B4 chance (3 blocks run).
# B4 (T) -15 vs P -16: 1 behind (> 0.816), wait ceil(1 / 1) = 1: B5 lead (T idle 0), B6
# chance (idle 1; 5 blocks run; T's 6 rollouts -10, -14, -12, -14, -15, -16: slope
# -17.5 / 17.5 = -1, se sqrt(1.5 / 17.5) = 0.29 -> improving). B6 (T) -17 vs P -16: 1 ahead,
# P waits ceil(1 / 1) = 1 < 2 -> level: T's 9 rollouts slope -51 / 60, se 0.13 -> B7 trend.
RUN_B = [[-10, -14, -12], [-15, -16, -17], [-15, -16, -17], [-14, -15, -16],
         [-15, -16, -17], [-16, -17, -18], [-18, -19, -20]]  # fmt: skip
CODES_B = ["sure", "hand_over", "lead", "chance", "lead", "chance", "trend"]


def _costs(*runs: list[list[int]]) -> np.ndarray:
    return np.array([np.concatenate(r) for r in runs], dtype=float)


def _names(codes: np.ndarray) -> list[list[str]]:
    return [[REASONS[c] for c in row] for row in codes]


def test_replay_gives_every_block_its_stream_and_why():
    assert _names(replay(CFG, _costs(RUN_A, RUN_B), M)) == [CODES_A, CODES_B]


def test_a_late_chance_needs_the_trend_test_after_chance_until_blocks():
    late = RobustConfig(z=1.0, n_sure=1, n_first=1, chance_until=4)
    # Run A's chance at B7 (6 blocks run, T not improving) is refused: P runs on. Run B's
    # chance at B4 (3 blocks run) stays, and so does the one at B6: T improving by then.
    got = _names(replay(late, _costs(RUN_A, RUN_B), M))
    assert got == [CODES_A[:6] + ["lead"], CODES_B]
    # B7 comes after 6 blocks: refused from chance_until = 6 down, unconditional from 7 up.
    for until, code in [(6, "lead"), (7, "chance")]:
        got = replay(RobustConfig(z=1.0, n_sure=1, n_first=1, chance_until=until), _costs(RUN_A), M)
        assert _names(got) == [CODES_A[:6] + [code]], until


def test_a_partial_last_block_is_decided_from_the_full_ones():
    costs = _costs(RUN_A)[:, :19]  # B7's first rollout only
    assert _names(replay(CFG, costs, M)) == [CODES_A]


def test_block_stats_count_the_taught_blocks_by_why(monkeypatch):
    costs = _costs(RUN_A, RUN_B)
    stats = block_stats(CFG, costs, M)
    # Taught: A B1 B3 B4 B7, B B1 B4 B6 B7 (4 each). After block 5: A B7 (chance), B B6
    # (chance) and B7 (trend).
    assert stats["n_runs"] == 2 and stats["n_blocks"] == 7 and stats["taught"] == 4.0
    assert stats["late"] == 1.5
    assert stats["late_by"] == {"chance": 1.0, "ahead": 0.0, "trend": 0.5}
    assert stats["first_ps"] == {"2": 2}
    assert (stats["ahead_runs"], stats["ahead_taught"], stats["ahead_ps"]) == (0, None, None)
    # The first 2 blocks' 6 rollouts: A's slope +8 / 17.5; B's -22 / 17.5 = -1.26 with se
    # sqrt(((34 - 1.26 x 22) / 4) / 17.5) = 0.30: improving.
    assert (stats["improving_2"], stats["falling_2"]) == (1, 1)
    assert stats["balanced"] == 0 and "ps_balanced" not in stats
    # Counted after block 3: A's B4 (won far ahead, T's latest block at -10 and P's at -8
    # then) and B7; B's B4, B6 and B7.
    monkeypatch.setattr(robust_blocks, "EARLY_BLOCKS", 3)
    stats = block_stats(CFG, costs, M)
    assert stats["late"] == 2.5
    assert stats["late_by"] == {"chance": 1.5, "ahead": 0.5, "trend": 0.5}
    assert (stats["ahead_runs"], stats["ahead_taught"], stats["ahead_ps"]) == (1, -10.0, -8.0)


def test_block_stats_count_runs_that_balance_at_the_end():
    # Mean of the last 10 rollouts below -1000: the second robust run (-2000 from rollout 11
    # on) and the first PS run.
    costs = _costs(RUN_A, RUN_B)
    costs[1, 10:] = -2000.0
    ps = np.array([[-1500.0] * 21, [-999.0] * 21])
    stats = block_stats(CFG, costs, M, ps)
    assert (stats["balanced"], stats["ps_balanced"]) == (1, 1)


@pytest.mark.parametrize("chance_until", [None, 4])
def test_replay_agrees_with_the_agent_on_its_own_race(chance_until):
    # The agent protocol on made-up costs (a cost per weight vector, so each stream's costs
    # follow its own learning): the replay of the executed costs gives the agent's blocks.
    cfg = RobustConfig(z=1.0, n_sure=2, n_first=3, chance_until=chance_until)
    search = SearchConfig(n_samples=4, n_elite=2, sigma0=1.0)
    plan = Plan("robust", search, robust=cfg)
    rng = np.random.default_rng(3)
    state = start(plan, np.zeros((6, 2)), rng)
    target = np.array([2.0, -1.0])
    shift = np.array([0.3, -0.1]) * np.arange(-1, 5)[:, None]  # runs' teachers, wrong to good
    taught, executed = [], []
    noise = np.random.default_rng(4)
    for _ in range(12):
        taught.append(state.race.taught.copy())
        for _ in range(search.n_samples):
            t = next_thetas(state)[:, :1]
            end = t + np.where(state.race.taught[:, None, None], 0.1 * shift[:, None], 0.0)
            c = np.sum((t[:, 0] - target) ** 2, axis=1) + noise.normal(0, 0.5, 6)
            executed.append(c)
            state = after(plan, state, t, end, c[:, None], rng=rng)
    codes = replay(cfg, np.stack(executed, axis=1), search.n_samples)
    expected = np.stack(taught, axis=1)
    assert np.array_equal(np.isin(codes, [0, 1, 2, 3, 4]), expected)
    assert expected.any() and not expected.all()  # both streams ran somewhere
