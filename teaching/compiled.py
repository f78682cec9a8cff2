"""Calling the compiled row loop (:mod:`coachlab.teaching.fastkernel`) from the rollout types.

Marshals a batch (:class:`~coachlab.teaching.rollout.Rollout`, the COACH learners, the teacher
and its pre-drawn random numbers, scripted inputs) into the loop's arguments and back. Numba is
imported only when a compiled step is asked for.
"""

from __future__ import annotations

import contextlib
import functools
import sys
from typing import Any

import numpy as np
from numpy.typing import NDArray

from coachlab.learners.coach import Coach
from coachlab.learners.features import RBFGrid
from coachlab.sims.base import FloatArray, Task
from coachlab.teaching.policies import ExpertTeacher, RBFTeacher
from coachlab.teaching.rollout import Inputs, Rollout, TeacherDraws, TeacherRun


class KernelNotCached(RuntimeError):
    """Loading a task's kernel would have compiled it: no copy in this process or on disk."""


def refusing_to_compile() -> contextlib.AbstractContextManager[None]:
    """Within: a kernel is loaded from this process or numba's disk cache, never compiled.

    A kernel that would have to be compiled raises :class:`KernelNotCached` instead (see
    :func:`coachlab.teaching.fastkernel.refusing_to_compile`); without numba nothing is.
    """
    try:
        from coachlab.teaching import fastkernel
    except ImportError:
        return contextlib.nullcontext()
    return fastkernel.refusing_to_compile()


def is_warm(task: Task) -> bool:
    """Whether the compiled kernel of ``task`` is compiled in this process already."""
    if task.algebra is None:  # e.g. gym: tasks (coachlab.sims.gymnasium_task): numpy only
        return False
    # While another thread imports the kernel module (the server warms kernels in a thread while
    # sessions tick), sys.modules holds it half made: it is not warm until its import finished.
    fastkernel = sys.modules.get("coachlab.teaching.fastkernel")
    if fastkernel is None or not getattr(fastkernel, "READY", False):
        return False
    return bool(fastkernel.is_compiled(task.algebra))


def driver_for(task: Task) -> Any:
    """The task's compiled row loop (compiled on first call), or None without numba.

    None too for tasks without an algebra (``gym:`` tasks step Python envs: numpy path only).
    """
    if task.algebra is None:
        return None
    try:
        from coachlab.teaching import fastkernel
    except ImportError:
        return None
    return fastkernel.driver(task.algebra)


def plain_for(task: Task) -> Any:
    """The task's compiled loop of rows that only act (see :func:`fastkernel.plain`), or None."""
    if task.algebra is None:
        return None
    try:
        from coachlab.teaching import fastkernel
    except ImportError:
        return None
    return fastkernel.plain(task.algebra)


def advance_plain(
    compiled: Any, task: Task, grid: RBFGrid, weights: FloatArray, ro: Rollout, horizon: int
) -> None:
    """Run the rows of ``ro`` with fixed ``weights`` for up to ``horizon`` steps (in place)."""
    low, high = task.spec.bounds_arrays
    compiled(
        task.algebra.coeffs, low, high, grid.padded_centres, grid.n_centres_array,
        grid.width_array, grid.period_array, np.ascontiguousarray(weights, dtype=np.float64),
        horizon,
        ro.states, ro.totals, ro.n_steps, ro.failed, ro.last_action,
    )  # fmt: skip


_ZEROS: dict[tuple[int, ...], FloatArray] = {}
_ONES: dict[tuple[int, ...], FloatArray] = {}


def zeros(*shape: int) -> FloatArray:
    """A shared zero array (for placeholder arguments the kernel never writes)."""
    out = _ZEROS.get(shape)
    if out is None:
        out = _ZEROS.setdefault(shape, np.zeros(shape))
    return out


@functools.cache
def no_shifts(*shape: int) -> NDArray[np.int64]:
    """A shared int64 zero array: corrections credited from their own step (never written)."""
    return np.zeros(shape, dtype=np.int64)


def ones(*shape: int) -> FloatArray:
    """A shared array of ones (for placeholder arguments the kernel never writes)."""
    out = _ONES.get(shape)
    if out is None:
        out = _ONES.setdefault(shape, np.ones(shape))
    return out


