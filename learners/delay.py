"""A person's reaction-delay distribution from a short calibration, and the credit it implies.

The calibration (the study's practice or a free session) is a *simple visual reaction-time task*:
after an unpredictable foreperiod a marker jumps across a line and the person presses Space as
soon as they see it. A marker that glides towards the line at a constant speed would measure
coincidence timing instead (people learn to press *at* the crossing, delays near 0), so the
stimulus onset is a step, not a ramp. Each trial gives one delay = key press time minus the time
the stimulus was first drawn, both on the browser's clock.

Estimator (robust, two passes; every constant below is cited):

1. Trials without a press, and delays outside ``[ANTICIPATION_S, LAPSE_S]``, are discarded: a
   visual simple reaction faster than 100 ms is an anticipation, not a reaction (Luce 1986,
   *Response Times*, ch. 6; Whelan 2008, "Effective analysis of reaction time data", Psychol.
   Rec. 58:475), and one slower than 1 s is a lapse of attention (Whelan 2008 uses 1-2 s
   cut-offs for simple RT; we take the tight end because the task is a single key).
2. Median and scaled median absolute deviation (MAD x 1.4826, a consistent estimator of the
   standard deviation for normal data; Rousseeuw & Croux 1993, JASA 88:1273) of the rest; then
   delays farther than ``OUTLIER_MADS`` = 3 scaled MADs from the median are discarded ("very
   conservative" in Leys et al. 2013, "Detecting outliers: do not use standard deviation around
   the mean, use absolute deviation around the median", J. Exp. Soc. Psychol. 49:764) and the
   median and scaled MAD of the kept delays are the estimate.

Credit: the delay pdf is a normal N(median, max(spread, MIN_SPREAD_S)) integrated over each
control step (:meth:`CreditAssigner.from_cdf`, exact) and truncated at median + 3 sd (99.87 % of its
mass), in place of the paper's uniform 0.2-0.6 s window (Knox & Stone 2009; paper Sect. 2.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from coachlab.learners.credit import CreditAssigner
from coachlab.sims.base import DT, FloatArray

#: Faster than this is an anticipation [s] (Luce 1986; Whelan 2008).
ANTICIPATION_S = 0.1
#: Slower than this (or no press) is a lapse [s] (Whelan 2008, tight end of its 1-2 s range).
LAPSE_S = 1.0
#: MAD -> standard deviation for normal data (Rousseeuw & Croux 1993).
MAD_TO_SD = 1.4826
#: Outlier threshold in scaled MADs (Leys et al. 2013: 3 is "very conservative").
OUTLIER_MADS = 3.0
#: Floor of the spread in outlier rejection and credit [s]: one control step at 50 Hz. A person
#: whose delays all fall within one step still gets credit over a few steps (and the outlier test
#: does not reject a delay 1 ms off a zero-MAD median).
MIN_SPREAD_S = DT
#: The credit window reaches this many standard deviations past the median.
CREDIT_SDS = 3.0
#: Fewest usable trials for an estimate that sessions may use.
MIN_USED = 5

Verdict = Literal["used", "anticipation", "miss", "outlier"]


@dataclass(frozen=True)
class DelayEstimate:
    """A person's reaction delay as estimated from calibration trials.

    Attributes:
        median_s: Median delay of the used trials [s] (NaN if none).
        spread_s: Scaled MAD of the used trials [s], an estimate of the standard deviation.
        verdicts: Per trial, in order: used, anticipation (too fast), miss (no press or a
            lapse), outlier (> 3 scaled MADs from the first-pass median).
    """

    median_s: float
    spread_s: float
    verdicts: tuple[Verdict, ...]

    @property
    def n_used(self) -> int:
        """Trials the estimate rests on."""
        return self.verdicts.count("used")

    @property
    def is_usable(self) -> bool:
        """At least :data:`MIN_USED` trials were used."""
        return self.n_used >= MIN_USED

    def count(self, verdict: Verdict) -> int:
        """How many trials got ``verdict``."""
        return self.verdicts.count(verdict)


def _median_mad(x: FloatArray) -> tuple[float, float]:
    median = float(np.median(x))
    return median, MAD_TO_SD * float(np.median(np.abs(x - median)))


def estimate_delay(delays_s: FloatArray) -> DelayEstimate:
    """Robust median and spread of reaction delays (see the module docstring for the method).

    Args:
        delays_s: ``(n_trials,)`` delay of each trial [s]; NaN where the person did not press.

    Returns:
        The estimate; ``median_s`` and ``spread_s`` are NaN when no trial is usable.
    """
    d = np.asarray(delays_s, float)
    if d.ndim != 1:
        raise ValueError(f"delays must be 1-D, got shape {d.shape}")
    verdicts: list[Verdict] = []
    for x in d:
        if not math.isfinite(x) or x > LAPSE_S:
            verdicts.append("miss")
        elif x < ANTICIPATION_S:
            verdicts.append("anticipation")
        else:
            verdicts.append("used")
    valid = np.array([v == "used" for v in verdicts])
    if not valid.any():
        return DelayEstimate(math.nan, math.nan, tuple(verdicts))
    median, spread = _median_mad(d[valid])
    limit = OUTLIER_MADS * max(spread, MIN_SPREAD_S)
    for i in np.flatnonzero(valid):
        if abs(d[i] - median) > limit:
            verdicts[i] = "outlier"
    kept = np.array([v == "used" for v in verdicts])
    median, spread = _median_mad(d[kept])
    return DelayEstimate(median, spread, tuple(verdicts))


def credit_for_delay(median_s: float, spread_s: float, dt: float = DT) -> CreditAssigner:
    """Credit weights over past steps for a normal delay N(median, max(spread, MIN_SPREAD_S)).

    Args:
        median_s: Centre of the delay distribution [s].
        spread_s: Its standard deviation [s] (floored at :data:`MIN_SPREAD_S`).
        dt: Control step [s].

    Returns:
        Weights ``c_k`` for k = 0 ... round((median + 3 sd) / dt), each the normal's mass on
        step k's bin (the part below 0 s dropped), normalised to sum to 1.

    Raises:
        ValueError: Unless ``median_s`` is finite and positive and ``spread_s`` finite and >= 0.
    """
    if not (math.isfinite(median_s) and median_s > 0):
        raise ValueError(f"median delay must be a positive number of seconds, got {median_s}")
    if not (math.isfinite(spread_s) and spread_s >= 0):
        raise ValueError(f"delay spread must be >= 0 s, got {spread_s}")
    sd = max(spread_s, MIN_SPREAD_S)

    def cdf(t: float) -> float:
        return 0.5 * (1.0 + math.erf((t - median_s) / (sd * math.sqrt(2.0))))

    return CreditAssigner.from_cdf(cdf, median_s + CREDIT_SDS * sd, dt)
