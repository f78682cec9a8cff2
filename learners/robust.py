"""The robust hybrid: Simultaneous COACH+PS for a teacher who earns trust, pure PS otherwise.

Beyond the paper. Why wrong advice hurts Simultaneous COACH+PS (paper Alg. 4; measured on
cart-pole, eta = 0.4, epsilon x 0.95): every corrected theta' is handed on to the next rollout and
the PS update averages those theta', so the search mean *is* COACH's random walk under 40 % flipped
advice (E[h] = 0.2 sign), and the covariance, adapted (eq. 6) to the spread of the chained theta',
is tiny - the samples that would let policy search recover are never drawn. No gate on the cost
fixes that in time: a corrected theta' of a rollout at -60 is no worse than the search's own
early samples (-40 to -90 for 60 rollouts), and after 30 rollouts the search is already behind.

The teacher's reliability shows much sooner in the corrections themselves. Each correction moves
the weights by alpha e f_cred, with alpha = |H| <= 1 and f_cred summing to 1, so by at most e (L1,
summed over action dimensions). Their *coherence*

    kappa = sum_r ||theta'_r - theta_r||_1 / (e sum_r n_r)     (r over the trial rollouts)

is the net distance the corrections moved the weights per unit of their largest possible path.
A self-consistent teacher's corrections add up and COACH's confidence alpha grows; a teacher who
contradicts himself cancels his own corrections and alpha stays small (|E[h]| = |1 - 2 eta|).
Measured over the first 3 rollouts (20 runs each, seed 1, the paper's epsilon0 = 0.6): cart-pole
kappa in [0.082, 0.145] at eta = 0, [0.032, 0.111] at 0.2, [0.006, 0.039] at 0.4; pendulum
[0.162, 0.197], [0.039, 0.119], [0.004, 0.036].

So the robust hybrid runs Alg. 4 for ``n_trial`` rollouts per run, then decides once per run
(:func:`trusts`): a run whose teacher gave at least ``min_corrections`` corrections with
coherence >= ``min_coherence`` carries on as Simultaneous; any other run drops the teacher and
every theta' and runs pure PI^BB-CMA (the same search config, sigma0 exploration) from the start
weights: its trial rollouts never enter an update, so from there on it *is* policy search,
delayed by ``n_trial`` rollouts. Trust must be earned: without enough corrections a run is not
trusted. The decision is taken once: a teacher who turns unreliable later is not caught (near
convergence a good teacher's advice loses coherence too, as the learner's action approaches the
teacher's and the sign of their difference flips). The rule lives in
:func:`coachlab.learners.agent.after`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from coachlab.sims.base import FloatArray

BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class RobustConfig:
    """Robust-hybrid parameters: the trial that decides whether a run trusts its teacher."""

    n_trial: int = 3
    """Rollouts of Alg. 4 per run before the decision (<= the search's M; the measured coherence
    separates eta = 0 from 0.4 on cart-pole and the pendulum after 3)."""
    min_coherence: float = 0.045
    """Smallest trial coherence kappa that earns trust (between the measured cart-pole maxima at
    eta = 0.4, 0.039, and minima at eta = 0, 0.082; module docstring)."""
    min_corrections: int = 20
    """Fewest corrections in the trial that can earn trust (at epsilon0 = 0.6 a cart-pole trial
    gets about 100)."""
    error: float = 1.0
    """COACH's correction magnitude e summed over action dimensions [action units] (the runner
    sets it from :meth:`coachlab.learners.coach.CoachConfig.errors`)."""

    def __post_init__(self) -> None:
        if self.n_trial < 1:
            raise ValueError(f"n_trial must be >= 1, got {self.n_trial}")
        if not 0 <= self.min_coherence <= 1:
            raise ValueError(f"min_coherence must be in [0, 1], got {self.min_coherence}")
        if self.min_corrections < 1:
            raise ValueError(f"min_corrections must be >= 1, got {self.min_corrections}")
        if self.error <= 0:
            raise ValueError(f"error must be > 0, got {self.error}")


def displacement(theta_start: FloatArray, theta_end: FloatArray, error: float) -> FloatArray:
    """How far each rollout's corrections moved the weights, in corrections of full size.

    Args:
        theta_start: ``(n_runs, k, n_params)`` weights the rollouts started with.
        theta_end: ``(n_runs, k, n_params)`` weights they ended with (COACH's theta').
        error: e summed over action dimensions [action units].

    Returns:
        ``(n_runs,)`` sum over the k rollouts of ||theta' - theta||_1 / e.
    """
    moved: FloatArray = np.abs(np.asarray(theta_end) - np.asarray(theta_start)).sum(axis=(1, 2))
    return moved / error


def trusts(config: RobustConfig, moved: FloatArray, n_corrections: FloatArray) -> BoolArray:
    """Which runs trust their teacher after the trial ``(n_runs,)``.

    Args:
        config: The thresholds.
        moved: ``(n_runs,)`` the trial's summed :func:`displacement`.
        n_corrections: ``(n_runs,)`` the trial's corrections (steps with advice).

    Returns:
        True where ``n_corrections >= min_corrections`` and the coherence
        ``moved / n_corrections >= min_coherence``.
    """
    n = np.asarray(n_corrections, dtype=np.float64)
    enough = n >= config.min_corrections
    kappa = np.asarray(moved, dtype=np.float64) / np.maximum(n, 1.0)
    out: BoolArray = enough & (kappa >= config.min_coherence)
    return out
