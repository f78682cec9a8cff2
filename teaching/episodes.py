"""Batched episode kernel: run many rollouts of one task in lock-step, with optional COACH.

Every row is an independent rollout with its own policy parameters; rows that fail stop early
(their cost is frozen) and the batch shrinks to the rows still running, so a batch costs what its
longest rollout costs. With a :class:`~coachlab.learners.coach.Coach` and a simulated teacher the
rows learn from corrections inside the rollout (COACH and the hybrids).

The teacher's random numbers (whether to advise, whether to err) are drawn up front, one per row
and step, so the numpy steps here and the compiled ones (:mod:`coachlab.teaching.compiled`,
:mod:`coachlab.teaching.fastkernel`) consume the same random stream and give the same bits.
"""

from __future__ import annotations

import contextlib
import os
from typing import Any

import numpy as np
from numpy.typing import NDArray

from coachlab.learners.coach import Coach, CoachConfig
from coachlab.learners.features import RBFGrid
from coachlab.learners.policy import act
from coachlab.learners.teacher import advice
from coachlab.sims.base import FloatArray, Task
from coachlab.teaching.compiled import (
    GAIN,
    GIVEN_ACTION,
    GIVEN_H,
    GIVEN_SHIFT,
    HIST,
    KIND,
    NEWEST,
    PSI,
    ROLLOUT,
    SIGN,
    THETA,
    USE_GIVEN,
    KernelNotCached,
    advance_compiled,
    advance_plain,
    driver_for,
    is_warm,
    kernel_args,
    no_shifts,
    plain_for,
    refusing_to_compile,
    rollout_args,
    zeros,
)
from coachlab.teaching.policies import ExpertTeacher, RBFTeacher
from coachlab.teaching.rollout import (
    EpisodeBatch,
    Inputs,
    Rollout,
    TeacherDraws,
    TeacherPolicy,
    TeacherRun,
    finish,
)

#: "auto" uses the compiled kernel where it applies and numba is installed; "numpy" never does.
BACKEND_ENV = "COACHLAB_KERNEL"

__all__ = [
    "BACKEND_ENV", "EpisodeBatch", "Inputs", "KernelNotCached", "Rollout", "RowStepper",
    "TeacherDraws", "TeacherPolicy", "TeacherRun", "advance", "finish", "is_warm", "run_batch",
    "warm_kernel",
]  # fmt: skip


