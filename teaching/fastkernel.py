"""Compiled (numba) rollout driver for every task: the numpy kernel's steps, row by row.

This module holds no equation of any task: it compiles each task's :class:`TaskAlgebra`
(dynamics, step cost, failure test, observation, expert - the same functions the numpy path runs
over columns) and calls them from one generic row loop (per-row scratch buffers, the teacher's
pre-drawn random numbers). The learner side of a step - the RBF features (any number of observed
variables), the linear policy, the simulated teacher's eq. 12-13, the credit window and COACH -
is written here once for one row, in the same order of floating-point operations as the batched
numpy code in :mod:`coachlab.learners` (left-to-right sums, the same product tree, the C
library's ``exp``), so both paths give the same bits; ``tests/teaching/test_fastkernel.py``
holds them to that over full-length episodes of every task.

Importing this module needs numba.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import inspect
import math
import os
import sys
import tempfile
import textwrap
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numba.core import event
from numba.extending import overload, register_jitable

from coachlab.learners.coach import adapted
from coachlab.sims import ops
from coachlab.sims.base import FloatArray, TaskAlgebra
from coachlab.teaching.compiled import KernelNotCached

# Teacher kinds of the driver.
NO_TEACHER, RBF_TEACHER, EXPERT_TEACHER, GIVEN = 0, 1, 2, 3


# numba compares the typing function's parameters (annotations included) with the
# implementation's, so these carry none.
@overload(ops.exp)  # type: ignore[misc]
def _exp(x):  # type: ignore[no-untyped-def]
    return lambda x: math.exp(x)


@overload(ops.arctan2)  # type: ignore[misc]
def _arctan2(y, x):  # type: ignore[no-untyped-def]
    return lambda y, x: math.atan2(y, x)


@overload(ops.arccos)  # type: ignore[misc]
def _arccos(x):  # type: ignore[no-untyped-def]
    return lambda x: math.acos(x)


@overload(ops.where)  # type: ignore[misc]
def _where(condition, a, b):  # type: ignore[no-untyped-def]
    return lambda condition, a, b: a if condition else b


@overload(ops.wrap_period)  # type: ignore[misc]
def _wrap_period(x, period):  # type: ignore[no-untyped-def]
    def wrap_period(x, period):  # type: ignore[no-untyped-def]
        # ops.wrap_period's half - np.mod(half - x, period), with np.mod's value found without
        # the C library's fmod (a call per RBF centre per step: a third of a pendulum step)
        # wherever the arithmetic below is exact. numpy's float remainder is fmod(a, p), plus p
        # where it is nonzero and of the other sign. fmod's result is always exact, and for
        # p <= a < 2p so is a - p (Sterbenz: p / 2 <= a <= 2p); for -p < a < 0, fmod(a, p) = a
        # and the sum a + p is numpy's own. a = -0.0 (np.mod: +0.0) gives the same half - 0.
        half = 0.5 * period
        a = half - x
        if 0.0 <= a < period:
            m = a
        elif period <= a < 2.0 * period:
            m = a - period
        elif -period < a < 0.0:
            m = a + period
        else:  # far outside one period (or nan): numpy's remainder itself
            m = np.mod(a, period)
        return half - m

    return wrap_period


register_jitable(ops.clip)
register_jitable(ops.wrap)
_adapted = numba.njit(cache=True)(adapted)

_REGISTERED: set[Callable[..., Any]] = set()
_DRIVERS: dict[tuple[Callable[..., Any], ...], Any] = {}


@numba.njit(cache=True)  # type: ignore[misc]
def _features(
    obs: FloatArray,
    centres: FloatArray,
    n_centres: Any,
    widths: FloatArray,
    periods: FloatArray,
    fac: FloatArray,
    work: FloatArray,
    sizes: Any,
    f: FloatArray,
) -> None:
    """Normalised product-grid RBFs of one row, in the same balanced product tree as RBFGrid.

    Args:
        obs: ``(n_obs,)`` observation.
        centres: ``(n_obs, n_max)`` centres (padded).
        n_centres: ``(n_obs,)`` centres per variable.
        widths: ``(n_obs,)`` widths.
        periods: ``(n_obs,)`` period of each variable (0: not periodic); a periodic variable's
            distance to a centre is wrapped to (-period / 2, period / 2] (``ops.wrap_period``).
        fac: ``(n_obs, n_max)`` scratch: the per-variable normalised Gaussians.
        work: ``(2, n_features)`` scratch for the tree's levels.
        sizes: ``(n_obs,)`` int64 scratch.
        f: ``(n_features,)`` output.
    """
    n_dims = n_centres.shape[0]
    for d in range(n_dims):
        zmin = _scaled_squares(obs[d], centres[d], n_centres[d], widths[d], periods[d], fac[d])
        tot = 0.0
        for i in range(n_centres[d]):
            x = -0.5 * (fac[d, i] - zmin)
            fac[d, i] = math.exp(x) if x != 0.0 else 1.0  # exp(0) = 1 exactly: skip the call
            tot += fac[d, i]
        for i in range(n_centres[d]):
            fac[d, i] /= tot
    if n_dims == 1:
        for q in range(f.shape[0]):
            f[q] = fac[0, q]
        return
    # Each level multiplies neighbours in pairs (an odd last one is carried), as
    # RBFGrid.__call__ does, until one vector is left (the last level is written straight into
    # f). The first level reads the factors from fac; the next ones ping-pong in work.
    out = f if n_dims == 2 else work[0]
    off, k = 0, 0
    while k + 1 < n_dims:
        na, nb = n_centres[k], n_centres[k + 1]
        _outer(fac[k], na, fac[k + 1], nb, out[off:])
        sizes[k // 2] = na * nb
        off += na * nb
        k += 2
    if k < n_dims:  # odd one out
        for i in range(n_centres[k]):
            out[off + i] = fac[k, i]
        sizes[k // 2] = n_centres[k]
    n_parts, src = (n_dims + 1) // 2, 0
    while n_parts > 1:
        dst = 1 - src
        out = f if n_parts == 2 else work[dst]
        a_off, out_off, k = 0, 0, 0
        while k + 1 < n_parts:
            na, nb = sizes[k], sizes[k + 1]
            b_off = a_off + na
            _outer(work[src, a_off:], na, work[src, b_off:], nb, out[out_off:])
            sizes[k // 2] = na * nb
            out_off += na * nb
            a_off = b_off + nb
            k += 2
        if k < n_parts:  # odd one out
            for i in range(sizes[k]):
                out[out_off + i] = work[src, a_off + i]
            sizes[k // 2] = sizes[k]
        n_parts = (n_parts + 1) // 2
        src = dst


@numba.njit(cache=True)  # type: ignore[misc]
def _scaled_squares(
    x: float, centres: FloatArray, n: int, width: float, period: float, out: FloatArray
) -> float:
    """out[i] = ((x - centres[i]) / width)^2 for i < n, wrapped if period > 0; their minimum.

    The period is tested once, outside the loops: the plain loop has no branch in it.
    """
    zmin = np.inf
    if period > 0.0:
        for i in range(n):
            z = ops.wrap_period(x - centres[i], period) / width
            out[i] = z * z
            zmin = min(zmin, out[i])
    else:
        for i in range(n):
            z = (x - centres[i]) / width
            out[i] = z * z
            zmin = min(zmin, out[i])
    return zmin


@numba.njit(cache=True)  # type: ignore[misc]
def _outer(a: FloatArray, na: int, b: FloatArray, nb: int, out: FloatArray) -> None:
    """out[i nb + j] = a[i] b[j] for i < na, j < nb (separate arrays: the loop vectorises)."""
    for i in range(na):
        ai = a[i]
        for j in range(nb):
            out[i * nb + j] = ai * b[j]


@numba.njit(cache=True)  # type: ignore[misc]
def _dot(f: FloatArray, w: FloatArray, j: int) -> float:
    """sum_q f[q] w[q, j], left to right (as learners.policy.dot_features)."""
    acc = f[0] * w[0, j]
    for q in range(1, f.shape[0]):
        acc += f[q] * w[q, j]
    return acc


@numba.njit(cache=True)  # type: ignore[misc]
def _coach(
    h: FloatArray,
    fc: FloatArray,
    theta: FloatArray,
    psi: FloatArray,
    e: FloatArray,
    beta: float,
    normalise: bool,
    gain: FloatArray,
    sign: FloatArray,
    adapt: FloatArray,
) -> None:
    """COACH (paper Alg. 3) on one row's ``theta``/``psi`` ``(F, A)``, as learners.coach.

    ``normalise``: the human model's step along f_cred / |f_cred|^2 (CoachConfig.normalised_model).
    ``adapt``: ``[up, down, floor, memory]`` of CoachConfig.step_adaptation (empty: none), with the
    row's step factors ``gain`` and sign memories ``sign`` ``(F, A)`` (learners.coach.adapted).
    """
    is_adapted = adapt.shape[0] == 4
    top = 0.0
    if is_adapted:
        top = fc[0]
        for q in range(1, fc.shape[0]):
            top = max(top, fc[q])
    norm2 = 1.0
    if normalise:
        norm2 = fc[0] * fc[0]
        for q in range(1, fc.shape[0]):
            norm2 += fc[q] * fc[q]
    for j in range(h.shape[0]):
        mask = 1.0 if h[j] != 0.0 else 0.0
        big_h = min(max(_dot(fc, psi, j), -1.0), 1.0)
        step_psi = beta * ((h[j] - big_h) * mask)
        for q in range(fc.shape[0]):
            if not normalise:
                psi[q, j] = psi[q, j] + step_psi * fc[q]
            elif norm2 > 0.0:
                psi[q, j] = psi[q, j] + step_psi * (fc[q] / norm2)
        alpha = abs(min(max(_dot(fc, psi, j), -1.0), 1.0))
        step = alpha * h[j] * e[j]
        if not is_adapted:
            for q in range(fc.shape[0]):
                theta[q, j] += step * fc[q]
            continue
        for q in range(fc.shape[0]):
            share = fc[q] / top if top > 0.0 else 0.0
            g, sg = _adapted(
                adapt[0], adapt[1], adapt[2], adapt[3], gain[q, j], sign[q, j], share, h[j]
            )
            gain[q, j], sign[q, j] = g, sg
            theta[q, j] += (step * fc[q]) * g


@numba.njit(cache=True)  # type: ignore[misc]
def _credited(
    f: FloatArray, hist: FloatArray, newest: int, credit: FloatArray, fc: FloatArray
) -> None:
    """f_cred = sum_k c_k f_{t-k} over the taps with weight, left to right (as CreditAssigner)."""
    n_taps = credit.shape[0]
    if n_taps == 1:
        fc[:] = f
        return
    first = True
    for k in range(n_taps):
        w = credit[k]
        if w != 0.0:
            row = (newest - k) % n_taps
            for q in range(fc.shape[0]):
                term = w * hist[row, q]
                fc[q] = term if first else fc[q] + term
            first = False


@numba.njit(cache=True)  # type: ignore[misc]
def _correct(
    h: FloatArray,
    f: FloatArray,
    hist: FloatArray,
    newest: int,
    credit: FloatArray,
    fc: FloatArray,
    theta: FloatArray,
    psi: FloatArray,
    e: FloatArray,
    beta: float,
    normalise: bool,
    gain: FloatArray,
    sign: FloatArray,
    adapt: FloatArray,
) -> bool:
    """Apply one correction ``h`` (n_action,) to a row's COACH; False if it is all zero."""
    any_h = False
    for j in range(h.shape[0]):
        any_h = any_h or h[j] != 0.0
    if any_h:
        _credited(f, hist, newest, credit, fc)
        _coach(h, fc, theta, psi, e, beta, normalise, gain, sign, adapt)
    return any_h


