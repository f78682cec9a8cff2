"""Compiled (numba) episode kernel for cart-pole: an optional accelerator of ``run_batch``.

The numpy kernel in :mod:`coachlab.teaching.episodes` is the reference; this one computes the
same thing row by row in compiled loops (same features, policy, COACH rule, teacher draws,
explicit-Euler dynamics and costs). Results agree with the reference to rounding, which over
thousands of steps can grow: the two backends are each deterministic but not bit-identical.
It applies to cart-pole with one action dimension, an RBF or linear teacher (or none).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from coachlab.learners.coach import Coach
from coachlab.learners.features import RBFGrid
from coachlab.sims.base import FloatArray, Task
from coachlab.sims.cartpole import CartPole
from coachlab.teaching.episodes import EpisodeBatch, TeacherDraws, TeacherRun, finish
from coachlab.teaching.policies import LinearTeacher, RBFTeacher

_KERNEL: Any = None
_REASON = ""


def _compile() -> Any:
    global _KERNEL, _REASON
    if _KERNEL is not None:
        return _KERNEL
    try:
        import numba
    except ImportError:
        _REASON = "numba is not installed (pip install numba)"
        return None
    _KERNEL = numba.njit(cache=True, fastmath=False)(_cartpole_rows)
    return _KERNEL


def why_not() -> str:
    """Why the last :func:`applies` said no."""
    return _REASON


def applies(task: Task, coach: Coach | None, teacher: TeacherRun | None) -> bool:
    """Whether the compiled kernel can run this batch."""
    global _REASON
    if not isinstance(task, CartPole) or type(task) is not CartPole:
        _REASON = "only the cart-pole task is compiled"
        return False
    if teacher is not None and not isinstance(teacher.policy, RBFTeacher | LinearTeacher):
        _REASON = "the teacher is an arbitrary Python callable"
        return False
    return _compile() is not None


def run(
    task: Task,
    grid: RBFGrid,
    weights: FloatArray,
    states: FloatArray,
    coach: Coach | None,
    teacher: TeacherRun | None,
    draws: TeacherDraws | None,
    horizon: int,
) -> EpisodeBatch:
    """Run the batch with the compiled kernel (see :func:`coachlab.teaching.episodes.run_batch`)."""
    kernel = _compile()
    assert isinstance(task, CartPole)
    p = task.params
    n_rows = weights.shape[0]
    theta = weights[:, :, 0] if coach is None else coach.theta[:, :, 0]
    theta = np.ascontiguousarray(theta)
    psi = np.ascontiguousarray(coach.psi[:, :, 0]) if coach is not None else np.zeros((1, 1))
    credit = np.asarray(coach.config.credit.weights, dtype=np.float64) if coach else np.ones(1)
    e = float(coach.e[0]) if coach is not None else 0.0
    beta = coach.config.beta if coach is not None else 0.0
    kind, t_theta, t_gain = 0, np.zeros(1), np.zeros(4)
    eps, eta, delay = np.zeros(n_rows), np.zeros(n_rows), 0
    give, flip = np.ones((1, n_rows)), np.ones((1, n_rows))
    if teacher is not None and draws is not None:
        delay = teacher.delay_steps
        eps, eta = np.asarray(teacher.epsilon, float), np.asarray(teacher.eta, float)
        give, flip = draws.give, np.ascontiguousarray(draws.flip[:, :, 0])
        if isinstance(teacher.policy, RBFTeacher):
            kind, t_theta = 1, np.ascontiguousarray(teacher.policy.theta[:, 0])
        else:
            assert isinstance(teacher.policy, LinearTeacher)
            kind, t_gain = 2, np.asarray(teacher.policy.gain, float)
    centres = np.stack(grid.centres)
    widths = np.asarray(grid.widths)
    out_states = np.ascontiguousarray(states.copy())
    totals = np.zeros(n_rows)
    n_steps = np.zeros(n_rows, dtype=np.int64)
    failed = np.zeros(n_rows, dtype=np.bool_)
    n_feedback = np.zeros(n_rows, dtype=np.int64)
    n_corr = np.zeros(n_rows, dtype=np.int64)
    physics = np.array(
        [
            p.gravity,
            p.mass_cart,
            p.mass_pole,
            p.half_length,
            p.force_max,
            p.dt,
            p.x_limit,
            p.theta_limit,
        ]
    )
    kernel(
        physics,
        centres,
        widths,
        theta,
        coach is not None,
        psi,
        credit,
        e,
        beta,
        kind,
        t_theta,
        t_gain,
        eps,
        eta,
        delay,
        give,
        flip,
        horizon,
        out_states,
        totals,
        n_steps,
        failed,
        n_feedback,
        n_corr,
    )
    if coach is not None:
        coach.theta[:, :, 0] = theta
        coach.psi[:, :, 0] = psi
        coach.n_corrections += n_corr
    return finish(task, totals, out_states, n_steps, failed, n_feedback, horizon)


def _cartpole_rows(  # noqa: C901 - one flat compiled loop is the point
    physics: FloatArray,
    centres: FloatArray,
    widths: FloatArray,
    theta: FloatArray,
    learn: bool,
    psi: FloatArray,
    credit: FloatArray,
    e: float,
    beta: float,
    kind: int,
    t_theta: FloatArray,
    t_gain: FloatArray,
    eps: FloatArray,
    eta: FloatArray,
    delay: int,
    give: FloatArray,
    flip: FloatArray,
    horizon: int,
    states: FloatArray,
    totals: FloatArray,
    n_steps: Any,
    failed: Any,
    n_feedback: Any,
    n_corr: Any,
) -> None:
    g, mc, mp, l_half, fmax, dt, xlim, thlim = physics
    total_mass = mc + mp
    pml = mp * l_half
    n_rows = theta.shape[0]
    n_c = centres.shape[1]
    n_f = n_c**4
    n_taps = credit.shape[0]
    fac = np.empty((4, n_c))
    ab = np.empty(n_c * n_c)
    cd = np.empty(n_c * n_c)
    f = np.empty(n_f)
    fc = np.empty(n_f)
    hist = np.zeros((n_taps, n_f))
    past_t = np.zeros(delay + 1)
    past_l = np.zeros(delay + 1)
    for r in range(n_rows):
        x, xd, th, thd = states[r, 0], states[r, 1], states[r, 2], states[r, 3]
        hist[:, :] = 0.0
        newest = -1
        for t in range(horizon):
            s = (x, xd, th, thd)
            for d in range(4):
                zmin = np.inf
                for i in range(n_c):
                    z = (s[d] - centres[d, i]) / widths[d]
                    fac[d, i] = z * z
                    if fac[d, i] < zmin:
                        zmin = fac[d, i]
                tot = 0.0
                for i in range(n_c):
                    fac[d, i] = np.exp(-0.5 * (fac[d, i] - zmin))
                    tot += fac[d, i]
                for i in range(n_c):
                    fac[d, i] /= tot
            for i in range(n_c):
                for j in range(n_c):
                    ab[i * n_c + j] = fac[0, i] * fac[1, j]
                    cd[i * n_c + j] = fac[2, i] * fac[3, j]
            a = 0.0
            for i in range(n_c * n_c):
                for j in range(n_c * n_c):
                    v = ab[i] * cd[j]
                    f[i * n_c * n_c + j] = v
                    a += v * theta[r, i * n_c * n_c + j]
            a = min(max(a, -fmax), fmax)
            if learn:
                newest = (newest + 1) % n_taps
                hist[newest, :] = f
            if kind != 0:
                if kind == 1:
                    ut = 0.0
                    for k in range(n_f):
                        ut += f[k] * t_theta[k]
                else:
                    ut = -(x * t_gain[0] + xd * t_gain[1] + th * t_gain[2] + thd * t_gain[3])
                ut = min(max(ut, -fmax), fmax)
                slot = t % (delay + 1)
                past_t[slot] = ut
                past_l[slot] = a
                if t >= delay:
                    seen = (t - delay) % (delay + 1)
                    diff = past_t[seen] - past_l[seen]
                    h = 0.0
                    if diff > 0:
                        h = 1.0
                    elif diff < 0:
                        h = -1.0
                    if give[t, r] < eps[r] and h != 0.0:
                        if flip[t, r] < eta[r]:
                            h = -h
                        if n_taps == 1:
                            fc[:] = hist[0]
                        else:
                            fc[:] = 0.0
                            for k in range(n_taps):
                                w = credit[k]
                                if w != 0.0:
                                    row = (newest - k) % n_taps
                                    for q in range(n_f):
                                        fc[q] += w * hist[row, q]
                        big_h = 0.0
                        for q in range(n_f):
                            big_h += fc[q] * psi[r, q]
                        big_h = min(max(big_h, -1.0), 1.0)
                        step_psi = beta * (h - big_h)
                        alpha = 0.0
                        for q in range(n_f):
                            psi[r, q] += step_psi * fc[q]
                            alpha += fc[q] * psi[r, q]
                        alpha = abs(min(max(alpha, -1.0), 1.0))
                        for q in range(n_f):
                            theta[r, q] += alpha * h * e * fc[q]
                        n_feedback[r] += 1
                        n_corr[r] += 1
            totals[r] += abs(x) - 1.0
            n_steps[r] += 1
            cos_t = np.cos(th)
            sin_t = np.sin(th)
            temp = (a + pml * thd * thd * sin_t) / total_mass
            th_acc = (g * sin_t - cos_t * temp) / (
                l_half * (4.0 / 3.0 - mp * cos_t * cos_t / total_mass)
            )
            x_acc = temp - pml * th_acc * cos_t / total_mass
            x, xd, th, thd = x + dt * xd, xd + dt * x_acc, th + dt * thd, thd + dt * th_acc
            if abs(x) > xlim or abs(th) > thlim:
                failed[r] = True
                break
        states[r, 0], states[r, 1], states[r, 2], states[r, 3] = x, xd, th, thd
