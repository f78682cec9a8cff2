"""The robust hybrid: Simultaneous COACH+PS with a policy-search gate on the teacher (beyond paper).

Simultaneous COACH+PS (paper Alg. 4) hands every corrected theta' on to the next rollout and
explores with a tiny covariance floor, so wrong advice (eta = 0.4) drags it below pure policy
search, and once the advice stops nothing explores any more. The robust hybrid keeps the
algorithm and adds two rules driven by the policy-search cost signal:

- **Gate** (:func:`gate`): a corrected theta' is handed on only if its rollout cost is no worse
  than the reference cost, the PI^BB-weighted cost of the previous iteration (eq. 4 weights);
  otherwise the next rollout is a fresh sample of N(theta_k, Sigma_k) (Alg. 4 line 8). Before the
  first update the reference is +inf (every corrected theta' is handed on, as in Alg. 4).
- **Exploration scale** (:func:`next_scale`): the std floor is ``scale * sigma0`` per run. After an
  iteration whose best cost is no worse than the previous iteration's best (within ``tolerance``
  of its magnitude), the scale shrinks by
  ``shrink`` (down to ``low``: the policy is improving, keep it); otherwise it grows by ``grow``
  (up to 1, the pure-PS floor): stagnation reopens exploration, so policy search takes over when
  the advice stops or misleads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from coachlab.learners.weighting import pibb_weights
from coachlab.sims.base import FloatArray

BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class RobustConfig:
    """Robust-hybrid parameters (fractions of the search sigma0)."""

    low: float = 0.01
    """Smallest exploration floor [fraction of sigma0] (Simultaneous' floor, hybrid.py)."""
    start: float = 0.01
    """Exploration floor of the first iteration [fraction of sigma0]."""
    shrink: float = 0.5
    """Factor on the floor after an iteration that did not get worse."""
    grow: float = 4.0
    """Factor on the floor after an iteration whose best cost got worse."""
    tolerance: float = 0.1
    """An iteration's best cost "held" if it is within this fraction of |previous best| above it
    (rollout-to-rollout noise of a good policy must not reopen exploration)."""

    def __post_init__(self) -> None:
        if not 0 < self.low <= 1:
            raise ValueError(f"low must be in (0, 1], got {self.low}")
        if not self.low <= self.start <= 1:
            raise ValueError(f"start must be in [low, 1], got {self.start}")
        if not 0 < self.shrink <= 1:
            raise ValueError(f"shrink must be in (0, 1], got {self.shrink}")
        if self.grow < 1:
            raise ValueError(f"grow must be >= 1, got {self.grow}")
        if self.tolerance < 0:
            raise ValueError(f"tolerance must be >= 0, got {self.tolerance}")


def gate(corrected: BoolArray, cost: FloatArray, reference: FloatArray) -> BoolArray:
    """Which runs hand their corrected theta' on ``(n_runs,)``.

    Args:
        corrected: ``(n_runs,)`` whether the rollout got any correction.
        cost: ``(n_runs,)`` its cost (lower is better).
        reference: ``(n_runs,)`` the previous iteration's PI^BB-weighted cost (+inf before one).
    """
    return np.asarray(corrected, bool) & (np.asarray(cost) <= np.asarray(reference))


def reference_cost(costs: FloatArray, eliteness: float) -> FloatArray:
    """The gate's reference: PI^BB-weighted cost of an iteration ``(n_runs,)``.

    Args:
        costs: ``(n_runs, M)`` the iteration's rollout costs.
        eliteness: PI^BB h (eq. 4).
    """
    weights = pibb_weights(costs, eliteness)
    out: FloatArray = np.sum(weights * costs, axis=1)
    return out


def next_scale(
    config: RobustConfig, scale: FloatArray, best: FloatArray, previous_best: FloatArray
) -> FloatArray:
    """The exploration floor after an iteration ``(n_runs,)`` [fraction of sigma0].

    Args:
        config: Shrink / grow factors and bounds.
        scale: ``(n_runs,)`` the floor the iteration ran with.
        best: ``(n_runs,)`` the iteration's lowest cost.
        previous_best: ``(n_runs,)`` the previous iteration's lowest cost (+inf before one).
    """
    previous = np.asarray(previous_best, dtype=np.float64)
    slack = np.where(np.isfinite(previous), config.tolerance * np.abs(previous), 0.0)
    kept = np.asarray(best) <= previous + slack
    out: FloatArray = np.where(
        kept,
        np.maximum(config.low, scale * config.shrink),
        np.minimum(1.0, scale * config.grow),
    )
    return out