@numba.njit(cache=True)  # type: ignore[misc]
def _advice(
    past_t: FloatArray, past_l: FloatArray, flip: FloatArray, eta: float, h: FloatArray
) -> None:
    """Eq. 12-13 for one row: h = sign(teacher - learner), flipped where ``flip < eta``."""
    for j in range(h.shape[0]):
        diff = past_t[j] - past_l[j]
        hj = 1.0 if diff > 0 else (-1.0 if diff < 0 else 0.0)
        h[j] = -hj if flip[j] < eta else hj


def _inner_source(template: Callable[..., Any], name: str) -> str:
    """The source of the function ``name`` defined in ``template``, dedented to module level."""
    lines = inspect.getsource(template).splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"    def {name}("))
    body = lines[start:]
    return textwrap.dedent("\n".join(body[: body.index(f"    return {name}")]))


def _rows_source() -> str:
    """The row loop's source, at module level (the template :func:`driver` compiles per task)."""
    return _inner_source(_template, "rows")


def _physics_template(step: Any, failed: Any) -> Any:
    """The dynamics-only loop (no features, no policy: for the physics-only benchmark)."""

    def physics(c: Any, states: FloatArray, actions: FloatArray, horizon: int) -> int:
        """Step every row ``horizon`` times with ``actions[t % len(actions)]``; return the steps.

        A failed row restarts from its start state (as a Gymnasium loop resets).
        """
        n_rows, n_state = states.shape
        n_a = actions.shape[1]
        a = np.empty(n_a)
        s = np.empty(n_state)
        for r in range(n_rows):
            for i in range(n_state):
                s[i] = states[r, i]
            for t in range(horizon):
                for j in range(n_a):
                    a[j] = actions[t % actions.shape[0], j]
                new = step(c, s, a)
                for i in range(n_state):
                    s[i] = new[i]
                if failed(c, s):
                    for i in range(n_state):
                        s[i] = states[r, i]
            for i in range(n_state):
                states[r, i] = s[i]
        return n_rows * horizon

    return physics


