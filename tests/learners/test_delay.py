"""The reaction-delay estimator and the credit it implies, against numbers computed by hand."""

import math

import numpy as np
import pytest

from coachlab.learners.credit import CreditAssigner
from coachlab.learners.delay import credit_for_delay, estimate_delay
from coachlab.teaching.session_config import SessionConfig


def _phi(z: float) -> float:
    return 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))


def test_estimator_by_hand():
    delays = [0.25, 0.27, 0.22, 0.31, 0.24, 0.05, math.nan, 1.4, 0.26, 0.90, 0.28, 0.23]
    est = estimate_delay(np.array(delays))
    # Pass 1 on the 9 delays in [0.1, 1.0] s: median 0.26, |dev| median 0.02 -> scaled
    # 0.02 * 1.4826 = 0.029652; limit 3 * 0.029652 = 0.088956; 0.90 (dev 0.64) is an outlier.
    assert est.verdicts == (
        "used", "used", "used", "used", "used", "anticipation", "miss", "miss", "used",
        "outlier", "used", "used",
    )  # fmt: skip
    # Pass 2 on 0.22 0.23 0.24 0.25 0.26 0.27 0.28 0.31: median (0.25 + 0.26) / 2 = 0.255;
    # |dev| 0.035 0.025 0.015 0.005 0.005 0.015 0.025 0.055 -> median 0.02 -> 0.029652.
    assert est.median_s == pytest.approx(0.255, abs=1e-12)
    assert est.spread_s == pytest.approx(0.029652, abs=1e-9)
    assert est.n_used == 8 and est.is_usable
    assert (est.count("anticipation"), est.count("miss"), est.count("outlier")) == (1, 2, 1)


def test_estimator_without_usable_trials():
    est = estimate_delay(np.array([math.nan, 0.02, 3.0]))
    assert math.isnan(est.median_s) and math.isnan(est.spread_s)
    assert est.verdicts == ("miss", "anticipation", "miss") and not est.is_usable


def test_identical_delays_are_not_outliers_of_each_other():
    # MAD 0: the outlier limit is 3 x the 20 ms floor = 60 ms, so 0.25 stays and 0.40 goes.
    est = estimate_delay(np.array([0.24, 0.24, 0.24, 0.24, 0.25, 0.40]))
    assert est.verdicts[-1] == "outlier" and est.verdicts[4] == "used"
    assert est.median_s == pytest.approx(0.24) and est.spread_s == 0.0


def test_credit_weights_by_hand():
    # N(0.3, 0.04) at dt = 0.02: taps 0 ... round((0.3 + 3 * 0.04) / 0.02) = 21.
    c = credit_for_delay(0.3, 0.04, 0.02)
    assert c.n_taps == 22
    z_norm = _phi((21.5 * 0.02 - 0.3) / 0.04) - _phi(-0.3 / 0.04)
    expected = [
        (_phi(((k + 0.5) * 0.02 - 0.3) / 0.04) - _phi((max(0.0, (k - 0.5) * 0.02) - 0.3) / 0.04))
        / z_norm
        for k in range(22)
    ]
    np.testing.assert_allclose(c.weights, expected, atol=1e-6)
    # The peak tap, from a normal table: (Phi(0.25) - Phi(-0.25)) / Phi(3.25) = 0.19741 / 0.99942.
    assert c.weights[15] == pytest.approx(0.19753, abs=2e-5)
    assert int(np.argmax(c.weights)) == 15
    assert c.weights[14] == pytest.approx(c.weights[16], abs=1e-9)


def test_credit_spread_is_floored_at_one_step():
    # spread 5 ms -> sd 20 ms; N(0.24, 0.02): taps 0 ... 15; the peak tap 12 holds
    # (Phi(0.5) - Phi(-0.5)) / Phi(3.5) = 0.382925 / 0.999767 = 0.383014.
    c = credit_for_delay(0.24, 0.005, 0.02)
    assert c.n_taps == 16
    assert c.weights[12] == pytest.approx(0.383014, abs=2e-6)


def test_session_config_uses_the_calibrated_delay_only_when_given():
    default = SessionConfig().credit(0.02)
    assert default == CreditAssigner.uniform(0.2, 0.6, 0.02)
    calibrated = SessionConfig(delay_median=0.3, delay_spread=0.04).credit(0.02)
    assert calibrated == credit_for_delay(0.3, 0.04, 0.02)
    with pytest.raises(ValueError):
        SessionConfig(delay_median=0.3)
    with pytest.raises(ValueError):
        SessionConfig(delay_median=0.3, delay_spread=0.04, immediate_credit=True)
    with pytest.raises(ValueError):
        SessionConfig(delay_median=-0.1, delay_spread=0.04)


def test_calibrated_window_scales_with_the_session_speed():
    # 0.3 s +- 0.01 s of wall time at speed 4 is N(1.2, 0.04) s of simulated time; at dt 0.02
    # its taps run 0 ... round((1.2 + 3 * 0.04) / 0.02) = 66, and the peak tap 60 holds
    # (Phi(0.25) - Phi(-0.25)) / Phi(3.25) = 0.19741 / 0.99942 = 0.19753 (normal table).
    config = SessionConfig(delay_median=0.3, delay_spread=0.01)
    fast = config.credit(0.02, speed=4.0)
    assert fast.n_taps == 67
    assert int(np.argmax(fast.weights)) == 60
    assert fast.weights[60] == pytest.approx(0.19753, abs=2e-5)
    assert fast.weights[59] == pytest.approx(fast.weights[61], abs=1e-9)
    # At speed 0.25: N(0.075, 0.0025) s, sd floored at one step (0.02 s); taps 0 ... round(6.75)
    # = 7; tap 4 covers [0.07, 0.09] s = [-0.25, +0.75] sd: Phi(0.75) - Phi(-0.25) = 0.77337 -
    # 0.40129 = 0.37208, over the mass on [0, 0.15] s, Phi(3.75) - Phi(-3.75) = 0.99982.
    slow = config.credit(0.02, speed=0.25)
    assert slow.n_taps == 8
    assert int(np.argmax(slow.weights)) == 4
    assert slow.weights[4] == pytest.approx(0.37215, abs=2e-5)
    # Speed 1 is the calibrated window itself. The uniform window is a reaction time too:
    # 0.2-0.6 s at speed 4 is steps 40 ... 120; stored sessions (credit_wall_clock off) keep
    # steps 10 ... 30.
    assert config.credit(0.02, speed=1.0) == config.credit(0.02)
    assert SessionConfig().credit(0.02, speed=4.0).n_taps == 121
    assert SessionConfig(credit_wall_clock=False).credit(0.02, speed=4.0).n_taps == 31
