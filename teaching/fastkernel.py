"""Compiled (numba) episode kernels for cart-pole and the pendulum: optional accelerators.

The numpy kernel in :mod:`coachlab.teaching.episodes` is the reference; these compute the same
thing row by row in compiled loops (same features, policy, COACH rule, pre-drawn teacher
randomness, dynamics and costs). They agree with the reference to rounding, which over thousands
of steps can grow: each backend is deterministic, the two are not bit-identical.
They apply to one-dimensional actions with an RBF teacher, the cart-pole LQR, the pendulum's
swing-up expert, or no teacher. Importing this module needs numba.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np

from coachlab.learners.coach import Coach
from coachlab.learners.features import RBFGrid
from coachlab.sims import pendulum as pendulum_mod
from coachlab.sims.base import FloatArray, Task
from coachlab.sims.cartpole import CartPole
from coachlab.sims.pendulum import Pendulum
from coachlab.teaching.episodes import EpisodeBatch, TeacherDraws, TeacherRun, finish
from coachlab.teaching.policies import ExpertTeacher, LinearTeacher, RBFTeacher

_REASON = ""

# Task ids and teacher kinds understood by the compiled loop.
_CARTPOLE, _PENDULUM = 0, 1
_NO_TEACHER, _RBF, _LINEAR, _PENDULUM_EXPERT = 0, 1, 2, 3


def why_not() -> str:
    """Why the last :func:`applies` said no."""
    return _REASON


def _task_id(task: Task) -> int:
    if type(task) is CartPole:
        return _CARTPOLE
    if type(task) is Pendulum:
        return _PENDULUM
    return -1


def applies(task: Task, teacher: TeacherRun | None) -> bool:
    """Whether a compiled kernel can run this batch."""
    global _REASON
    if _task_id(task) < 0:
        _REASON = "only the cart-pole and pendulum tasks are compiled"
        return False
    if teacher is not None and _teacher_kind(teacher) < 0:
        _REASON = "the teacher is an arbitrary Python callable"
        return False
    return True


def _teacher_kind(teacher: TeacherRun | None) -> int:
    if teacher is None:
        return _NO_TEACHER
    policy = teacher.policy
    if isinstance(policy, RBFTeacher):
        return _RBF
    if isinstance(policy, LinearTeacher):
        return _LINEAR
    if isinstance(policy, ExpertTeacher) and policy.expert is pendulum_mod.expert:
        return _PENDULUM_EXPERT
    return -1


def _physics(task: Task) -> FloatArray:
    if isinstance(task, CartPole):
        p = task.params
        values = [
            p.gravity,
            p.mass_cart,
            p.mass_pole,
            p.half_length,
            p.force_max,
            p.dt,
            p.x_limit,
            p.theta_limit,
        ]
    else:
        assert isinstance(task, Pendulum)
        q = task.params
        values = [
            q.inertia,
            q.mass,
            q.gravity,
            q.length,
            q.damping,
            q.torque_constant,
            q.resistance,
            q.volts_max,
            q.speed_max,
            q.dt,
            float(q.n_substeps),
        ]
    return np.asarray(values, dtype=np.float64)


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
    """Run the batch compiled (see :func:`coachlab.teaching.episodes.run_batch`)."""
    n_rows = weights.shape[0]
    source = weights if coach is None else coach.theta
    theta = np.ascontiguousarray(source[:, :, 0])
    psi = np.ascontiguousarray(coach.psi[:, :, 0]) if coach is not None else np.zeros((1, 1))
    credit = np.asarray(coach.config.credit.weights, float) if coach is not None else np.ones(1)
    e = float(coach.e[0]) if coach is not None else 0.0
    beta = coach.config.beta if coach is not None else 0.0
    kind = _teacher_kind(teacher)
    t_theta, t_gain = np.zeros(1), np.zeros(1)
    eps, eta, delay = np.zeros(n_rows), np.zeros(n_rows), 0
    give, flip = np.ones((1, n_rows)), np.ones((1, n_rows))
    if teacher is not None and draws is not None:
        delay = teacher.delay_steps
        eps, eta = np.asarray(teacher.epsilon, float), np.asarray(teacher.eta, float)
        give, flip = draws.give, np.ascontiguousarray(draws.flip[:, :, 0])
        if isinstance(teacher.policy, RBFTeacher):
            t_theta = np.ascontiguousarray(teacher.policy.theta[:, 0])
        elif isinstance(teacher.policy, LinearTeacher):
            t_gain = np.asarray(teacher.policy.gain, float)
    centres = np.zeros((len(grid.centres), max(grid.n_centres)))
    for d, c in enumerate(grid.centres):
        centres[d, : c.size] = c
    n_centres = np.asarray(grid.n_centres, dtype=np.int64)
    widths = np.asarray(grid.widths, dtype=np.float64)
    low, high = task.spec.action_bounds
    out_states = np.ascontiguousarray(states.copy())
    totals = np.zeros(n_rows)
    n_steps = np.zeros(n_rows, dtype=np.int64)
    failed = np.zeros(n_rows, dtype=np.bool_)
    n_feedback = np.zeros(n_rows, dtype=np.int64)
    _rows(
        _task_id(task),
        _physics(task),
        float(low[0]),
        float(high[0]),
        centres,
        n_centres,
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
    )
    if coach is not None:
        coach.theta[:, :, 0] = theta
        coach.psi[:, :, 0] = psi
        coach.n_corrections += n_feedback
    return finish(task, totals, out_states, n_steps, failed, n_feedback, horizon)


@numba.njit(cache=True)  # type: ignore[misc]
def _features(
    s: FloatArray,
    centres: FloatArray,
    n_centres: Any,
    widths: FloatArray,
    fac: FloatArray,
    f: FloatArray,
) -> None:
    """Normalised product-grid RBFs, multiplied in the same balanced tree as RBFGrid."""
    n_dims = n_centres.shape[0]
    for d in range(n_dims):
        zmin = np.inf
        for i in range(n_centres[d]):
            z = (s[d] - centres[d, i]) / widths[d]
            fac[d, i] = z * z
            zmin = min(zmin, fac[d, i])
        tot = 0.0
        for i in range(n_centres[d]):
            fac[d, i] = np.exp(-0.5 * (fac[d, i] - zmin))
            tot += fac[d, i]
        for i in range(n_centres[d]):
            fac[d, i] /= tot
    if n_dims == 2:
        n1 = n_centres[1]
        for i in range(n_centres[0]):
            for j in range(n1):
                f[i * n1 + j] = fac[0, i] * fac[1, j]
    else:  # four dimensions: (d0 x d1) x (d2 x d3)
        n1, n2, n3 = n_centres[1], n_centres[2], n_centres[3]
        n23 = n2 * n3
        for i in range(n_centres[0]):
            for j in range(n1):
                ab = fac[0, i] * fac[1, j]
                base = (i * n1 + j) * n23
                for k in range(n2):
                    for q in range(n3):
                        f[base + k * n3 + q] = ab * (fac[2, k] * fac[3, q])


@numba.njit(cache=True)  # type: ignore[misc]
def _pendulum_accel(phys: FloatArray, th: float, om: float, u: float) -> float:
    inertia, mass, g, length, damping, k_t, res = (
        phys[0],
        phys[1],
        phys[2],
        phys[3],
        phys[4],
        phys[5],
        phys[6],
    )
    viscous = damping + k_t * k_t / res
    torque = -(mass * g * length) * np.sin(th) - viscous * om + (k_t / res) * u
    return torque / inertia


@numba.njit(cache=True)  # type: ignore[misc]
def _wrap(theta: float) -> float:
    return np.pi - np.mod(np.pi - theta, 2.0 * np.pi)


@numba.njit(cache=True)  # type: ignore[misc]
def _step(task: int, phys: FloatArray, s: FloatArray, a: float) -> None:
    """Advance the state ``s`` in place by one control period."""
    if task == 0:
        g, mc, mp, l_half, dt = phys[0], phys[1], phys[2], phys[3], phys[5]
        total_mass = mc + mp
        pml = mp * l_half
        x, xd, th, thd = s[0], s[1], s[2], s[3]
        cos_t = np.cos(th)
        sin_t = np.sin(th)
        temp = (a + pml * thd**2 * sin_t) / total_mass
        th_acc = (g * sin_t - cos_t * temp) / (l_half * (4.0 / 3.0 - mp * cos_t**2 / total_mass))
        x_acc = temp - pml * th_acc * cos_t / total_mass
        s[0], s[1], s[2], s[3] = x + dt * xd, xd + dt * x_acc, th + dt * thd, thd + dt * th_acc
    else:
        n_sub = int(phys[10])
        h = phys[9] / n_sub
        th, om = s[0], s[1]
        for _ in range(n_sub):
            k1t, k1w = om, _pendulum_accel(phys, th, om, a)
            k2t = om + 0.5 * h * k1w
            k2w = _pendulum_accel(phys, th + 0.5 * h * k1t, k2t, a)
            k3t = om + 0.5 * h * k2w
            k3w = _pendulum_accel(phys, th + 0.5 * h * k2t, k3t, a)
            k4t = om + h * k3w
            k4w = _pendulum_accel(phys, th + h * k3t, k4t, a)
            th = th + h / 6.0 * (k1t + 2.0 * k2t + 2.0 * k3t + k4t)
            om = om + h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
        s[0] = _wrap(th)
        s[1] = min(max(om, -phys[8]), phys[8])


@numba.njit(cache=True)  # type: ignore[misc]
def _pendulum_expert(phys: FloatArray, th: float, om: float) -> float:
    """Same rule as :func:`coachlab.sims.pendulum.expert`."""
    inertia, mgl, vmax = phys[0], phys[1] * phys[2] * phys[3], phys[7]
    error = _wrap(th - np.pi)
    if abs(error) < 0.5:
        u = -10.0 * error - 1.0 * om
    elif 0.5 * inertia * om**2 - mgl * np.cos(th) < mgl:
        u = vmax if om >= 0.0 else -vmax
    else:
        u = 0.0
    return min(max(u, -vmax), vmax)


@numba.njit(cache=True)  # type: ignore[misc]
def _teacher_action(
    kind: int,
    phys: FloatArray,
    s: FloatArray,
    f: FloatArray,
    t_theta: FloatArray,
    t_gain: FloatArray,
    low: float,
    high: float,
) -> float:
    if kind == 1:
        ut = 0.0
        for k in range(f.shape[0]):
            ut += f[k] * t_theta[k]
    elif kind == 2:
        ut = 0.0
        for k in range(s.shape[0]):
            ut -= s[k] * t_gain[k]
    else:
        ut = _pendulum_expert(phys, s[0], s[1])
    return min(max(ut, low), high)


@numba.njit(cache=True)  # type: ignore[misc]
def _coach_update(
    r: int, h: float, fc: FloatArray, theta: FloatArray, psi: FloatArray, e: float, beta: float
) -> None:
    """COACH (paper Alg. 3) for row r, one action dimension; same algebra as learners.coach."""
    n_f = fc.shape[0]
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


@numba.njit(cache=True, parallel=True)  # type: ignore[misc]
def _rows(  # noqa: C901 - one flat compiled loop is the point
    task: int,
    phys: FloatArray,
    low: float,
    high: float,
    centres: FloatArray,
    n_centres: Any,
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
) -> None:
    n_rows, n_f = theta.shape
    n_state = states.shape[1]
    n_taps = credit.shape[0]
    # Rows are independent (each writes only its own row of every output): run them on all
    # cores; each iteration has its own scratch arrays.
    for r in numba.prange(n_rows):
        fac = np.empty((n_centres.shape[0], centres.shape[1]))
        f = np.empty(n_f)
        fc = np.empty(n_f)
        hist = np.zeros((n_taps, n_f))
        past_t = np.zeros(delay + 1)
        past_l = np.zeros(delay + 1)
        s = np.empty(n_state)
        for i in range(n_state):
            s[i] = states[r, i]
        hist[:, :] = 0.0
        newest = -1
        for t in range(horizon):
            _features(s, centres, n_centres, widths, fac, f)
            a = 0.0
            for k in range(n_f):
                a += f[k] * theta[r, k]
            a = min(max(a, low), high)
            if learn and n_taps > 1:
                newest = (newest + 1) % n_taps
                hist[newest, :] = f
            if kind != 0:
                slot = t % (delay + 1)
                # With no delay the teacher only needs to act when it advises (lazy); with a
                # delay its action on the state seen `delay` steps ago must have been kept.
                asks = give[t, r] < eps[r]
                if delay > 0 or asks:
                    past_t[slot] = _teacher_action(kind, phys, s, f, t_theta, t_gain, low, high)
                    past_l[slot] = a
                if t >= delay and asks:
                    seen = (t - delay) % (delay + 1)
                    diff = past_t[seen] - past_l[seen]
                    h = 1.0 if diff > 0 else (-1.0 if diff < 0 else 0.0)
                    if h != 0.0:
                        if flip[t, r] < eta[r]:
                            h = -h
                        if n_taps == 1:
                            fc[:] = f
                        else:
                            fc[:] = 0.0
                            for k in range(n_taps):
                                w = credit[k]
                                if w != 0.0:
                                    row = (newest - k) % n_taps
                                    for q in range(n_f):
                                        fc[q] += w * hist[row, q]
                        _coach_update(r, h, fc, theta, psi, e, beta)
                        n_feedback[r] += 1
            if task == 0:
                totals[r] += abs(s[0]) - 1.0
            else:
                totals[r] -= (s[0] / np.pi) ** 4
            n_steps[r] += 1
            _step(task, phys, s, a)
            if task == 0 and (abs(s[0]) > phys[6] or abs(s[2]) > phys[7]):
                failed[r] = True
                break
        for i in range(n_state):
            states[r, i] = s[i]
