"""Teacher controllers with inspectable structure (so the compiled kernel can run them too)."""

from __future__ import annotations

from dataclasses import dataclass

from coachlab.learners.policy import act
from coachlab.sims.base import FloatArray, Task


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
class ExpertTeacher:
    """A task's own controller (its algebra's ``expert``) as a teacher.

    Attributes:
        task: The task whose expert acts (e.g. the pendulum's swing-up rule, the cart-pole LQR).
    """

    task: Task

    def __call__(self, obs: FloatArray, feats: FloatArray) -> FloatArray:
        """Teacher actions ``(n_rows, n_action)``."""
        return self.task.expert_actions(obs)
