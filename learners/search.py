"""Episode-based policy search as ask/tell over Gaussian search distributions (paper Sect. 2.1).

CEM, PI^BB and PI^BB-CMA are one weighting function (:mod:`coachlab.learners.weighting`) times
small distribution updaters; every function is pure and returns new arrays. Everything carries a
leading run axis, so many independent runs are searched in lock-step:
``ask(dist, rng) -> thetas (n_runs, n_samples, n_params)`` and
``tell(config, dist, thetas, costs (n_runs, n_samples)) -> new dist``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from coachlab.learners.weighting import cem_weights, pibb_weights
from coachlab.sims.base import FloatArray

Method = Literal["cem", "pibb", "pibb-cma"]


@dataclass(frozen=True)
class SearchConfig:
    """Policy-search hyper-parameters (paper Sect. 2.1; defaults from DESIGN.md's calibration)."""

    method: Method = "pibb-cma"
    """Which algorithm: 'cem', 'pibb' or 'pibb-cma'."""
    n_samples: int = 10
    """Rollouts per update, M (paper: 10)."""
    n_elite: int = 5
    """CEM elites M_e (paper: M_e < M)."""
    eliteness: float = 10.0
    """PI^BB eliteness h in exp(-h (c - min)/(max - min)) (Stulp & Sigaud 2012b: 10)."""
    sigma0: float = 30.0
    """Initial exploration std per parameter [action units] (calibrated: 30 N on cart-pole)."""
    decay: float = 0.98
    """PI^BB: covariance factor per update (the paper's 'diminished' schedule)."""
    adapt_rate: float = 0.5
    """Low-pass rate r: Sigma <- (1 - r) Sigma + r Sigma_new (1 = plain eq. 6)."""
    floor: float = 0.01
    """Std floor as a fraction of sigma0 (std >= floor * sigma0), far below sigma0 so eq. 6 can
    shrink Sigma (issue 10: with the floor at sigma0, 74-95 % of the variances sat on it and
    PI^BB-CMA was PI^BB with a constant sigma). It only guards against a variance of exactly 0;
    the same value as Simultaneous's floor
    (:class:`coachlab.learners.hybrid.SimultaneousConfig`)."""
    full_covariance: bool = False
    """Adapt a full covariance instead of the diagonal (needs n_samples >> n_params to fill)."""

    def __post_init__(self) -> None:
        if self.method not in ("cem", "pibb", "pibb-cma"):
            raise ValueError(f"method must be 'cem', 'pibb' or 'pibb-cma', got {self.method!r}")
        if self.n_samples < 2:
            raise ValueError(f"n_samples must be >= 2, got {self.n_samples}")
        if not 1 <= self.n_elite <= self.n_samples:
            raise ValueError(f"n_elite must be in [1, n_samples], got {self.n_elite}")
        if self.sigma0 <= 0:
            raise ValueError(f"sigma0 must be > 0, got {self.sigma0}")
        if not 0 < self.decay <= 1:
            raise ValueError(f"decay must be in (0, 1], got {self.decay}")
        if not 0 < self.adapt_rate <= 1:
            raise ValueError(f"adapt_rate must be in (0, 1], got {self.adapt_rate}")
        if not 0 <= self.floor <= 1:
            raise ValueError(f"floor must be in [0, 1], got {self.floor}")

    @classmethod
    def for_method(cls, method: Method, **overrides: float | int | bool) -> SearchConfig:
        """Defaults per method: CEM adapts with plain eq. 3 (rate 1, small floor)."""
        base: dict[str, float | int | bool | str] = {"method": method}
        if method == "cem":
            base.update(adapt_rate=1.0, floor=0.05)
        base.update(overrides)
        return cls(**base)  # type: ignore[arg-type]


@dataclass(frozen=True)
class Gaussian:
    """A batch of Gaussian search distributions N(mean, cov).

    Attributes:
        mean: ``(n_runs, n_params)``.
        cov: ``(n_runs, n_params)`` variances (diagonal) or ``(n_runs, n_params, n_params)``.
    """

    mean: FloatArray
    cov: FloatArray

    @property
    def is_diagonal(self) -> bool:
        """Whether ``cov`` holds variances only."""
        return bool(self.cov.ndim == 2)

    @classmethod
    def isotropic(cls, mean: FloatArray, sigma: float, *, full: bool = False) -> Gaussian:
        """N(mean, sigma^2 I) for ``mean`` ``(n_runs, n_params)``."""
        mean = np.array(mean, dtype=np.float64)
        n_runs, n_params = mean.shape
        if full:
            cov = np.broadcast_to(np.eye(n_params) * sigma**2, (n_runs, n_params, n_params))
            return cls(mean, np.array(cov))
        return cls(mean, np.full((n_runs, n_params), sigma**2))


def ask(dist: Gaussian, n_samples: int, *, rng: np.random.Generator) -> FloatArray:
    """Sample ``(n_runs, n_samples, n_params)`` parameter vectors (paper eq. 1)."""
    n_runs, n_params = dist.mean.shape
    z = rng.standard_normal((n_runs, n_samples, n_params))
    if dist.is_diagonal:
        return dist.mean[:, None, :] + z * np.sqrt(dist.cov)[:, None, :]
    chol = np.linalg.cholesky(dist.cov + 1e-12 * np.eye(n_params))
    return dist.mean[:, None, :] + np.einsum("rij,rmj->rmi", chol, z)


def weights_for(config: SearchConfig, costs: FloatArray) -> FloatArray:
    """The method's sample weights ``(n_runs, n_samples)`` for ``costs`` of the same shape."""
    if config.method == "cem":
        return cem_weights(costs, config.n_elite)
    return pibb_weights(costs, config.eliteness)


def weighted_mean(thetas: FloatArray, weights: FloatArray) -> FloatArray:
    """Probability-weighted average (paper eq. 2, 5): ``(n_runs, n_params)``."""
    return np.einsum("rm,rmp->rp", weights, thetas)


def decayed(dist: Gaussian, factor: float) -> FloatArray:
    """Covariance times ``factor`` (PI^BB's exploration schedule)."""
    return dist.cov * factor


def adapted(
    thetas: FloatArray,
    weights: FloatArray,
    new_mean: FloatArray,
    old_cov: FloatArray,
    *,
    rate: float,
    floor_var: float,
) -> FloatArray:
    """Covariance adapted about the new mean (paper eq. 3 for CEM, eq. 6 for PI^BB-CMA).

    Sigma_new = sum_m w_m (theta_m - mean_new)(theta_m - mean_new)^T, low-passed with ``rate``
    against ``old_cov`` and floored at ``floor_var`` (per variance; for a full covariance the
    floor is added to the eigenvalues that fall below it).

    Args:
        thetas: ``(n_runs, n_samples, n_params)``.
        weights: ``(n_runs, n_samples)``.
        new_mean: ``(n_runs, n_params)``.
        old_cov: ``(n_runs, n_params)`` or ``(n_runs, n_params, n_params)``.
        rate: Low-pass rate in (0, 1].
        floor_var: Smallest variance allowed.
    """
    diff = thetas - new_mean[:, None, :]
    if old_cov.ndim == 2:
        new = np.einsum("rm,rmp->rp", weights, diff * diff)
        cov = (1 - rate) * old_cov + rate * new
        return np.maximum(cov, floor_var)
    new = np.einsum("rm,rmi,rmj->rij", weights, diff, diff)
    cov = (1 - rate) * old_cov + rate * new
    vals, vecs = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    vals = np.maximum(vals, floor_var)
    return np.einsum("rij,rj,rkj->rik", vecs, vals, vecs)


def tell(config: SearchConfig, dist: Gaussian, thetas: FloatArray, costs: FloatArray) -> Gaussian:
    """One policy-search update from evaluated samples; returns the new distribution.

    Args:
        config: Which method and its parameters.
        dist: The distribution the samples were drawn around (its covariance is the base).
        thetas: ``(n_runs, n_samples, n_params)`` executed parameter vectors.
        costs: ``(n_runs, n_samples)`` episode costs (lower is better).

    Raises:
        ValueError: On mismatched shapes or non-finite costs.
    """
    if thetas.shape[:2] != costs.shape or thetas.shape[0] != dist.mean.shape[0]:
        raise ValueError(
            f"thetas {thetas.shape} and costs {costs.shape} must share (n_runs, n_samples) "
            f"with n_runs = {dist.mean.shape[0]}"
        )
    if not np.all(np.isfinite(costs)):
        raise ValueError("costs must be finite")
    weights = weights_for(config, costs)
    mean = weighted_mean(thetas, weights)
    if config.method == "pibb":
        return replace(dist, mean=mean, cov=decayed(dist, config.decay))
    floor_var = (config.floor * config.sigma0) ** 2
    cov = adapted(thetas, weights, mean, dist.cov, rate=config.adapt_rate, floor_var=floor_var)
    return Gaussian(mean, cov)