def advance_compiled(compiled: Any, args: list[Any], coach: Coach | None) -> None:
    """Run the compiled loop ``compiled`` on :func:`kernel_args` ``args`` and update ``coach``."""
    n_feedback = args[N_FEEDBACK]
    before = n_feedback.copy()
    compiled(*args)
    if coach is not None:
        coach.newest = int(args[NEWEST][0])
        coach.n_corrections += n_feedback - before


# Positions of the per-step arguments of the compiled row loop (see fastkernel.rows).
NEWEST, KIND, GIVEN_H, GIVEN_SHIFT, GIVEN_ACTION, USE_GIVEN, HORIZON, N_FEEDBACK = (
    12, 20, 27, 28, 29, 30, 31, 36,
)  # fmt: skip
# Positions of the COACH arrays and of the first of the rollout's arrays (rollout_args).
THETA, PSI, HIST, GAIN, SIGN, ROLLOUT = 8, 10, 11, 17, 18, 32


def rollout_args(ro: Rollout) -> list[Any]:
    """The rollout's arrays, the last arguments of the compiled row loop (from ``ROLLOUT``)."""
    return [ro.states, ro.totals, ro.n_steps, ro.failed, ro.n_feedback, ro.last_action]


def kernel_args(
    task: Task,
    grid: RBFGrid,
    weights: FloatArray,
    ro: Rollout,
    horizon: int,
    coach: Coach | None,
    teacher: TeacherRun | None,
    draws: TeacherDraws | None,
    inputs: Inputs | None,
    kind: int,
) -> list[Any]:
    """The compiled row loop's arguments, in its order."""
    spec = task.spec
    n_rows = weights.shape[0]
    n_a = spec.n_action
    low, high = spec.bounds_arrays
    alg = task.algebra
    tc = alg.coeffs
    t_theta = zeros(1, n_a)
    eps, eta, delay = zeros(n_rows), zeros(n_rows), 0
    give, flip = ones(1, n_rows), ones(1, n_rows, n_a)
    if teacher is not None and draws is not None:
        delay = teacher.delay_steps
        eps = np.asarray(teacher.epsilon, dtype=np.float64)
        eta = np.asarray(teacher.eta, dtype=np.float64)
        give, flip = draws.give, draws.flip
        if isinstance(teacher.policy, RBFTeacher):
            t_theta = np.ascontiguousarray(teacher.policy.theta, dtype=np.float64)
        elif isinstance(teacher.policy, ExpertTeacher):
            tc = teacher.policy.task.algebra.coeffs
    given_h = zeros(1, n_rows, 1, n_a)
    given_shift = no_shifts(1, n_rows, 1)
    given_action = zeros(1, n_rows, n_a)
    use_given = False
    if inputs is not None:
        if inputs.h is not None:
            kind = 3
            given_h = np.ascontiguousarray(inputs.h, dtype=np.float64)
            given_shift = (
                no_shifts(*given_h.shape[:3])
                if inputs.shifts is None
                else np.ascontiguousarray(inputs.shifts, dtype=np.int64)
            )
        if inputs.actions is not None:
            use_given = True
            given_action = np.ascontiguousarray(inputs.actions, dtype=np.float64)
    if coach is not None:
        theta, psi, hist = coach.theta, coach.psi, coach.history
        credit, e, beta = coach.credit_weights, coach.e, coach.config.beta
        normalise = coach.config.normalised_model
        newest = np.full(n_rows, coach.newest, dtype=np.int64)
        gains, signs = coach.gain, coach.sign
        rule = coach.config.step_adaptation
        adapt = (
            zeros(0) if rule is None else np.array([rule.up, rule.down, rule.floor, rule.memory])
        )
    else:
        theta = np.ascontiguousarray(weights, dtype=np.float64)
        psi, hist = zeros(n_rows, 1, 1), zeros(n_rows, 1, 1)
        credit, e, beta, normalise = ones(1), zeros(n_a), 0.0, False
        newest = np.zeros(n_rows, dtype=np.int64)
        gains, signs, adapt = zeros(n_rows, 1, 1), zeros(n_rows, 1, 1), zeros(0)
    return [
        alg.coeffs, tc, low, high, grid.padded_centres, grid.n_centres_array, grid.width_array,
        grid.period_array,
        theta, coach is not None, psi, hist, newest, credit, e, beta, normalise,
        gains, signs, adapt,
        kind, t_theta, eps, eta, delay, give, flip, given_h, given_shift, given_action, use_given,
        horizon, *rollout_args(ro),
    ]  # fmt: skip
