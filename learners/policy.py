"""Linear-in-features policy P(s) = f(s)^T theta per action dimension, clipped to the bounds."""

from __future__ import annotations

import numpy as np

from coachlab.sims.base import FloatArray


def act(features: FloatArray, theta: FloatArray, low: FloatArray, high: FloatArray) -> FloatArray:
    """Evaluate a batch of linear policies.

    Args:
        features: ``(n_runs, n_features)`` feature vectors.
        theta: ``(n_runs, n_features, n_action)`` per-run weights (action units, since the features
            sum to 1), or ``(n_features, n_action)`` shared by all runs.
        low: Lower action bounds ``(n_action,)``.
        high: Upper action bounds ``(n_action,)``.

    Returns:
        Actions ``(n_runs, n_action)`` clipped to ``[low, high]`` (never scaled).
    """
    w = theta[None] if theta.ndim == 2 else theta
    return np.clip(dot_features(features, w), low, high)


def dot_features(features: FloatArray, weights: FloatArray) -> FloatArray:
    """``sum_f features[n, f] weights[n, f, a]`` summed left to right over f: ``(n, n_action)``.

    One fixed summation order (the compiled kernel's loop), so every path gets the same bits.

    Args:
        features: ``(n, n_features)``.
        weights: ``(n, n_features, n_action)`` (or ``(1, ...)`` shared by all rows).
    """
    out: FloatArray = np.cumsum(features[:, :, None] * weights, axis=1)[:, -1, :]
    return out
