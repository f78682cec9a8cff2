"""The spread over teachers (issue 10): statistics over teachers, and over teachers and runs.

Expected values are worked out by hand from the definitions (fixed threshold -2500, a curve that
never reaches it counts as the budget, speed-up = reference rollouts / agent rollouts).
"""

from __future__ import annotations

import numpy as np
import pytest

from coachlab.teaching.experiments.reproduction import _over_teachers

BUDGET = 20


def _curves(value: float, n_runs: int = 3) -> np.ndarray:
    return np.full((n_runs, BUDGET), value)


def test_over_teachers_by_hand() -> None:
    # Teacher A's runs are at -3000 from the first rollout: the smoothed mean curve is below
    # -2500 at rollout 1. Teacher B's runs stay at -100: never, so the budget (20). The
    # reference stays at -100 too: 20 rollouts, a lower bound.
    good, bad, ref = _curves(-3000.0), _curves(-100.0), _curves(-100.0, 4)
    out = _over_teachers([good, bad], ref, -2500.0, n_boot=200)
    assert out["rollouts_per_teacher"] == [1, BUDGET]
    assert out["n_teachers_reaching"] == 1
    assert out["reference_rollouts"] == BUDGET
    assert out["speedup_is_lower_bound"] is True
    assert out["speedup_per_teacher"] == [20.0, 1.0]
    assert out["speedup_mean"] == pytest.approx(10.5)
    assert out["final_cost_per_teacher"] == [-3000.0, -100.0]
    assert out["final_cost_mean"] == pytest.approx(-1550.0)
    # Pooled over both teachers the mean curve sits at -1550: it never reaches the threshold.
    assert out["rollouts_pooled"] == BUDGET
    assert out["speedup_pooled"] == pytest.approx(1.0)
    # Resampling two teachers gives AA (speed-up 20), AB or BB (1): the interval spans both.
    lo, hi = out["speedup_ci_teachers_runs"]
    assert lo == pytest.approx(1.0) and hi == pytest.approx(20.0)
    lo, hi = out["final_cost_ci_teachers_runs"]
    assert lo == pytest.approx(-3000.0) and hi == pytest.approx(-100.0)


def test_over_teachers_all_reaching() -> None:
    # Every teacher reaches at rollout 1 and the reference never: speed-up = budget / 1.
    out = _over_teachers([_curves(-4000.0), _curves(-3000.0)], _curves(-50.0), -2500.0, 100)
    assert out["speedup_per_teacher"] == [20.0, 20.0]
    assert out["speedup_ci_teachers"] == [20.0, 20.0]
    assert out["rollouts_ci_teachers_runs"] == [1.0, 1.0]