def _plain_template(step: Any, cost: Any, failed: Any, observe: Any) -> Any:  # noqa: C901
    """The loop of rows that only act (no teacher, no learning), four rows at a time.

    A row's policy output is a sum over hundreds of features, each term added to the last: one
    long chain of dependent additions, which keeps the core waiting on each one. Four rows in
    lock-step add their terms in turn, so four chains are in flight at once; every row's sum
    still runs left to right over the same terms, so every row gets the bits it gets alone (and
    in the numpy path). A finished row's lane takes the next row.
    """

    def plain(  # noqa: C901 - one flat compiled loop is the point
        c: Any,
        low: FloatArray,
        high: FloatArray,
        centres: FloatArray,
        n_centres: Any,
        widths: FloatArray,
        periods: FloatArray,
        theta: FloatArray,
        horizon: int,
        states: FloatArray,
        totals: FloatArray,
        n_steps: Any,
        is_failed: Any,
        last_action: FloatArray,
    ) -> None:
        n_rows, n_f, n_a = theta.shape
        n_state = states.shape[1]
        n_obs = n_centres.shape[0]
        lanes = 4
        fac = np.empty((lanes, n_obs, centres.shape[1]))
        work = np.empty((lanes, 2, n_f))
        sizes = np.empty((lanes, n_obs), dtype=np.int64)
        obs = np.empty((lanes, n_obs))
        f = np.zeros((lanes, n_f))
        a = np.zeros((lanes, n_a))
        s = np.zeros((lanes, n_state))
        row = np.full(lanes, -1, dtype=np.int64)  # the row each lane runs; -1: idle
        age = np.zeros(lanes, dtype=np.int64)  # steps the lane's row has taken
        todo = 0
        if horizon <= 0:
            return
        for k in range(lanes):
            if todo < n_rows:
                row[k] = todo
                for i in range(n_state):
                    s[k, i] = states[todo, i]
                todo += 1
        n_busy = min(lanes, n_rows)
        while n_busy > 0:
            for k in range(lanes):
                if row[k] >= 0:
                    o = observe(c, s[k])
                    for i in range(n_obs):
                        obs[k, i] = o[i]
                    _features(
                        obs[k], centres, n_centres, widths, periods, fac[k], work[k], sizes[k], f[k]
                    )
            # An idle lane sums its stale features with row 0's weights; nothing reads it.
            r0, r1 = max(row[0], 0), max(row[1], 0)
            r2, r3 = max(row[2], 0), max(row[3], 0)
            for j in range(n_a):
                acc0 = f[0, 0] * theta[r0, 0, j]
                acc1 = f[1, 0] * theta[r1, 0, j]
                acc2 = f[2, 0] * theta[r2, 0, j]
                acc3 = f[3, 0] * theta[r3, 0, j]
                for q in range(1, n_f):
                    acc0 += f[0, q] * theta[r0, q, j]
                    acc1 += f[1, q] * theta[r1, q, j]
                    acc2 += f[2, q] * theta[r2, q, j]
                    acc3 += f[3, q] * theta[r3, q, j]
                a[0, j] = min(max(acc0, low[j]), high[j])
                a[1, j] = min(max(acc1, low[j]), high[j])
                a[2, j] = min(max(acc2, low[j]), high[j])
                a[3, j] = min(max(acc3, low[j]), high[j])
            for k in range(lanes):
                r = row[k]
                if r < 0:
                    continue
                totals[r] += cost(c, s[k], a[k])
                n_steps[r] += 1
                new = step(c, s[k], a[k])
                for i in range(n_state):
                    s[k, i] = new[i]
                for j in range(n_a):
                    last_action[r, j] = a[k, j]
                age[k] += 1
                done = False
                if failed(c, s[k]):
                    is_failed[r] = True
                    done = True
                elif age[k] == horizon:
                    done = True
                if done:
                    for i in range(n_state):
                        states[r, i] = s[k, i]
                    age[k] = 0
                    if todo < n_rows:
                        row[k] = todo
                        for i in range(n_state):
                            s[k, i] = states[todo, i]
                        todo += 1
                    else:
                        row[k] = -1
                        n_busy -= 1

    return plain


