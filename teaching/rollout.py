"""What a batch of rollouts is made of: teachers, inputs, progress and the episode cost.

Shared by the numpy steps (:mod:`coachlab.teaching.episodes`), the compiled ones
(:mod:`coachlab.teaching.compiled`) and the live session, which runs one row of them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from coachlab.sims.base import FloatArray, Task

#: Maps observations ``(n_rows, n_obs)`` and their features ``(n_rows, n_features)`` to the
#: teacher's actions ``(n_rows, n_action)``.
TeacherPolicy = Callable[[FloatArray, FloatArray], FloatArray]


@dataclass(frozen=True)
class TeacherRun:
    """A simulated teacher attached to a batch of rollouts.

    Attributes:
        policy: The teacher's own controller.
        epsilon: Advice probability per row ``(n_rows,)`` for this rollout.
        eta: Mistake probability per row ``(n_rows,)``.
        delay_steps: Reaction delay [steps]: advice at step t judges the state of step t - delay.
    """

    policy: TeacherPolicy
    epsilon: FloatArray
    eta: FloatArray
    delay_steps: int = 0


@dataclass(frozen=True)
class EpisodeBatch:
    """What a batch of rollouts produced.

    Attributes:
        costs: Episode costs ``(n_rows,)`` (summed or averaged per the task's spec).
        n_steps: Steps each rollout lasted ``(n_rows,)``.
        failed: Whether each rollout ended by failure ``(n_rows,)``.
        n_feedback: Number of steps with a non-zero correction per row ``(n_rows,)``.
    """

    costs: FloatArray
    n_steps: NDArray[np.int64]
    failed: NDArray[np.bool_]
    n_feedback: NDArray[np.int64]


@dataclass(frozen=True)
class TeacherDraws:
    """Pre-drawn uniforms of a simulated teacher for one batch.

    Attributes:
        give: ``(horizon, n_rows)``: advise at a step when ``give < epsilon``.
        flip: ``(horizon, n_rows, n_action)``: the advice is wrong when ``flip < eta``.
    """

    give: FloatArray
    flip: FloatArray

    @classmethod
    def draw(
        cls, rng: np.random.Generator, horizon: int, n_rows: int, n_action: int
    ) -> TeacherDraws:
        """Draw all of a batch's teacher randomness."""
        return cls(rng.random((horizon, n_rows)), rng.random((horizon, n_rows, n_action)))


@dataclass
class Rollout:
    """The progress of a batch of rollouts (mutable; one row per rollout).

    Attributes:
        states: Current states ``(n_rows, n_state)``.
        totals: Step costs summed so far ``(n_rows,)``.
        n_steps: Steps taken ``(n_rows,)``.
        failed: Whether the rollout has ended by failure ``(n_rows,)``.
        n_feedback: Steps with a non-zero correction ``(n_rows,)``.
        last_action: The action of the last step ``(n_rows, n_action)``.
    """

    states: FloatArray
    totals: FloatArray
    n_steps: NDArray[np.int64]
    failed: NDArray[np.bool_]
    n_feedback: NDArray[np.int64]
    last_action: FloatArray

    @classmethod
    def start(cls, task: Task, n_rows: int, rng: np.random.Generator | None) -> Rollout:
        """Fresh rollouts from the task's start distribution."""
        return cls.at(task, task.reset(n_rows, rng=rng))

    @classmethod
    def at(cls, task: Task, starts: FloatArray) -> Rollout:
        """Fresh rollouts from given start states ``(n_rows, n_state)`` (copied)."""
        states = np.ascontiguousarray(starts, dtype=np.float64).copy()
        n_rows = states.shape[0]
        return cls(
            states,
            np.zeros(n_rows),
            np.zeros(n_rows, dtype=np.int64),
            np.zeros(n_rows, dtype=bool),
            np.zeros(n_rows, dtype=np.int64),
            np.zeros((n_rows, task.spec.n_action)),
        )


@dataclass(frozen=True)
class Inputs:
    """What a person gives a rollout instead of a simulated teacher (for ``n_steps`` steps).

    Attributes:
        h: Corrections ``(n_steps, n_rows, n_corr, n_action)``, applied one after another in a
            step (all-zero ones are skipped), after the policy acted; or None.
        actions: Actions ``(n_steps, n_rows, n_action)`` that replace the policy's (tele-op),
            or None.
        shifts: ``(n_steps, n_rows, n_corr)`` int64, per correction the steps before the
            current one its credit window is counted back from (a live session's shown frame,
            :meth:`~coachlab.learners.coach.Coach.correct`); None: all 0. Needs a credit with
            room for them (``CreditAssigner.padded``).
    """

    h: FloatArray | None = None
    actions: FloatArray | None = None
    shifts: NDArray[np.int64] | None = None


def finish(
    task: Task,
    totals: FloatArray,
    states: FloatArray,
    n_steps: NDArray[np.int64],
    failed: NDArray[np.bool_],
    n_feedback: NDArray[np.int64],
    horizon: int,
) -> EpisodeBatch:
    """Turn per-row step-cost totals into episode costs (sum or mean per the task's spec)."""
    extra = task.fail_cost(states, n_steps) * failed
    if task.spec.aggregate == "mean":
        # A failed rollout is averaged over the full horizon: fail_cost fills the missing steps.
        costs = (totals + extra) / np.where(failed, horizon, np.maximum(n_steps, 1))
    else:
        costs = totals + extra
    return EpisodeBatch(costs, n_steps, failed, n_feedback)
