"""Credit assignment for delayed human feedback (Knox & Stone 2009; paper Sect. 2.2, eq. 11).

A person reacts to what they saw some 0.2-0.6 s earlier, so a correction given at step t is
credited to the features of steps t - k with weights c_k from a delay probability density.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from coachlab.sims.base import DT, FloatArray


@dataclass(frozen=True)
class CreditAssigner:
    """Weights over past steps.

    Attributes:
        weights: ``(n_taps,)`` non-negative weights summing to 1; ``weights[k]`` is the credit of
            the features seen ``k`` steps before the feedback arrived (k = 0 is the current step).
    """

    weights: tuple[float, ...]

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, float)
        if w.ndim != 1 or w.size == 0:
            raise ValueError("credit weights must be a non-empty 1-D sequence")
        if np.any(w < 0) or not np.all(np.isfinite(w)):
            raise ValueError("credit weights must be finite and non-negative")
        if not np.isclose(w.sum(), 1.0):
            raise ValueError(f"credit weights must sum to 1, got {w.sum():.6f}")

    @property
    def n_taps(self) -> int:
        """Length of the feature history the assigner needs (max delay + 1) [steps]."""
        return len(self.weights)

    @property
    def is_immediate(self) -> bool:
        """True when all credit goes to the current step."""
        return self.n_taps == 1

    @classmethod
    def immediate(cls) -> CreditAssigner:
        """All credit to the current step (a simulated teacher judging the current state)."""
        return cls((1.0,))

    @classmethod
    def from_pdf(
        cls, pdf: Callable[[FloatArray], FloatArray], max_delay: float, dt: float = DT
    ) -> CreditAssigner:
        """Integrate a delay pdf over each step's bin ``[k dt - dt/2, k dt + dt/2]``.

        Args:
            pdf: Delay density [1/s], vectorised over delays [s].
            max_delay: Longest delay considered [s].
            dt: Step length [s].

        Raises:
            ValueError: If the pdf has no mass on ``[0, max_delay]``.
        """
        n_taps = int(round(max_delay / dt)) + 1
        weights = np.zeros(n_taps)
        for k in range(n_taps):
            lo, hi = max(0.0, (k - 0.5) * dt), (k + 0.5) * dt
            grid = np.linspace(lo, hi, 33)
            weights[k] = np.trapezoid(pdf(grid), grid)
        total = weights.sum()
        if total <= 0:
            raise ValueError("the delay pdf has no mass on [0, max_delay]")
        return cls(tuple(weights / total))

    @classmethod
    def from_cdf(
        cls, cdf: Callable[[float], float], max_delay: float, dt: float = DT
    ) -> CreditAssigner:
        """Exact mass of a delay distribution on each step's bin ``[k dt - dt/2, k dt + dt/2]``.

        Like :meth:`from_pdf`, but differences a cumulative distribution function, so the
        weights carry no quadrature error (bin 0 starts at 0 s; mass past the last bin and
        below 0 s is dropped and the rest normalised).

        Args:
            cdf: P(delay <= t) for a delay ``t`` [s].
            max_delay: Longest delay considered [s].
            dt: Step length [s].

        Raises:
            ValueError: If the distribution has no mass on ``[0, max_delay]``.
        """
        n_taps = int(round(max_delay / dt)) + 1
        edges = [cdf(0.0)] + [cdf((k + 0.5) * dt) for k in range(n_taps)]
        weights = np.diff(np.asarray(edges, float))
        total = weights.sum()
        if not total > 0:
            raise ValueError("the delay distribution has no mass on [0, max_delay]")
        return cls(tuple(weights / total))

    @classmethod
    def uniform(cls, lo: float = 0.2, hi: float = 0.6, dt: float = DT) -> CreditAssigner:
        """Uniform delay on ``[lo, hi]`` seconds (default 0.2-0.6 s: steps t-10 ... t-30 at 50 Hz).

        Raises:
            ValueError: Unless ``0 <= lo <= hi``.
        """
        if not 0 <= lo <= hi:
            raise ValueError(f"need 0 <= lo <= hi, got lo={lo}, hi={hi}")
        k_lo, k_hi = int(round(lo / dt)), int(round(hi / dt))
        weights = np.zeros(k_hi + 1)
        weights[k_lo : k_hi + 1] = 1.0 / (k_hi - k_lo + 1)
        return cls(tuple(weights))

    def padded(self, n_taps: int) -> CreditAssigner:
        """The same weights followed by zeros, ``n_taps`` in all (a longer feature history).

        The zero taps add nothing to f_cred (:meth:`credited` skips them, as the compiled kernel
        does), so the credit is the same bits; the longer ring leaves room to count the window
        back from an earlier step (``credited``'s ``shift``).

        Raises:
            ValueError: If ``n_taps`` is shorter than the weights.
        """
        if n_taps < self.n_taps:
            raise ValueError(f"cannot pad {self.n_taps} taps to {n_taps}")
        return CreditAssigner(self.weights + (0.0,) * (n_taps - self.n_taps))

    def credited(
        self, history: FloatArray, newest: int, shift: NDArray[np.int64] | None = None
    ) -> FloatArray:
        """Credited feature vectors f_cred = sum_k c_k f_{t-s-k}.

        Args:
            history: Ring buffer ``(n_runs, n_taps, n_features)`` of past feature vectors.
            newest: Index in the ring of the current step's features.
            shift: ``(n_runs,)`` steps s before the current one that the window is counted
                back from (e.g. the frame a person saw at the press); None: 0. A weight c_k
                with s + k past the ring reads a newer step: pad the weights (:meth:`padded`).

        Returns:
            ``(n_runs, n_features)``.
        """
        n_taps = self.n_taps
        out: FloatArray | None = None
        runs = np.arange(history.shape[0])
        # Left to right over the taps with weight, as the compiled kernel sums them.
        for k, w in enumerate(self.weights):
            if w != 0.0:
                if shift is None:
                    taps = history[:, (newest - k) % n_taps, :]
                else:
                    taps = history[runs, (newest - shift - k) % n_taps, :]
                term = w * taps
                out = term if out is None else out + term
        assert out is not None  # the weights sum to 1
        return out
