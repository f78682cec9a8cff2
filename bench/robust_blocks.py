"""Who ran the robust hybrid's blocks, and why: its decisions replayed from stored costs.

A robust run's next block depends on the executed costs of its blocks so far and nothing else
(learners/robust.py), so the decisions of a stored run are replayed exactly by
:func:`coachlab.learners.robust.decide` and :func:`coachlab.learners.robust.record`, the
functions the agent itself runs, from the run's ``(n_rollouts,)`` costs in curves.csv.
:func:`block_stats` counts what the module docstring of learners/robust.py used to quote
from throwaway scripts; ``python -m coachlab.bench.teaching_doc --seed-run`` stores it per
master seed and rule (``robust_blocks`` in docs/results/teaching.json) and renders it in
docs/reproduction.md.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from coachlab.learners.robust import (
    AHEAD,
    CHANCE,
    PS,
    REASONS,
    TAUGHT,
    TAUGHT_REASONS,
    TREND,
    IntArray,
    RobustConfig,
    decide,
    fresh,
    improving,
    record,
    with_block,
)
from coachlab.sims.base import FloatArray

#: Blocks (1-based) up to which a taught block counts as early: the ``n_first`` = 3 blocks
#: before the PS stream's first, and 2 more for its first iterations (where PI^BB-CMA takes
#: off on cart-pole). The taught blocks after it are split by why they were taught.
EARLY_BLOCKS = 5
#: A run "balances" if the mean executed cost of its last :data:`END_ROLLOUTS` rollouts is
#: below this (cart-pole's cost sum_t (|x_t| - 1), sims/cartpole.py: at least 1000 steps, a
#: fifth of the 5000-step episode).
GOOD_END = -1000.0
END_ROLLOUTS = 10


def _replayed(
    config: RobustConfig, costs: FloatArray, n_samples: int
) -> Iterator[tuple[IntArray, FloatArray]]:
    """Per block, the runs' codes of :func:`decide` and ``last`` ``(n_runs, 2, M)`` before it.

    Stops after the last block (a partial one included: its decision needs only the full
    blocks before it).
    """
    n_runs, n_rollouts = costs.shape
    last, idle, count, trend = fresh(n_runs, n_samples)
    for b in range(-(-n_rollouts // n_samples)):
        codes = decide(config, last, idle, count, trend)
        yield codes, last
        block = costs[:, b * n_samples : (b + 1) * n_samples]
        if block.shape[1] == n_samples:
            taught = np.isin(codes, TAUGHT_REASONS)
            last, idle, count, trend = record(last, idle, count, trend, taught, block)


def replay(config: RobustConfig, costs: FloatArray, n_samples: int) -> IntArray:
    """The code of :func:`coachlab.learners.robust.decide` behind every block of every run.

    Args:
        config: The race's parameters the runs used.
        costs: ``(n_runs, n_rollouts)`` executed costs, rollouts in order (curves.csv's
            ``cost``).
        n_samples: Rollouts per block (M).

    Returns:
        ``(n_runs, ceil(n_rollouts / M))`` codes (:data:`coachlab.learners.robust.REASONS`).
    """
    costs = np.asarray(costs, dtype=np.float64)
    out: IntArray = np.stack([c for c, _ in _replayed(config, costs, n_samples)], axis=1)
    return out


def _latest_means(
    config: RobustConfig, costs: FloatArray, n_samples: int, code: int
) -> tuple[list[float], list[float]]:
    """Each stream's latest block mean at every decision ``code`` after the early blocks."""
    taught_means: list[float] = []
    ps_means: list[float] = []
    for b, (codes, last) in enumerate(_replayed(config, costs, n_samples)):
        hit = codes == code
        if b >= EARLY_BLOCKS and np.any(hit):
            mean = last.mean(axis=2)
            taught_means += mean[hit, TAUGHT].tolist()
            ps_means += mean[hit, PS].tolist()
    return taught_means, ps_means


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def block_stats(
    config: RobustConfig, costs: FloatArray, n_samples: int, ps: FloatArray | None = None
) -> dict[str, Any]:
    """The block ownership of one robust curve (one rule, master seed and eta).

    Args:
        config: The race's parameters the runs used.
        costs: ``(n_runs, n_rollouts)`` the robust runs' executed costs.
        n_samples: Rollouts per block (M).
        ps: ``(n_ps_runs, n_rollouts)`` PI^BB-CMA's costs of the same master seed, for the
            count of runs that balance (None: not counted).

    Returns:
        ``n_runs``, ``n_blocks``; ``taught``: taught blocks per run (mean); ``late``: those
        after block :data:`EARLY_BLOCKS` per run (mean), and ``late_by``: that mean split by
        why (``chance``, ``ahead``, ``trend``); ``first_ps``: runs by the block (1-based) of
        the PS stream's first (``"never"`` if none); ``ahead_runs``: runs with a late block
        won by being far ahead (``ahead``), ``ahead_balanced`` how many of them balance at
        the end; ``ahead_taught`` / ``ahead_ps``: the median of the taught / PS stream's
        latest block mean at those decisions; ``improving_2``: runs whose first 2 blocks
        (always taught if ``n_sure`` >= 2) pass the trend test, ``falling_2`` whose slope is
        merely negative; ``balanced``: runs that balance at the end (:data:`GOOD_END`), and
        ``ps_balanced`` PI^BB-CMA's.
    """
    costs = np.asarray(costs, dtype=np.float64)
    n_runs = costs.shape[0]
    codes = replay(config, costs, n_samples)
    taught = np.isin(codes, TAUGHT_REASONS)
    late = codes[:, EARLY_BLOCKS:]
    ps_ran = ~taught
    first = np.where(ps_ran.any(axis=1), np.argmax(ps_ran, axis=1) + 1, 0)
    first_ps = {str(b if b else "never"): int(np.sum(first == b)) for b in sorted(set(first))}
    ahead_late = np.any(late == AHEAD, axis=1)
    t_means, p_means = _latest_means(config, costs, n_samples, AHEAD)
    two = np.zeros((n_runs, 6))
    for b in range(2):
        two = with_block(two, costs[:, b * n_samples : (b + 1) * n_samples])
    end = costs[:, -END_ROLLOUTS:].mean(axis=1) < GOOD_END
    out: dict[str, Any] = {
        "n_runs": int(n_runs),
        "n_blocks": int(codes.shape[1]),
        "taught": float(taught.sum(axis=1).mean()),
        "late": float(np.isin(late, TAUGHT_REASONS).sum(axis=1).mean()),
        "late_by": {
            REASONS[c]: float((late == c).sum(axis=1).mean()) for c in (CHANCE, AHEAD, TREND)
        },
        "first_ps": first_ps,
        "ahead_runs": int(ahead_late.sum()),
        "ahead_balanced": int((ahead_late & end).sum()),
        "ahead_taught": _median(t_means),
        "ahead_ps": _median(p_means),
        "improving_2": int(improving(config, two).sum()),
        "falling_2": int(improving(config, two, z=0.0).sum()),
        "balanced": int(end.sum()),
    }
    if ps is not None:
        out["ps_balanced"] = int((np.asarray(ps)[:, -END_ROLLOUTS:].mean(axis=1) < GOOD_END).sum())
    return out
