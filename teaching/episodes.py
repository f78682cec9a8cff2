"""Batched episode kernel: run many rollouts of one task in lock-step, with optional COACH.

Every row is an independent rollout with its own policy parameters; rows that fail stop early
(their cost is frozen) and the batch shrinks to the rows still running, so a batch costs what its
longest rollout costs. With a :class:`~coachlab.learners.coach.Coach` and a simulated teacher the
rows learn from corrections inside the rollout (COACH and the hybrids).

The teacher's random numbers (whether to advise, whether to err) are drawn up front, one per row
and step, so the numpy reference here and the compiled cart-pole kernel in
:mod:`coachlab.teaching.fastkernel` consume the same random stream.
"""

from __future__ import annotations

import os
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

#: "auto" uses the compiled kernel where it applies and numba is installed; "numpy" never does.
BACKEND_ENV = "COACHLAB_KERNEL"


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


def run_batch(
    task: Task,
    grid: RBFGrid,
    theta: FloatArray,
    *,
    rng: np.random.Generator,
    coach: Coach | None = None,
    teacher: TeacherRun | None = None,
    max_steps: int | None = None,
    backend: str | None = None,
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
        backend: "auto" (compiled kernel where available), "numpy" or "numba"; None reads the
            ``COACHLAB_KERNEL`` environment variable (default "auto").

    Returns:
        Costs, lengths, failure flags and feedback counts per row.

    Raises:
        ValueError: For a teacher without a coach, or an unknown or unavailable backend.
    """
    if teacher is not None and coach is None:
        raise ValueError("a teacher needs a Coach to correct")
    spec = task.spec
    horizon = spec.max_steps if max_steps is None else max_steps
    weights = coach.theta if coach is not None else theta
    n_rows = weights.shape[0]
    states = task.reset(n_rows, rng=rng)
    draws = TeacherDraws.draw(rng, horizon, n_rows, spec.n_action) if teacher is not None else None
    choice = backend or os.environ.get(BACKEND_ENV, "auto")
    if choice not in ("auto", "numpy", "numba"):
        raise ValueError(f"backend must be auto, numpy or numba, got {choice!r}")
    if choice != "numpy":
        try:
            from coachlab.teaching import fastkernel
        except ImportError as exc:
            if choice == "numba":
                raise ValueError(f"the numba backend needs numba ({exc})") from exc
        else:
            if fastkernel.applies(task, teacher):
                return fastkernel.run(task, grid, weights, states, coach, teacher, draws, horizon)
            if choice == "numba":
                raise ValueError(f"the compiled kernel does not apply here: {fastkernel.why_not()}")
    return _run_numpy(task, grid, weights, states, coach, teacher, draws, horizon)


def _run_numpy(
    task: Task,
    grid: RBFGrid,
    weights: FloatArray,
    states: FloatArray,
    coach: Coach | None,
    teacher: TeacherRun | None,
    draws: TeacherDraws | None,
    horizon: int,
) -> EpisodeBatch:
    spec = task.spec
    low, high = spec.action_bounds
    n_rows = weights.shape[0]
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
        if teacher is not None and coach is not None and draws is not None:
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
                    draws.give[t, rows],
                    draws.flip[t, rows],
                )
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
    return finish(task, totals, states, n_steps, failed, n_feedback, horizon)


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
