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
    if theta.ndim == 2:
        raw = features @ theta
    else:
        raw = np.einsum("nf,nfa->na", features, theta)
    return np.clip(raw, low, high)
