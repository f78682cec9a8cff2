"""The simulated teacher of the paper (eq. 12-13) and its feedback schedule.

With probability epsilon the teacher compares its own action with the learner's and advises
h = sign(P_teacher(s) - P(s)) per action dimension; the advice is flipped with probability eta
(a mistake). epsilon starts at epsilon0 and decays by 0.95 after each rollout (paper Sect. 4.1).
An optional reaction delay makes the teacher judge the state it saw ``delay_steps`` ago, like a
person, so a matching credit window can be tested.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coachlab.sims.base import FloatArray


@dataclass(frozen=True)
class TeacherConfig:
    """Simulated-teacher parameters (paper eq. 12-13)."""

    epsilon0: float = 0.6
    """Initial probability of giving advice at a step (calibrated default)."""
    epsilon_decay: float = 0.95
    """Factor applied to epsilon after every rollout (paper Sect. 4.1)."""
    eta: float = 0.0
    """Probability that a given advice is wrong (flipped); paper: 0, 0.2, 0.4."""
    delay_steps: int = 0
    """Reaction delay [steps]: the teacher judges the state it saw this many steps ago."""

    def __post_init__(self) -> None:
        for name in ("epsilon0", "eta"):
            value = getattr(self, name)
            if not 0 <= value <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        if not 0 < self.epsilon_decay <= 1:
            raise ValueError(f"epsilon_decay must be in (0, 1], got {self.epsilon_decay}")
        if self.delay_steps < 0:
            raise ValueError(f"delay_steps must be >= 0, got {self.delay_steps}")

    def epsilon(self, i_rollout: int | FloatArray) -> FloatArray:
        """Advice probability at rollout index ``i_rollout`` (0-based)."""
        return np.asarray(self.epsilon0 * self.epsilon_decay ** np.asarray(i_rollout), float)


def advice(
    teacher_actions: FloatArray,
    learner_actions: FloatArray,
    epsilon: FloatArray | float,
    eta: FloatArray | float,
    give_u: FloatArray,
    flip_u: FloatArray,
) -> FloatArray:
    """Corrections of eq. 12-13 for a batch, from pre-drawn uniforms.

    The uniforms are inputs (not an rng) so every kernel that runs the teacher - the numpy
    reference and the compiled one - consumes the same random stream.

    Args:
        teacher_actions: ``(n_runs, n_action)`` what the teacher would do.
        learner_actions: ``(n_runs, n_action)`` what the learner did.
        epsilon: Advice probability, scalar or ``(n_runs,)``.
        eta: Mistake probability, scalar or ``(n_runs,)``.
        give_u: ``(n_runs,)`` uniforms in [0, 1): advise where ``give_u < epsilon``.
        flip_u: ``(n_runs, n_action)`` uniforms: the advice is wrong where ``flip_u < eta``.

    Returns:
        h ``(n_runs, n_action)`` in {-1, 0, +1}; one advice decision per run and step covers all
        action dimensions.
    """
    h = np.sign(teacher_actions - learner_actions)
    n_runs = h.shape[0]
    give = give_u < np.broadcast_to(np.asarray(epsilon, float), (n_runs,))
    flip = flip_u < np.broadcast_to(np.asarray(eta, float), (n_runs,))[:, None]
    return np.where(give[:, None], np.where(flip, -h, h), 0.0)