def _template(step: Any, cost: Any, failed: Any, observe: Any, expert: Any) -> Any:  # noqa: C901
    """The row loop, generic in the task's functions ``step, cost, failed, observe, expert``.

    :func:`driver` writes this loop into a small generated module whose globals are one task's
    compiled functions, so numba can cache it on disk like any module-level function.
    """

    def rows(  # noqa: C901 - one flat compiled loop is the point
        c: Any,
        tc: Any,
        low: FloatArray,
        high: FloatArray,
        centres: FloatArray,
        n_centres: Any,
        widths: FloatArray,
        periods: FloatArray,
        theta: FloatArray,
        learn: bool,
        psi: FloatArray,
        hist: FloatArray,
        newest: Any,
        credit: FloatArray,
        e: FloatArray,
        beta: float,
        normalise: bool,
        gains: FloatArray,
        signs: FloatArray,
        adapt: FloatArray,
        kind: int,
        t_theta: FloatArray,
        eps: FloatArray,
        eta: FloatArray,
        delay: int,
        give: FloatArray,
        flip: FloatArray,
        given_h: FloatArray,
        given_shift: Any,
        given_action: FloatArray,
        use_given_action: bool,
        horizon: int,
        states: FloatArray,
        totals: FloatArray,
        n_steps: Any,
        is_failed: Any,
        n_feedback: Any,
        last_action: FloatArray,
    ) -> None:
        n_rows, n_f, n_a = theta.shape
        n_state = states.shape[1]
        n_taps = credit.shape[0]
        n_obs = n_centres.shape[0]
        for r in range(n_rows):
            fac = np.empty((n_obs, centres.shape[1]))
            work = np.empty((2, n_f))
            sizes = np.empty(n_obs, dtype=np.int64)
            obs = np.empty(n_obs)
            f = np.empty(n_f)
            fc = np.empty(n_f)
            a = np.empty(n_a)
            h = np.empty(n_a)
            ut = np.empty(n_a)
            past_t = np.zeros((delay + 1, n_a))
            past_l = np.zeros((delay + 1, n_a))
            s = states[r].copy()
            th = theta[r]
            ps = psi[r]
            hr = hist[r]
            gr = gains[r]
            sr = signs[r]
            for t in range(horizon):
                o = observe(c, s)
                for i in range(n_obs):
                    obs[i] = o[i]
                _features(obs, centres, n_centres, widths, periods, fac, work, sizes, f)
                for j in range(n_a):
                    a[j] = min(max(_dot(f, th, j), low[j]), high[j])
                if use_given_action:
                    for j in range(n_a):
                        a[j] = given_action[t, r, j]
                if learn:
                    newest[r] = (newest[r] + 1) % n_taps
                    hr[newest[r], :] = f
                if kind == GIVEN:
                    for m in range(given_h.shape[2]):
                        h_m = given_h[t, r, m]
                        # The window counted back from the step the person saw (Inputs.shifts).
                        at = newest[r] - given_shift[t, r, m]
                        if _correct(
                            h_m, f, hr, at, credit, fc, th, ps, e, beta, normalise, gr, sr, adapt
                        ):
                            n_feedback[r] += 1
                elif kind != NO_TEACHER:
                    slot = t % (delay + 1)
                    # With no delay the teacher only needs to act when it advises (lazy); with
                    # a delay its action on the state seen `delay` steps ago must be kept.
                    asks = give[t, r] < eps[r]
                    if delay > 0 or asks:
                        if kind == RBF_TEACHER:
                            for j in range(n_a):
                                ut[j] = _dot(f, t_theta, j)
                        else:
                            x = expert(tc, obs)
                            for j in range(n_a):
                                ut[j] = x[j]
                        for j in range(n_a):
                            past_t[slot, j] = min(max(ut[j], low[j]), high[j])
                            past_l[slot, j] = a[j]
                    if t >= delay and asks:
                        seen = (t - delay) % (delay + 1)
                        _advice(past_t[seen], past_l[seen], flip[t, r], eta[r], h)
                        if _correct(
                            h,
                            f,
                            hr,
                            newest[r],
                            credit,
                            fc,
                            th,
                            ps,
                            e,
                            beta,
                            normalise,
                            gr,
                            sr,
                            adapt,
                        ):
                            n_feedback[r] += 1
                totals[r] += cost(c, s, a)
                n_steps[r] += 1
                new = step(c, s, a)
                for i in range(n_state):
                    s[i] = new[i]
                for j in range(n_a):
                    last_action[r, j] = a[j]
                if failed(c, s):
                    is_failed[r] = True
                    break
            for i in range(n_state):
                states[r, i] = s[i]

    return rows


