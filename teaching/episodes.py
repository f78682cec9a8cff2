"""Batched episode kernel: run many rollouts of one task in lock-step, with optional COACH.

Every row is an independent rollout with its own policy parameters; rows that fail stop early
(their cost is frozen) and the batch shrinks to the rows still running, so a batch costs what its
longest rollout costs. With a :class:`~coachlab.learners.coach.Coach` and a simulated teacher the
rows learn from corrections inside the rollout (COACH and the hybrids).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from coachlab.learners.coach import Coach
from coachlab.learners.features import RBFGrid
from coachlab.learners.policy import act
from coachlab.learners.teacher import advice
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


def run_batch(
    task: Task,
    grid: RBFGrid,
    theta: FloatArray,
    *,
    rng: np.random.Generator,
    coach: Coach | None = None,
    teacher: TeacherRun | None = None,
    max_steps: int | None = None,
) -> EpisodeBatch:
    """Run one rollout per row.

    Args:
        task: The task.
        grid: Feature map of the policy.
        theta: ``(n_rows, n_features, n_action)`` policy weights. Ignored when ``coach`` is given
            (the rollout then uses and updates ``coach.theta`` in place).
        rng: Random source for start noise and the teacher.
        coach: COACH learners, one row per rollout, updated by the teacher's corrections.
        teacher: Simulated teacher (needs ``coach``).
        max_steps: Horizon override (defaults to the task's).

    Returns:
        Costs, lengths, failure flags and feedback counts per row.
    """
    if teacher is not None and coach is None:
        raise ValueError("a teacher needs a Coach to correct")
    spec = task.spec
    low, high = spec.action_bounds
    horizon = spec.max_steps if max_steps is None else max_steps
    weights = coach.theta if coach is not None else theta
    n_rows = weights.shape[0]
    states = task.reset(n_rows, rng=rng)
    totals = np.zeros(n_rows)
    n_steps = np.zeros(n_rows, dtype=np.int64)
    failed = np.zeros(n_rows, dtype=bool)
    n_feedback = np.zeros(n_rows, dtype=np.int64)
    rows = np.arange(n_rows)
    if coach is not None:
        coach.reset_history()
    delay = teacher.delay_steps if teacher is not None else 0
    past_teacher = np.zeros((delay + 1, n_rows, spec.n_action))
    past_learner = np.zeros((delay + 1, n_rows, spec.n_action))

    for t in range(horizon):
        s = states[rows]
        obs = task.observe(s)
        feats = grid(obs)
        actions = act(feats, weights[rows], low, high)
        if coach is not None:
            coach.observe(feats, rows)
        if teacher is not None:
            slot = t % (delay + 1)
            past_teacher[slot, rows] = teacher.policy(obs, feats)
            past_learner[slot, rows] = actions
            if t >= delay:
                seen = (t - delay) % (delay + 1)
                h = advice(
                    past_teacher[seen, rows],
                    past_learner[seen, rows],
                    teacher.epsilon[rows],
                    teacher.eta[rows],
                    rng=rng,
                )
                assert coach is not None
                coach.correct(h, rows)
                n_feedback[rows] += np.any(h != 0, axis=1)
        totals[rows] += task.step_cost(s, actions)
        n_steps[rows] += 1
        new = task.step(s, actions)
        states[rows] = new
        dead = task.is_failed(new)
        if np.any(dead):
            failed[rows[dead]] = True
            rows = rows[~dead]
            if rows.size == 0:
                break

    extra = task.fail_cost(states, n_steps) * failed
    if spec.aggregate == "mean":
        # A failed rollout is averaged over the full horizon: fail_cost fills the missing steps.
        costs = (totals + extra) / np.where(failed, horizon, np.maximum(n_steps, 1))
    else:
        costs = totals + extra
    return EpisodeBatch(costs, n_steps, failed, n_feedback)
