"""COACH update rule (paper Algorithm 3) on hand-computed numbers."""

import numpy as np
import pytest

from coachlab.learners.coach import Coach, CoachConfig, StepAdaptation, adapted
from coachlab.learners.credit import CreditAssigner

LOW, HIGH = np.array([-10.0]), np.array([10.0])


def make(n_runs=1, n_features=2, credit=None, normalised=False):
    cfg = CoachConfig(
        beta=0.3, credit=credit or CreditAssigner.immediate(), normalised_model=normalised
    )
    return Coach(cfg, np.zeros((n_runs, n_features, 1)), LOW, HIGH)


def test_first_correction_matches_algorithm_3_by_hand():
    coach = make()
    coach.observe(np.array([[1.0, 0.0]]))
    coach.correct(np.array([[1.0]]))
    # psi = 0 + 0.3 (1 - 0) f = [0.3, 0];  alpha = |f.psi| = 0.3;  theta += 0.3 * 1 * e(=10) * f
    np.testing.assert_allclose(coach.psi[0, :, 0], [0.3, 0.0])
    np.testing.assert_allclose(coach.theta[0, :, 0], [3.0, 0.0])


def test_second_correction_uses_updated_human_model():
    coach = make()
    f = np.array([[0.5, 0.5]])
    coach.observe(f)
    coach.correct(np.array([[1.0]]))
    # psi1 = 0.3 * f = [.15, .15]; H1 = f.psi1 = .15 -> alpha = .15; theta1 = .15*10*f = [.75, .75]
    np.testing.assert_allclose(coach.theta[0, :, 0], [0.75, 0.75])
    coach.observe(f)
    coach.correct(np.array([[1.0]]))
    # H = .15; psi2 = psi1 + .3 (1 - .15) f = [.2775, .2775]; alpha = .2775; theta += 2.775 f
    np.testing.assert_allclose(coach.psi[0, :, 0], [0.2775, 0.2775])
    np.testing.assert_allclose(coach.theta[0, :, 0], [0.75 + 1.3875, 0.75 + 1.3875])


def test_zero_feedback_changes_nothing_and_rows_are_independent():
    coach = make(n_runs=2)
    coach.observe(np.array([[1.0, 0.0], [0.0, 1.0]]))
    coach.correct(np.array([[0.0], [-1.0]]))
    np.testing.assert_allclose(coach.theta[0], 0.0)
    np.testing.assert_allclose(coach.theta[1, :, 0], [0.0, -3.0])
    assert coach.n_corrections.tolist() == [0, 1]


def test_delayed_credit_goes_to_past_features():
    coach = make(credit=CreditAssigner((0.0, 1.0)))
    coach.observe(np.array([[1.0, 0.0]]))  # what the person saw
    coach.observe(np.array([[0.0, 1.0]]))  # when the key arrives
    coach.correct(np.array([[1.0]]))
    assert coach.theta[0, 0, 0] > 0 and coach.theta[0, 1, 0] == 0


def test_error_magnitude_defaults_to_half_range_and_validates():
    assert CoachConfig().errors(LOW, HIGH).tolist() == [10.0]
    assert CoachConfig(error_magnitude=(2.0,)).errors(LOW, HIGH).tolist() == [2.0]
    with pytest.raises(ValueError):
        CoachConfig(beta=0.0)
    with pytest.raises(ValueError):
        CoachConfig(error_magnitude=(-1.0,))


def test_human_model_saturates_at_one():
    coach = make()
    for _ in range(200):
        coach.observe(np.array([[1.0, 0.0]]))
        coach.correct(np.array([[1.0]]))
    h_model = coach.psi[0, 0, 0]
    assert h_model == pytest.approx(1.0, abs=1e-6)


