"""Cost-to-weight functions for episode-based policy search (paper Sect. 2.1, Table 1).

Both work on a leading run axis: ``costs`` is ``(n_runs, n_samples)`` (lower is better) and the
result is ``(n_runs, n_samples)`` non-negative weights summing to 1 along the last axis.
"""

from __future__ import annotations

import numpy as np

from coachlab.sims.base import FloatArray


def cem_weights(costs: FloatArray, n_elite: int) -> FloatArray:
    """CEM (paper eq. 2-3): weight 1/M_e on the M_e lowest costs, 0 elsewhere.

    Ties are broken by sample order (stable sort), so exactly ``n_elite`` samples are kept.

    Raises:
        ValueError: Unless ``1 <= n_elite <= n_samples``.
    """
    costs = np.atleast_2d(np.asarray(costs, dtype=np.float64))
    n_samples = costs.shape[-1]
    if not 1 <= n_elite <= n_samples:
        raise ValueError(f"n_elite must be in [1, {n_samples}], got {n_elite}")
    order = np.argsort(costs, axis=-1, kind="stable")[:, :n_elite]
    weights = np.zeros_like(costs)
    np.put_along_axis(weights, order, 1.0 / n_elite, axis=-1)
    return weights


def pibb_weights(costs: FloatArray, eliteness: float = 10.0) -> FloatArray:
    """PI^BB (paper eq. 4; Stulp & Sigaud 2012b): exp(-h (c - min) / (max - min)), normalised.

    When all costs of a row are equal the weights are uniform.

    Raises:
        ValueError: Unless ``eliteness > 0``.
    """
    if eliteness <= 0:
        raise ValueError(f"eliteness h must be > 0, got {eliteness}")
    costs = np.atleast_2d(np.asarray(costs, dtype=np.float64))
    lo = costs.min(axis=-1, keepdims=True)
    span = costs.max(axis=-1, keepdims=True) - lo
    normalised = np.where(span > 0, (costs - lo) / np.where(span > 0, span, 1.0), 0.0)
    w = np.exp(-eliteness * normalised)
    return w / w.sum(axis=-1, keepdims=True)
