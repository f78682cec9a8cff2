"""Counterbalancing: Williams designs are Latin per block and balanced for carry-over."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from coachlab.teaching.latin import (
    balanced_latin_square,
    block_size,
    condition_order,
    participant_seed,
    williams_first_row,
)


@given(st.integers(min_value=1, max_value=12))
def test_each_condition_once_per_position_in_every_block(n):
    table = balanced_latin_square(n)
    assert len(table) == (2 * n if n % 2 and n > 1 else n)
    for row in table:
        assert sorted(row) == list(range(n))
    for start in range(0, len(table), n):
        block = table[start : start + n]
        for position in range(n):
            assert sorted(row[position] for row in block) == list(range(n))


@given(st.integers(min_value=2, max_value=12))
def test_first_order_carry_over_is_balanced(n):
    table = balanced_latin_square(n)
    pairs = Counter((row[i], row[i + 1]) for row in table for i in range(n - 1))
    expected = {(a, b) for a in range(n) for b in range(n) if a != b}
    assert set(pairs) == expected
    counts = set(pairs.values())
    assert counts == ({1} if n % 2 == 0 else {2})


def test_known_williams_rows():
    assert williams_first_row(4) == [0, 1, 3, 2]
    assert balanced_latin_square(4) == [[0, 1, 3, 2], [1, 2, 0, 3], [2, 3, 1, 0], [3, 0, 2, 1]]
    assert balanced_latin_square(3)[:3] == [[0, 1, 2], [1, 2, 0], [2, 0, 1]]
    assert balanced_latin_square(3)[3] == [2, 1, 0]


@given(st.integers(min_value=1, max_value=8), st.integers(min_value=0, max_value=100))
def test_participants_cycle_through_the_table(n, k):
    order = condition_order(k, n, "balanced")
    assert order == condition_order(k + block_size(n), n, "balanced")
    assert sorted(order) == list(range(n))


@given(st.integers(min_value=1, max_value=8), st.integers(min_value=0, max_value=2**31 - 1))
def test_random_orders_are_permutations_and_reproducible(n, seed):
    a = condition_order(0, n, "random", rng=np.random.default_rng(seed))
    b = condition_order(0, n, "random", rng=np.random.default_rng(seed))
    assert a == b and sorted(a) == list(range(n))


def test_fixed_and_bad_input():
    assert condition_order(5, 3, "fixed") == [0, 1, 2]
    with pytest.raises(ValueError, match="rng"):
        condition_order(0, 3, "random")
    with pytest.raises(ValueError, match="counterbalance"):
        condition_order(0, 3, "shuffle")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at least one"):
        balanced_latin_square(0)
    with pytest.raises(ValueError, match=">= 0"):
        condition_order(-1, 3, "balanced")


def test_participant_seeds_are_stable_and_distinct():
    seeds = {participant_seed(7, k, c) for k in range(20) for c in range(3)}
    assert len(seeds) == 60
    assert participant_seed(7, 3, 1) == participant_seed(7, 3, 1)
    assert all(0 <= s < 2**31 for s in seeds)