_GENERATED = """\
# Generated by coachlab.teaching.fastkernel: the row loop with one task's functions as globals.
# Sources hash (any change of the task, the ops or the kernel regenerates this file): {digest}
from __future__ import annotations

import numba
import numpy as np

from coachlab.teaching.fastkernel import (
    EXPERT_TEACHER, GIVEN, NO_TEACHER, RBF_TEACHER, _advice, _correct, _dot, _features,
)
{imports}

{rows}

rows = numba.njit(cache=True)(rows)


{plain}

plain = numba.njit(cache=True)(plain)


{physics}

physics = numba.njit(cache=True)(physics)
"""


def _generated_dir() -> Path:
    """The importable package ``coachlab_kernels`` the generated loops live in (a cache dir)."""
    cache_dir = getattr(numba.config, "CACHE_DIR", "")
    root = cache_dir or os.path.join(tempfile.gettempdir(), f"coachlab-{os.getuid()}")
    path = Path(root) / "coachlab_kernels"
    path.mkdir(parents=True, exist_ok=True)
    (path / "__init__.py").touch()
    if root not in sys.path:
        sys.path.append(root)  # numba re-imports a cached function's module by name
    return path


def _compile(algebra: TaskAlgebra) -> Any:
    """Write (if changed) and import the generated module of ``algebra``; return it."""
    names = ("step", "cost", "failed", "observe", "expert")
    fns = (algebra.step, algebra.cost, algebra.failed, algebra.observe, algebra.expert)
    module = fns[0].__module__
    imports = "\n".join(
        f"from {fn.__module__} import {fn.__name__} as _{name}\n"
        f"{name} = numba.njit(cache=True)(_{name})"
        for name, fn in zip(names, fns, strict=True)
    )
    sources = [inspect.getsource(sys.modules[module]), inspect.getsource(ops)]
    sources.append(inspect.getsource(sys.modules[__name__]))
    digest = hashlib.sha256("\0".join(sources).encode()).hexdigest()[:16]
    text = _GENERATED.format(
        digest=digest,
        imports=imports,
        rows=_rows_source(),
        plain=_inner_source(_plain_template, "plain"),
        physics=_inner_source(_physics_template, "physics"),
    )
    # The digest is part of the name: checkouts (or versions) with other sources never share
    # a file, so one cannot overwrite the loop another's processes are about to import.
    name = "rows_" + module.replace(".", "_") + "_" + digest
    path = _generated_dir() / f"{name}.py"
    if not path.exists() or path.read_text() != text:
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)  # atomic: concurrent workers never see half a file
    importlib.invalidate_caches()
    return importlib.import_module(f"coachlab_kernels.{name}")


