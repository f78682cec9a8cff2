"""Normalised Gaussian radial basis features on a regular grid, vectorised over runs.

Each observed variable d has ``n_d`` centres evenly spaced over ``[low_d, high_d]`` with width
(standard deviation) equal to the spacing. A periodic variable (an angle that wraps, period
``P_d = high_d - low_d``) has its ``n_d`` centres evenly spaced over one period instead, without a
duplicate end centre (``low_d + k P_d / n_d``; width ``P_d / n_d``), and its distance to a centre
is wrapped to (-P_d / 2, P_d / 2] (:func:`coachlab.sims.ops.wrap_period`), so the features are a
continuous function of the angle across the wrap. The feature of a grid cell is the product of the
per-variable Gaussians, normalised so that a state's features sum to 1. Because the normaliser of
a product grid factorises (sum over cells of a product = product of per-variable sums), the
normalised feature is the product of per-variable *normalised* Gaussians; ``factors`` exposes them
so policies can be evaluated without building the full feature vector.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from coachlab.sims import ops
from coachlab.sims.base import FloatArray, TaskSpec


@dataclass(frozen=True)
class RBFGrid:
    """A product grid of Gaussian RBFs.

    Attributes:
        low: Lower grid edge per observed variable ``(n_obs,)``.
        high: Upper grid edge per observed variable ``(n_obs,)``.
        n_centres: Centres per observed variable ``(n_obs,)``.
        periods: Period per observed variable (None: not periodic; empty: none is). A periodic
            variable needs ``high - low == period``.
    """

    low: tuple[float, ...]
    high: tuple[float, ...]
    n_centres: tuple[int, ...]
    periods: tuple[float | None, ...] = ()
    centres: tuple[FloatArray, ...] = field(init=False, repr=False, compare=False)
    widths: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _padded_centres: FloatArray = field(init=False, repr=False, compare=False)
    _pad_mask: NDArray[np.bool_] = field(init=False, repr=False, compare=False)
    _widths: FloatArray = field(init=False, repr=False, compare=False)
    _periods: FloatArray = field(init=False, repr=False, compare=False)
    _periodic: tuple[int, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (len(self.low) == len(self.high) == len(self.n_centres)):
            raise ValueError("low, high and n_centres must have the same length")
        if any(n < 1 for n in self.n_centres):
            raise ValueError(f"n_centres must be >= 1, got {self.n_centres}")
        if any(h <= lo for lo, h in zip(self.low, self.high, strict=True)):
            raise ValueError(f"need low < high per variable, got {self.low} / {self.high}")
        periods = self.periods or (None,) * len(self.low)
        if len(periods) != len(self.low):
            raise ValueError("periods must be empty or have one entry per variable")
        for lo, h, period in zip(self.low, self.high, periods, strict=True):
            if period is not None and not np.isclose(h - lo, period, rtol=1e-12, atol=0.0):
                raise ValueError(f"a periodic variable needs high - low = period, got {lo}, {h}")
        bounds = tuple(zip(self.low, self.high, self.n_centres, periods, strict=True))
        # A periodic variable: no centre at high (it is low's centre, one period on).
        centres = tuple(np.linspace(lo, h, n, endpoint=p is None) for lo, h, n, p in bounds)
        widths = tuple(
            p / n if p is not None else (h - lo) / (n - 1) if n > 1 else h - lo
            for lo, h, n, p in bounds
        )
        object.__setattr__(
            self, "_periods", np.array([p or 0.0 for p in periods], dtype=np.float64)
        )
        object.__setattr__(
            self, "_periodic", tuple(d for d, p in enumerate(periods) if p is not None)
        )
        object.__setattr__(self, "centres", centres)
        object.__setattr__(self, "widths", widths)
        n_max = max(self.n_centres)
        padded = np.zeros((len(centres), n_max))
        for d, c in enumerate(centres):
            padded[d, : c.size] = c
        object.__setattr__(self, "_padded_centres", padded)
        object.__setattr__(
            self, "_pad_mask", np.arange(n_max)[None, :] >= np.array(self.n_centres)[:, None]
        )
        object.__setattr__(self, "_widths", np.asarray(widths, dtype=np.float64))

    @classmethod
    def for_task(cls, spec: TaskSpec, *, periodic: bool = True) -> RBFGrid:
        """The grid a task's spec asks for.

        Args:
            spec: The task's spec.
            periodic: Wrap the variables the spec calls periodic (``feature_periods``); False
                gives the plain grid over the same edges, as before the periods existed (the
                live sessions logged then replay with it).
        """
        periods = spec.feature_periods if periodic else ()
        return cls(spec.feature_low, spec.feature_high, spec.n_centres, periods)

    @property
    def padded_centres(self) -> FloatArray:
        """Centres ``(n_obs, max(n_centres))``, zero-padded (for compiled kernels)."""
        return self._padded_centres

    @cached_property
    def n_centres_array(self) -> NDArray[np.int64]:
        """Centres per variable ``(n_obs,)`` as an int64 array (for compiled kernels)."""
        return np.asarray(self.n_centres, dtype=np.int64)

    @property
    def width_array(self) -> FloatArray:
        """Widths ``(n_obs,)`` as an array."""
        return self._widths

    @property
    def period_array(self) -> FloatArray:
        """Periods ``(n_obs,)`` as an array, 0 where a variable is not periodic (for kernels)."""
        return self._periods

    @property
    def n_features(self) -> int:
        """Number of features (product of the centre counts)."""
        return int(np.prod(self.n_centres))

    def factors(self, obs: FloatArray) -> list[FloatArray]:
        """Per-variable normalised Gaussians.

        Args:
            obs: ``(n_runs, n_obs)`` observations in the task's units.

        Returns:
            One ``(n_runs, n_d)`` array per variable; each row sums to 1.
        """
        # All variables in one padded (n_runs, n_obs, max_centres) array: a handful of numpy
        # calls per step instead of a handful per variable (this runs every live tick).
        diff = obs[:, :, None] - self._padded_centres[None]
        for d in self._periodic:
            diff[:, d] = ops.wrap_period(diff[:, d], self._periods[d])
        z = diff / self._widths[None, :, None]
        z2 = np.where(self._pad_mask, np.inf, z * z)
        # Subtract the row minimum of z^2 so far-away states do not underflow to 0/0.
        # exp with the C library's rounding and a left-to-right sum, exactly as the compiled
        # kernel computes them (coachlab.sims.ops; the padding adds exact zeros).
        g = ops.exp(-0.5 * (z2 - z2.min(axis=2, keepdims=True)))
        g /= np.cumsum(g, axis=2)[:, :, -1:]
        return [g[:, d, :n] for d, n in enumerate(self.n_centres)]

    def __call__(self, obs: FloatArray) -> FloatArray:
        """Feature vectors ``(n_runs, n_features)`` (C order over variables), rows sum to 1."""
        factors = self.factors(np.asarray(obs, dtype=np.float64))
        n_rows = factors[0].shape[0]
        # Multiply in a balanced tree: the big outer product happens once, not once per variable.
        while len(factors) > 1:
            paired = [
                (a[:, :, None] * b[:, None, :]).reshape(n_rows, -1)
                for a, b in zip(factors[0::2], factors[1::2], strict=False)
            ]
            if len(factors) % 2:
                paired.append(factors[-1])
            factors = paired
        return factors[0]