def test_normalised_human_model_moves_beta_of_the_way_by_hand():
    coach = make(normalised=True)
    f = np.array([[0.5, 0.5]])  # |f|^2 = 0.5
    coach.observe(f)
    coach.correct(np.array([[1.0]]))
    # psi = 0.3 (1 - 0) f / 0.5 = [.3, .3]; H = f.psi = .3 (= beta); theta = .3*10*f = [1.5, 1.5]
    np.testing.assert_allclose(coach.psi[0, :, 0], [0.3, 0.3])
    np.testing.assert_allclose(coach.theta[0, :, 0], [1.5, 1.5])
    coach.observe(f)
    coach.correct(np.array([[1.0]]))
    # psi += 0.3 (1 - .3) f / .5 = [.21, .21] -> [.51, .51]; H = .51; theta += .51*10*f = 2.55
    np.testing.assert_allclose(coach.psi[0, :, 0], [0.51, 0.51])
    np.testing.assert_allclose(coach.theta[0, :, 0], [4.05, 4.05])
    # The paper's step on the same features (test above): H only .15 after the first press.


def test_normalised_model_ignores_a_correction_without_credited_features():
    coach = make(credit=CreditAssigner((0.0, 1.0)), normalised=True)
    coach.observe(np.array([[1.0, 0.0]]))  # the credited step (one back) is still empty
    coach.correct(np.array([[1.0]]))
    assert np.all(coach.psi == 0.0) and np.all(coach.theta == 0.0)


def test_set_credit_keeps_the_latest_steps_of_the_history():
    eye = np.eye(4)
    coach = Coach(
        CoachConfig(credit=CreditAssigner((0.0, 0.5, 0.5))),
        np.zeros((1, 4, 1)),
        np.array([-1.0]),
        np.array([1.0]),
    )
    for f in eye[:3]:  # steps with features e0, e1, e2 (e2 is the current step)
        coach.observe(f[None])
    # Shorter ring: all credit one step back -> e1.
    coach.set_credit(CreditAssigner((0.0, 1.0)))
    np.testing.assert_array_equal(coach.credited(np.array([0])), eye[1][None])
    # Longer ring (only e1, e2 survived the 2-tap ring): two steps back is a fresh zero slot.
    coach.set_credit(CreditAssigner((0.0, 0.0, 1.0, 0.0, 0.0)))
    np.testing.assert_array_equal(coach.credited(np.array([0])), np.zeros((1, 4)))
    coach.observe(eye[3][None])  # now e1, e2, e3: two steps back is e1
    np.testing.assert_array_equal(coach.credited(np.array([0])), eye[1][None])
    assert coach.history.shape == (1, 5, 4) and coach.credit_weights.tolist()[2] == 1.0


# --- Rprop-style step adaptation (CoachConfig.step_adaptation; Riedmiller & Braun 1993) -------

#: Rprop's own constants (eta+ = 1.2, eta- = 0.5), a floor of 0.05 and the last sign as memory.
RPROP = StepAdaptation(up=1.2, down=0.5, floor=0.05, memory=1.0)


@pytest.mark.parametrize(
    "gain,sign,share,h,expected",
    [
        (0.5, 0.0, 1.0, 1.0, (0.5, 1.0)),  # no memory yet: g kept, s = h
        (1.0, 1.0, 1.0, -1.0, (0.5, -1.0)),  # opposes: g x 0.5
        (0.5, -1.0, 0.5, -1.0, (0.55, -1.0)),  # agrees at half share: g x (1 + 0.5 * 0.2)
        (1.0, 1.0, 0.25, -1.0, (0.875, 0.5)),  # opposes at share 1/4: x (1 - 0.25 * 0.5)
        (0.06, 1.0, 1.0, -1.0, (0.05, -1.0)),  # 0.03 is below the floor 0.05
        (0.9, 1.0, 1.0, 1.0, (1.0, 1.0)),  # 1.08 is above the paper's step
        (0.7, 0.3, 1.0, 0.0, (0.7, 0.3)),  # no correction: nothing changes
    ],
)
def test_step_factor_rule_by_hand(gain, sign, share, h, expected):
    rule = RPROP
    got = adapted(rule.up, rule.down, rule.floor, rule.memory, gain, sign, share, h)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)


