"""Normalised Gaussian radial basis features on a regular grid, vectorised over runs.

Each observed variable d has ``n_d`` centres evenly spaced over ``[low_d, high_d]`` with width
(standard deviation) equal to the spacing. The feature of a grid cell is the product of the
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
    """

    low: tuple[float, ...]
    high: tuple[float, ...]
    n_centres: tuple[int, ...]
    centres: tuple[FloatArray, ...] = field(init=False, repr=False, compare=False)
    widths: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _padded_centres: FloatArray = field(init=False, repr=False, compare=False)
    _pad_mask: NDArray[np.bool_] = field(init=False, repr=False, compare=False)
    _widths: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (len(self.low) == len(self.high) == len(self.n_centres)):
            raise ValueError("low, high and n_centres must have the same length")
        if any(n < 1 for n in self.n_centres):
            raise ValueError(f"n_centres must be >= 1, got {self.n_centres}")
        if any(h <= lo for lo, h in zip(self.low, self.high, strict=True)):
            raise ValueError(f"need low < high per variable, got {self.low} / {self.high}")
        centres = tuple(
            np.linspace(lo, h, n)
            for lo, h, n in zip(self.low, self.high, self.n_centres, strict=True)
        )
        widths = tuple(
            (h - lo) / (n - 1) if n > 1 else (h - lo)
            for lo, h, n in zip(self.low, self.high, self.n_centres, strict=True)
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
    def for_task(cls, spec: TaskSpec) -> RBFGrid:
        """The grid a task's spec asks for."""
        return cls(spec.feature_low, spec.feature_high, spec.n_centres)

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
        z = (obs[:, :, None] - self._padded_centres[None]) / self._widths[None, :, None]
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
