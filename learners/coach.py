"""COACH: corrective advice communicated by humans (Celemin & Ruiz-del-Solar 2015; paper Alg. 3).

A correction h in {-1, 0, +1} per action dimension says "the action should have been larger /
smaller". COACH keeps a human model H(s) = f_cred^T psi (clipped to [-1, 1]) that predicts the
teacher's corrections; its magnitude is the adaptive learning rate of the policy:

    psi   += beta (h - H) f_cred
    alpha  = |f_cred^T psi|          (with the updated psi)
    theta += alpha h e f_cred

with e the assumed error magnitude (half the action range by default). All arrays carry a
leading run axis so many runs learn in lock-step; rows without feedback are left untouched.

``normalised_model`` divides the psi step by |f_cred|^2 (normalised LMS), so one correction moves
H at the credited state exactly beta of the way to h, whatever the number and width of the
features. With the paper's step, H moves by beta |f_cred|^2 (h - H): with normalised RBFs
|f_cred|^2 is about 0.02 on the cart-pole's 256 features, so H, and with it the learning rate
alpha, stays near 0.1 under a person's few presses per second (measured live, issue 14).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from coachlab.learners.credit import CreditAssigner
from coachlab.learners.policy import dot_features
from coachlab.sims import ops
from coachlab.sims.base import FloatArray

IntArray = NDArray[np.intp]


@dataclass(frozen=True)
class StepAdaptation:
    """Rprop-style step sizes of COACH's policy update (Riedmiller & Braun 1993).

    Each policy weight has a step factor g in [floor, 1] and a memory s in [-1, 1] of the sign of
    the corrections credited to it. A correction h at credit share w = f_cred,q / max f_cred
    multiplies g by ``1 + w (up - 1)`` where it agrees with s (h s > 0), by ``1 + w (down - 1)``
    where it opposes it (h s < 0), leaves it where s = 0, and moves s by ``memory`` w of the way
    to h. The weight then steps alpha h e g f_cred,q. So corrections that keep flipping at a held
    state (a teacher and a delayed pupil in a limit cycle) shrink the steps there; agreeing ones
    grow them back to the paper's step (g = 1). Rprop judges agreement with the last gradient's
    sign and leaves Delta_max free; here the sign memory is a running average and the paper's
    step is the largest, so the rule only ever makes COACH's steps smaller.
    """

    up: float = 1.5
    """Factor on g after an agreeing correction (Rprop's eta+ is 1.2, Riedmiller & Braun 1993;
    1.5 grows a swing-up's steps back faster: measured on the pendulum profile, issue 14)."""
    down: float = 0.5
    """Factor on g after an opposing correction (Rprop's eta- = 0.5, ibid.)."""
    floor: float = 0.1
    """Smallest g (Rprop's Delta_min, as a fraction of the paper's step e; 0.05 and 0.02 slowed
    the pendulum's swing-up for good on the profile)."""
    memory: float = 0.01
    """Rate lambda of the sign memory, s += lambda w (h - s): 1 remembers the last correction
    (Rprop's previous gradient sign); 0.01 averages over the last ~100. A teacher reacting
    300 ms late gives runs of ~6 same-sign presses in a limit cycle, which the last sign alone,
    and still a memory of ~10 (0.1, what live sessions ran with before
    ``SessionConfig.step_memory``), call agreement (measured on the pendulum profile and the
    live benchmark, issue 14)."""

    def __post_init__(self) -> None:
        if not (self.up >= 1.0 and 0.0 < self.down <= 1.0 and 0.0 < self.floor <= 1.0):
            raise ValueError("need up >= 1, 0 < down <= 1 and 0 < floor <= 1")
        if not 0.0 < self.memory <= 1.0:
            raise ValueError(f"memory must be in (0, 1], got {self.memory}")


@dataclass(frozen=True)
class CoachConfig:
    """COACH hyper-parameters (paper Alg. 3; defaults from DESIGN.md's calibration)."""

    beta: float = 0.3
    """Learning rate of the human model psi (paper: beta)."""
    error_magnitude: tuple[float, ...] | None = None
    """e per action dimension [action units]; None means half the action range."""
    credit: CreditAssigner = field(default_factory=CreditAssigner.uniform)
    """Delay model for crediting feedback to past steps (default uniform 0.2-0.6 s)."""
    normalised_model: bool = False
    """Divide the human model's step by |f_cred|^2 (H moves beta of the way to h per correction);
    False is the paper's Alg. 3 step."""
    step_adaptation: StepAdaptation | None = None
    """Sign-based per-weight step sizes (:class:`StepAdaptation`); None is the paper's Alg. 3."""

    def __post_init__(self) -> None:
        if not 0 < self.beta <= 1:
            raise ValueError(f"beta must be in (0, 1], got {self.beta}")
        if self.error_magnitude is not None and any(e <= 0 for e in self.error_magnitude):
            raise ValueError(f"error_magnitude must be positive, got {self.error_magnitude}")

    def errors(self, low: FloatArray, high: FloatArray) -> FloatArray:
        """E as an array ``(n_action,)``."""
        if self.error_magnitude is None:
            return 0.5 * (np.asarray(high, float) - np.asarray(low, float))
        e = np.asarray(self.error_magnitude, float)
        if e.shape != np.shape(low):
            raise ValueError(f"error_magnitude needs {np.size(low)} values, got {e.size}")
        return e


class Coach:
    """COACH learners for ``n_runs`` runs in lock-step (mutable; one object per batch of runs).

    Attributes:
        theta: Policy weights ``(n_runs, n_features, n_action)`` [action units].
        psi: Human-model weights ``(n_runs, n_features, n_action)`` (dimensionless).
        history: Feature ring buffer ``(n_runs, n_taps, n_features)`` for the credit assigner.
    """

    def __init__(
        self,
        config: CoachConfig,
        theta: FloatArray,
        low: FloatArray,
        high: FloatArray,
        psi: FloatArray | None = None,
    ) -> None:
        """Start from policy weights ``theta`` ``(n_runs, n_features, n_action)`` (copied)."""
        if theta.ndim != 3:
            raise ValueError(f"theta must be (n_runs, n_features, n_action), got {theta.shape}")
        self.config = config
        self.theta = np.array(theta, dtype=np.float64)
        self.psi = np.zeros_like(self.theta) if psi is None else np.array(psi, dtype=np.float64)
        self.e = np.ascontiguousarray(config.errors(low, high), dtype=np.float64)
        self.credit_weights = np.asarray(config.credit.weights, dtype=np.float64)
        n_runs, n_features, _ = self.theta.shape
        self.history = np.zeros((n_runs, config.credit.n_taps, n_features))
        self.newest = -1
        self.n_corrections = np.zeros(n_runs, dtype=np.int64)
        self.gain = np.ones_like(self.theta)
        self.sign = np.zeros_like(self.theta)

    def set_credit(self, credit: CreditAssigner) -> None:
        """Credit later corrections with ``credit`` (a live session's speed changed).

        The history becomes a new ring of ``credit.n_taps`` steps holding the most recent
        steps of the old one (the older taps of a longer ring start at zero, as at an episode
        start), so a correction right after the change is credited to the steps it saw.
        """
        n_old, n_new = self.config.credit.n_taps, credit.n_taps
        history = np.zeros((self.history.shape[0], n_new, self.history.shape[2]))
        n_kept = min(n_old, n_new)
        for k in range(n_kept):
            history[:, n_kept - 1 - k, :] = self.history[:, (self.newest - k) % n_old, :]
        self.config = replace(self.config, credit=credit)
        self.credit_weights = np.asarray(credit.weights, dtype=np.float64)
        self.history = history  # a new array: a compiled stepper re-reads its arguments
        self.newest = n_kept - 1

    def reset_history(self, rows: np.ndarray | None = None) -> None:
        """Forget the feature history (at an episode start), for all rows or a boolean mask."""
        if rows is None:
            self.history[:] = 0.0
        else:
            self.history[rows] = 0.0

    def observe(self, features: FloatArray, rows: IntArray | None = None) -> None:
        """Record the current step's features ``(n_rows, n_features)``.

        Args:
            features: Features of the current step for ``rows`` (all rows if None).
            rows: Row indices that are still running; the others keep stale history.
        """
        self.newest = (self.newest + 1) % self.config.credit.n_taps
        if rows is None:
            self.history[:, self.newest, :] = features
        else:
            self.history[rows, self.newest, :] = features

    def credited(self, rows: IntArray, shift: IntArray | None = None) -> FloatArray:
        """f_cred for the given row indices ``(n_rows, n_features)``.

        ``shift`` ``(n_rows,)``: count the window back from that many steps before the current
        one (:meth:`CreditAssigner.credited`); None: from the current step.
        """
        credit = self.config.credit
        if credit.is_immediate:
            return self.history[rows, 0, :]
        return credit.credited(self.history[rows], self.newest, shift)

    def correct(
        self, h: FloatArray, rows: IntArray | None = None, shift: IntArray | None = None
    ) -> None:
        """Apply corrections ``h`` ``(n_rows, n_action)`` in {-1, 0, 1} (0 = no feedback).

        Call after :meth:`observe` of the step the feedback arrives at.

        Args:
            h: Corrections per row and action dimension.
            rows: Row indices ``h`` refers to (all rows if None).
            shift: ``(n_rows,)`` steps before the current one each row's credit window is
                counted back from (a live session's shown frame); None: the current step.
        """
        h = np.asarray(h, dtype=np.float64)
        has = np.any(h != 0, axis=1)
        if not np.any(has):
            return
        h = h[has]
        rows = np.flatnonzero(has) if rows is None else np.asarray(rows)[has]
        f_cred = self.credited(rows, None if shift is None else np.asarray(shift)[has])  # (r, F)
        hr = h  # (r, A)
        psi = self.psi[rows]  # (r, F, A)
        big_h = np.clip(dot_features(f_cred, psi), -1.0, 1.0)
        mask = hr != 0
        f_model = f_cred
        if self.config.normalised_model:
            f_model = model_features(f_cred)
        psi = psi + self.config.beta * ((hr - big_h) * mask)[:, None, :] * f_model[:, :, None]
        alpha = np.abs(np.clip(dot_features(f_cred, psi), -1.0, 1.0))
        self.psi[rows] = psi
        step = (alpha * hr * self.e)[:, None, :] * f_cred[:, :, None]
        adapt = self.config.step_adaptation
        if adapt is not None:
            share = credit_share(f_cred)[:, :, None]
            gain, sign = adapted(
                adapt.up, adapt.down, adapt.floor, adapt.memory,
                self.gain[rows], self.sign[rows], share, hr[:, None, :],
            )  # fmt: skip
            self.gain[rows], self.sign[rows] = gain, sign
            step = step * gain
        self.theta[rows] += step
        self.n_corrections[rows] += 1


def model_features(f_cred: FloatArray) -> FloatArray:
    """f_cred / |f_cred|^2 per row ``(n_rows, n_features)`` (zero rows stay zero).

    The normalised-LMS direction of the human model's step: f_cred . (beta (h - H) f_model) is
    beta (h - H) exactly. A zero f_cred (a correction before the credit window has any history,
    at an episode's first steps) gets no step, as with the paper's rule.
    """
    norm2 = dot_features(f_cred, f_cred[:, :, None])[:, 0]  # the compiled kernel's order
    safe = np.where(norm2 > 0.0, norm2, 1.0)
    return np.where((norm2 > 0.0)[:, None], f_cred / safe[:, None], 0.0)


def credit_share(f_cred: FloatArray) -> FloatArray:
    """f_cred / max f_cred per row ``(n_rows, n_features)`` in [0, 1] (zero rows stay zero)."""
    top = np.max(f_cred, axis=1, keepdims=True)
    return np.where(top > 0.0, f_cred / np.where(top > 0.0, top, 1.0), 0.0)


def adapted(
    up: float, down: float, floor: float, memory: float, gain: Any, sign: Any, share: Any, h: Any
) -> tuple[Any, Any]:
    """Step factors and sign memories after a correction (elementwise; see StepAdaptation).

    One source for numpy (arrays) and the compiled kernel (floats of one weight,
    :mod:`coachlab.teaching.fastkernel`): arithmetic and :mod:`coachlab.sims.ops` selects only.

    Args:
        up: :attr:`StepAdaptation.up`.
        down: :attr:`StepAdaptation.down`.
        floor: :attr:`StepAdaptation.floor`.
        memory: :attr:`StepAdaptation.memory`.
        gain: g before the correction, in [floor, 1].
        sign: s before the correction, in [-1, 1].
        share: The weight's credit share w in [0, 1].
        h: The correction of the weight's action dimension (-1, 0 or +1; 0 changes nothing).

    Returns:
        (g, s) after the correction.
    """
    agree = h * sign
    factor = ops.where(agree > 0.0, up, ops.where(agree < 0.0, down, 1.0))
    new_gain = ops.clip(gain * (1.0 + share * (factor - 1.0)), floor, 1.0)
    new_sign = sign + (memory * share) * (h - sign)
    has = h != 0.0
    return ops.where(has, new_gain, gain), ops.where(has, new_sign, sign)