def test_opposing_correction_takes_a_smaller_step_by_hand():
    cfg = CoachConfig(beta=0.3, credit=CreditAssigner.immediate(), step_adaptation=RPROP)
    coach = Coach(cfg, np.zeros((1, 2, 1)), LOW, HIGH)
    f = np.array([[0.75, 0.25]])
    coach.observe(f)
    coach.correct(np.array([[1.0]]))
    # psi = .3 f = [.225, .075]; alpha = f.psi = .1875; no sign memory yet, so g = 1:
    # theta = .1875 * 10 * f = [1.40625, .46875]; shares f / max f = [1, 1/3] -> s = [1, 1/3].
    np.testing.assert_allclose(coach.theta[0, :, 0], [1.40625, 0.46875])
    np.testing.assert_allclose(coach.sign[0, :, 0], [1.0, 1.0 / 3.0])
    coach.observe(f)
    coach.correct(np.array([[-1.0]]))
    # H = .1875; psi += .3 (-1 - .1875) f -> psi = [-.0421875, -.0140625]; alpha = .03515625.
    # Both weights oppose their memory: g = [1 - 0.5, 1 - 0.5 / 3] = [.5, 5/6];
    # theta += -.3515625 * [.75 * .5, .25 * 5/6] = [-.1318359375, -.0732421875].
    np.testing.assert_allclose(coach.gain[0, :, 0], [0.5, 5.0 / 6.0])
    np.testing.assert_allclose(coach.theta[0, :, 0], [1.2744140625, 0.3955078125])


def test_without_step_adaptation_the_step_is_the_papers():
    coach = make()
    f = np.array([[0.75, 0.25]])
    for h in (1.0, -1.0):
        coach.observe(f)
        coach.correct(np.array([[h]]))
    # As above with g = 1: theta = [1.40625, .46875] - .3515625 f.
    np.testing.assert_allclose(coach.theta[0, :, 0], [1.40625 - 0.263671875, 0.46875 - 0.087890625])
    np.testing.assert_array_equal(coach.gain, 1.0)


def test_sign_memory_averages_at_the_default_rate():
    rule = StepAdaptation()  # up 1.5, down 0.5, floor 0.1, memory 0.01
    # s = -0.3, h = +1 at full share: opposes -> g = 0.8 x 0.5 = 0.4; s moves a hundredth of the
    # way: -0.3 + 0.01 (1 + 0.3) = -0.287.
    got = adapted(rule.up, rule.down, rule.floor, rule.memory, 0.8, -0.3, 1.0, 1.0)
    np.testing.assert_allclose(got, (0.4, -0.287), rtol=0, atol=1e-15)


def test_sign_memory_of_the_sessions_before_step_memory():
    rule = StepAdaptation(memory=0.1)  # up 1.5, down 0.5, floor 0.1
    # s = -0.3 (a run of minus presses), h = +1 at full share: opposes -> g = 0.8 x 0.5 = 0.4;
    # s moves a tenth of the way: -0.3 + 0.1 (1 + 0.3) = -0.17.
    got = adapted(rule.up, rule.down, rule.floor, rule.memory, 0.8, -0.3, 1.0, 1.0)
    np.testing.assert_allclose(got, (0.4, -0.17), rtol=0, atol=1e-15)
    # s = 0.05 agrees with h = +1 at half share: g = 0.4 (1 + 0.5 x 0.5) = 0.5;
    # s = 0.05 + 0.05 x 0.95 = 0.0975.
    got = adapted(rule.up, rule.down, rule.floor, rule.memory, 0.4, 0.05, 0.5, 1.0)
    np.testing.assert_allclose(got, (0.5, 0.0975), rtol=0, atol=1e-15)
    # The floor: 0.15 x 0.5 = 0.075 < 0.1.
    got = adapted(rule.up, rule.down, rule.floor, rule.memory, 0.15, 1.0, 1.0, -1.0)
    np.testing.assert_allclose(got, (0.1, 0.8), rtol=0, atol=1e-15)


def test_step_adaptation_constants_are_checked():
    with pytest.raises(ValueError):
        StepAdaptation(up=0.9)
    with pytest.raises(ValueError):
        StepAdaptation(down=0.0)
    with pytest.raises(ValueError):
        StepAdaptation(floor=1.5)
    with pytest.raises(ValueError):
        StepAdaptation(memory=0.0)