def driver(algebra: TaskAlgebra) -> Any:
    """The compiled row loop of a task (compiled on first use, then kept).

    Rows run one after another on one core: experiments already run one process per core, and
    numba's parallel loops cannot take the coefficient records (nested tuples) as arguments.
    """
    key = (algebra.step, algebra.cost, algebra.failed, algebra.observe, algebra.expert)
    if key not in _DRIVERS:
        for helper in algebra.helpers:
            if helper not in _REGISTERED:
                register_jitable(helper)
                _REGISTERED.add(helper)
        _DRIVERS[key] = _compile(algebra)
    return _DRIVERS[key].rows


def plain(algebra: TaskAlgebra) -> Any:
    """The task's compiled loop of rows that only act (no teacher, no learning).

    See :func:`_plain_template`: ``plain(coeffs, low, high, centres, n_centres, widths,
    periods, theta, horizon, states, totals, n_steps, is_failed, last_action)``.
    """
    driver(algebra)
    key = (algebra.step, algebra.cost, algebra.failed, algebra.observe, algebra.expert)
    return _DRIVERS[key].plain


def physics(algebra: TaskAlgebra) -> Any:
    """The task's compiled dynamics-only loop ``physics(coeffs, states, actions, horizon)``.

    Only the task's ``step`` and ``failed`` (the same compiled functions the row loop calls):
    what a physics-only simulator benchmark measures.
    """
    driver(algebra)
    key = (algebra.step, algebra.cost, algebra.failed, algebra.observe, algebra.expert)
    return _DRIVERS[key].physics


