"""The COACH+PS hybrids of the paper (Sect. 3): Sequential, and Simultaneous (Algorithm 4).

Their configuration lives here; their rule (which parameter vector the next rollout runs with
and when the policy-search update happens) is :mod:`coachlab.learners.agent`, the protocol of
all six agents. Who gives the corrections during a rollout (a simulated teacher or a person's
browser) is not their concern: they only see the parameter vector a rollout started with and
the one it ended with.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from coachlab.learners.search import SearchConfig


@dataclass(frozen=True)
class SequentialConfig:
    """Sequential COACH+PS: COACH first, then PS from the COACH result (paper Sect. 3.1)."""

    n_coach_episodes: int = 50
    """Episodes taught with COACH before PS takes over (paper: 50 simulated, 30 real users)."""
    sigma_fraction: float = 0.01
    """PS-phase exploration std as a fraction of the search sigma0 (measured on cart-pole, 20 runs:
    30 N wrecks a taught policy; 0.3 N keeps the executed cost best, -4064 vs -3712 at 1 N)."""
    sigma0: float | None = None
    """Absolute PS-phase exploration std [action units]; overrides sigma_fraction."""

    def __post_init__(self) -> None:
        if self.n_coach_episodes < 0:
            raise ValueError(f"n_coach_episodes must be >= 0, got {self.n_coach_episodes}")
        if not 0 < self.sigma_fraction <= 1:
            raise ValueError(f"sigma_fraction must be in (0, 1], got {self.sigma_fraction}")
        if self.sigma0 is not None and self.sigma0 <= 0:
            raise ValueError(f"sigma0 must be positive, got {self.sigma0}")

    def phase_sigma0(self, search_sigma0: float) -> float:
        """Exploration std of the PS phase [action units]."""
        return self.sigma0 if self.sigma0 is not None else self.sigma_fraction * search_sigma0

    def search(self, base: SearchConfig) -> SearchConfig:
        """The search config of the PS phase, from the one that explores from scratch."""
        return replace(base, sigma0=self.phase_sigma0(base.sigma0))


@dataclass(frozen=True)
class SimultaneousConfig:
    """Simultaneous COACH+PS (paper Alg. 4) parameters beyond the search config."""

    floor: float = 0.01
    """Std floor as a fraction of sigma0. Eq. 6 then tracks the spread of COACH's corrected
    theta' (measured on cart-pole: with floor 0.01 the executed cost stays near COACH's after the
    advice stops; with the pure-PS floor of 1.0 uncorrected rollouts explore with sigma0 = 30 N
    and the executed cost collapses from -4745 to -849)."""

    def __post_init__(self) -> None:
        if not 0 <= self.floor <= 1:
            raise ValueError(f"floor must be in [0, 1], got {self.floor}")

    def search(self, base: SearchConfig) -> SearchConfig:
        """The search config the hybrid updates with."""
        return replace(base, floor=self.floor)