def run_batch(
    task: Task,
    grid: RBFGrid,
    theta: FloatArray,
    *,
    rng: np.random.Generator,
    coach: Coach | None = None,
    teacher: TeacherRun | None = None,
    inputs: Inputs | None = None,
    max_steps: int | None = None,
    backend: str | None = None,
    starts: FloatArray | None = None,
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
        inputs: Scripted corrections / actions instead of a simulated teacher.
        max_steps: Horizon override (defaults to the task's).
        backend: "auto" (compiled kernel where available), "numpy" or "numba"; None reads the
            ``COACHLAB_KERNEL`` environment variable (default "auto").
        starts: ``(n_rows, n_state)`` start states; None draws them from the task's start
            distribution with ``rng`` (as :meth:`Rollout.start`).

    Returns:
        Costs, lengths, failure flags and feedback counts per row.

    Raises:
        ValueError: For a teacher without a coach, or an unknown or unavailable backend.
    """
    if (teacher is not None or (inputs is not None and inputs.h is not None)) and coach is None:
        raise ValueError("a teacher needs a Coach to correct")
    spec = task.spec
    horizon = spec.max_steps if max_steps is None else max_steps
    weights = coach.theta if coach is not None else theta
    n_rows = weights.shape[0]
    rollout = Rollout.start(task, n_rows, rng) if starts is None else Rollout.at(task, starts)
    draws = TeacherDraws.draw(rng, horizon, n_rows, spec.n_action) if teacher is not None else None
    if coach is not None:
        coach.reset_history()
    advance(
        task, grid, weights, rollout, horizon,
        coach=coach, teacher=teacher, draws=draws, inputs=inputs, backend=backend,
    )  # fmt: skip
    return finish(
        task,
        rollout.totals,
        rollout.states,
        rollout.n_steps,
        rollout.failed,
        rollout.n_feedback,
        horizon,
    )


def advance(
    task: Task,
    grid: RBFGrid,
    weights: FloatArray,
    rollout: Rollout,
    n_steps: int,
    *,
    coach: Coach | None = None,
    teacher: TeacherRun | None = None,
    draws: TeacherDraws | None = None,
    inputs: Inputs | None = None,
    backend: str | None = None,
) -> None:
    """Take up to ``n_steps`` rollout steps on the rows that have not failed (in place).

    One step: features -> policy (or the given action) -> the teacher's or the given
    corrections -> credit -> COACH -> step cost -> dynamics -> failure test. The live session
    calls this with one row and one step per tick; :func:`run_batch` with a whole batch.

    Raises:
        ValueError: For an unknown backend, or "numba" where the compiled kernel cannot run.
    """
    choice = backend or os.environ.get(BACKEND_ENV, "auto")
    if choice not in ("auto", "numpy", "numba"):
        raise ValueError(f"backend must be auto, numpy or numba, got {choice!r}")
    if choice != "numpy":
        kind = _teacher_kind(task, teacher)
        if kind == 0 and coach is None and inputs is None:
            plain = plain_for(task)  # rows that only act: four at a time, the same bits
            if plain is not None:
                advance_plain(plain, task, grid, weights, rollout, n_steps)
                return
        compiled = driver_for(task) if kind >= 0 else None
        if compiled is not None:
            args = kernel_args(
                task, grid, weights, rollout, n_steps, coach, teacher, draws, inputs, kind
            )
            advance_compiled(compiled, args, coach)
            return
        if choice == "numba":
            why = "the teacher is an arbitrary Python callable" if kind < 0 else "numba is missing"
            raise ValueError(f"the compiled kernel does not apply here: {why}")
    _advance_numpy(task, grid, weights, rollout, n_steps, coach, teacher, draws, inputs)


def warm_kernel(task: Task, *, may_compile: bool = True) -> bool:
    """Compile the task's kernels now (a few seconds, once per process); False without numba.

    Both loops: the one of rows that only act, and the row loop with a COACH learner, which is
    the one a live session's :class:`RowStepper` steps (and :func:`is_warm` asks about; warming
    only the acting loop left every live session on numpy, at twice the CPU per tick).

    Args:
        task: The task.
        may_compile: False: only load what this process or numba's disk cache holds
            (fractions of a second, not seconds of CPU).

    Raises:
        KernelNotCached: Without ``may_compile``, when a kernel would have to be compiled.
    """
    if driver_for(task) is None:
        return False
    grid = RBFGrid.for_task(task.spec)
    weights = np.zeros((1, grid.n_features, task.spec.n_action))
    rng = np.random.default_rng(0)
    with contextlib.nullcontext() if may_compile else refusing_to_compile():
        run_batch(task, grid, weights, rng=rng, max_steps=1, backend="numba")
        coach = Coach(CoachConfig(), weights, *task.spec.action_bounds)
        run_batch(task, grid, weights, rng=rng, coach=coach, max_steps=1, backend="numba")
    return True


def _teacher_kind(task: Task, teacher: TeacherRun | None) -> int:
    """0 none / given inputs, 1 RBF, 2 the task's expert, -1 not compilable."""
    if teacher is None:
        return 0
    policy = teacher.policy
    if isinstance(policy, RBFTeacher):
        return 1
    if isinstance(policy, ExpertTeacher) and policy.task.algebra.expert is task.algebra.expert:
        return 2
    return -1


def _advance_numpy(
    task: Task,
    grid: RBFGrid,
    weights: FloatArray,
    ro: Rollout,
    horizon: int,
    coach: Coach | None,
    teacher: TeacherRun | None,
    draws: TeacherDraws | None,
    inputs: Inputs | None,
) -> None:
    spec = task.spec
    low, high = spec.action_bounds
    n_rows = weights.shape[0]
    rows = np.flatnonzero(~ro.failed)
    delay = teacher.delay_steps if teacher is not None else 0
    past_teacher = np.zeros((delay + 1, n_rows, spec.n_action))
    past_learner = np.zeros((delay + 1, n_rows, spec.n_action))
    given_h = inputs.h if inputs is not None else None
    given_shift = inputs.shifts if inputs is not None else None
    given_action = inputs.actions if inputs is not None else None

    for t in range(horizon):
        if rows.size == 0:
            break
        s = ro.states[rows]
        obs = task.observe(s)
        feats = grid(obs)
        actions = act(feats, weights[rows], low, high)
        if given_action is not None:
            actions = given_action[t, rows]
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
                ro.n_feedback[rows] += np.any(h != 0, axis=1)
        elif given_h is not None and coach is not None:
            for m in range(given_h.shape[2]):
                h = given_h[t, rows, m]
                coach.correct(h, rows, None if given_shift is None else given_shift[t, rows, m])
                ro.n_feedback[rows] += np.any(h != 0, axis=1)
        ro.totals[rows] += task.step_cost(s, actions)
        ro.n_steps[rows] += 1
        new = task.step(s, actions)
        ro.states[rows] = new
        ro.last_action[rows] = actions
        dead = task.is_failed(new)
        if np.any(dead):
            ro.failed[rows[dead]] = True
            rows = rows[~dead]


class RowStepper:
    """One rollout row advanced one step per call (the live session's ticks).

    The same step as :func:`advance` with one row and one step, with the compiled loop's
    arguments prepared once per rollout (only the step's inputs change), so a tick costs a few
    microseconds. Runs compiled once the task's kernel is compiled in this process (see
    :func:`warm_kernel`), numpy before that or with ``backend="numpy"``; both give the same bits.
    """

    def __init__(self, task: Task, grid: RBFGrid, coach: Coach, backend: str | None) -> None:
        self.task, self.grid, self.coach, self.backend = task, grid, coach, backend
        self._args: list[Any] | None = None
        self._rollout: Rollout | None = None
        self._compiled: Any = None
        self._entry: Any = None
        n_a = task.spec.n_action
        self._no_h, self._no_action = zeros(1, 1, 1, n_a), zeros(1, 1, n_a)
        self._no_shift = no_shifts(1, 1, 1)

    def _fast(self) -> Any:
        """The compiled loop to call, or None for numpy (once compiled, it stays compiled)."""
        if self._compiled is not None or self.backend == "numpy":
            return self._compiled
        if self.backend is None and not is_warm(self.task):
            return None
        self._compiled = driver_for(self.task)
        if self._compiled is None and self.backend == "numba":
            raise ValueError("the compiled kernel does not apply here: numba is missing")
        return self._compiled

    def _prepare(self, compiled: Any, rollout: Rollout) -> list[Any]:
        """The loop's arguments for ``rollout``: built once, then only the rollout's swapped in."""
        args, coach = self._args, self.coach
        # A new history ring (Coach.set_credit) brings new credit weights: rebuild then too.
        if args is not None and self._rollout is rollout and args[HIST] is coach.history:
            return args
        if (
            args is None
            or args[THETA] is not coach.theta
            or args[PSI] is not coach.psi
            or args[HIST] is not coach.history
            or args[GAIN] is not coach.gain
            or args[SIGN] is not coach.sign
        ):
            args = kernel_args(
                self.task, self.grid, coach.theta, rollout, 1, coach, None, None, None, 0
            )
            # Call the compiled entry point of these argument types directly: the dispatcher's
            # type check per call costs more than the step. The types never change here (a new
            # rollout brings arrays of the same dtypes and shapes), so they are looked up once.
            sig = tuple(compiled.typeof_pyval(a) for a in args)
            found = compiled.overloads.get(sig)
            self._entry = found.entry_point if found is not None else compiled
        else:
            args[ROLLOUT:] = rollout_args(rollout)
        self._args, self._rollout = args, rollout
        return args

    def step(
        self,
        rollout: Rollout,
        h: FloatArray | None,
        action: FloatArray | None,
        shifts: NDArray[np.int64] | None = None,
    ) -> None:
        """Advance ``rollout`` (one row) by one step.

        Args:
            rollout: The row's rollout (a new one starts a new episode).
            h: Corrections ``(n_corr, n_action)`` applied in this step, or None.
            action: Tele-op action ``(n_action,)`` replacing the policy's, or None.
            shifts: ``(n_corr,)`` steps back from this one that each correction's credit
                window starts at (:class:`Inputs`), or None for 0.
        """
        n_a = self.task.spec.n_action
        hs = None if h is None else np.ascontiguousarray(h, dtype=np.float64).reshape(1, 1, -1, n_a)
        ss = None
        if hs is not None and shifts is not None:
            ss = np.ascontiguousarray(shifts, dtype=np.int64).reshape(1, 1, -1)
        acts = None
        if action is not None:
            acts = np.ascontiguousarray(action, dtype=np.float64).reshape(1, 1, n_a)
        compiled = self._fast()
        if compiled is None:
            _advance_numpy(
                self.task, self.grid, self.coach.theta, rollout, 1, self.coach, None, None,
                Inputs(hs, acts, ss),
            )  # fmt: skip
            return
        args = self._prepare(compiled, rollout)
        coach = self.coach
        args[NEWEST][0] = coach.newest
        if hs is None:
            args[KIND], args[GIVEN_H], args[GIVEN_SHIFT] = 0, self._no_h, self._no_shift
        else:
            if ss is None:
                ss = no_shifts(1, 1, hs.shape[2])
            args[KIND], args[GIVEN_H], args[GIVEN_SHIFT] = 3, hs, ss
            before = int(rollout.n_feedback[0])
        if acts is None:
            args[USE_GIVEN], args[GIVEN_ACTION] = False, self._no_action
        else:
            args[USE_GIVEN], args[GIVEN_ACTION] = True, acts
        self._entry(*args)
        coach.newest = int(args[NEWEST][0])
        if hs is not None:
            coach.n_corrections[0] += int(rollout.n_feedback[0]) - before