def is_compiled(algebra: TaskAlgebra) -> bool:
    """Whether the row loop of ``algebra`` has been compiled (called once) in this process."""
    key = (algebra.step, algebra.cost, algebra.failed, algebra.observe, algebra.expert)
    module = _DRIVERS.get(key)
    return module is not None and len(module.rows.signatures) > 0


class _RefuseCompiling(event.Listener):  # type: ignore[misc]
    """Raises :class:`KernelNotCached` when numba starts a compilation in the given thread."""

    def __init__(self, thread: int) -> None:
        self.thread = thread

    def on_start(self, evt: Any) -> None:
        if threading.get_ident() == self.thread:
            name = getattr(evt.data.get("dispatcher"), "__qualname__", "a kernel")
            raise KernelNotCached(f"{name} is not in numba's disk cache")

    def on_end(self, evt: Any) -> None:
        pass


@contextlib.contextmanager
def refusing_to_compile() -> Iterator[None]:
    """Within: a numba compilation started in this thread raises :class:`KernelNotCached`.

    numba announces a compilation (the ``numba:compile`` event) only after it found the
    signature neither compiled in this process nor in its disk cache (``Dispatcher.compile``
    loads from the cache first), so loading passes and only compiling is refused; other
    threads compile as usual.
    """
    with event.install_listener("numba:compile", _RefuseCompiling(threading.get_ident())):
        yield


# Set last: a module another thread is still importing (numba's import takes seconds) is already
# in sys.modules, half made; readers that find it there (compiled.is_warm) check this first.
READY = True
