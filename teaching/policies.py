"""Teacher controllers with inspectable structure (so the compiled kernel can run them too)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from coachlab.learners.policy import act
from coachlab.sims.base import FloatArray


@dataclass(frozen=True, eq=False)
class RBFTeacher:
    """Acts with fixed RBF weights: clip(f(s)^T theta).

    Attributes:
        theta: ``(n_features, n_action)`` weights [action units].
        low: Lower action bounds ``(n_action,)``.
        high: Upper action bounds ``(n_action,)``.
    """

    theta: FloatArray
    low: FloatArray
    high: FloatArray

    def __call__(self, obs: FloatArray, feats: FloatArray) -> FloatArray:
        """Teacher actions ``(n_rows, n_action)``."""
        return act(feats, self.theta, self.low, self.high)


@dataclass(frozen=True, eq=False)
class LinearTeacher:
    """Linear state feedback u = clip(-obs @ gain), e.g. an LQR controller.

    Attributes:
        gain: ``(n_obs,)`` gain K for a one-dimensional action.
        low: Lower action bounds ``(1,)``.
        high: Upper action bounds ``(1,)``.
    """

    gain: FloatArray
    low: FloatArray
    high: FloatArray

    def __call__(self, obs: FloatArray, feats: FloatArray) -> FloatArray:
        """Teacher actions ``(n_rows, 1)``."""
        return np.clip(-(obs @ self.gain), self.low[0], self.high[0])[:, None]


@dataclass(frozen=True, eq=False)
class ExpertTeacher:
    """A task's analytic controller ``expert(obs) -> (n_rows, n_action)`` as a teacher.

    Attributes:
        expert: The controller (e.g. :func:`coachlab.sims.pendulum.expert`).
    """

    expert: Callable[[FloatArray], FloatArray]

    def __call__(self, obs: FloatArray, feats: FloatArray) -> FloatArray:
        """Teacher actions ``(n_rows, n_action)``."""
        return np.asarray(self.expert(obs), dtype=np.float64).reshape(obs.shape[0], -1)
