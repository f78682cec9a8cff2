"""TeachingSession: keys -> h -> policy change, teleop, pause, reset, hybrids, replay."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from coachlab.learners.coach import StepAdaptation
from coachlab.teaching.events import (
    Control,
    ControlLogged,
    EpisodeEnded,
    ErrorRaised,
    FeedbackLogged,
    KeyDown,
    KeyUp,
    PublishState,
    SessionFinished,
    Tick,
)
from coachlab.teaching.keymaps import AxisKeyMap, JointKeyMap, keymap_for
from coachlab.teaching.session import LoggedInput, SessionConfig, TeachingSession, replay

# Near-optimal LQR gains on the cart-pole's Euler linearisation (DESIGN.md): u = -K s.
LQR_K = np.array([-0.91, -2.13, -30.6, -7.84])


def ticks(session: TeachingSession, n: int) -> list:
    out = []
    for _ in range(n):
        out.extend(session.handle(Tick()))
    return out


def of_type(effects, cls):
    return [e for e in effects if isinstance(e, cls)]


def test_key_gives_correction_that_changes_the_policy_in_the_next_tick():
    s = TeachingSession(SessionConfig(seed=1))
    ticks(s, 40)  # fill the 0.2-0.6 s credit window
    theta0 = s.theta
    before = s.policy_action()
    [logged] = s.handle(KeyDown("ArrowRight", client_time=12.5, frame_id=39, server_time=100.0))
    assert isinstance(logged, FeedbackLogged)
    assert logged.h == (1.0,) and logged.is_applied and logged.reason is None
    assert logged.frame_id == 40 and logged.seen_frame_id == 39 and logged.client_time == 12.5
    assert np.array_equal(s.theta, theta0), "a correction acts in the next step, not at arrival"
    [pub] = of_type(s.handle(Tick()), PublishState)
    assert pub.frame.h == (1.0,) and pub.frame.n_applied == 1
    assert np.sum(s.theta - theta0) > 0, "h = +1 must raise the force weights"
    assert s.policy_action()[0] > before[0] or before[0] >= 10.0


def test_left_lowers_the_force():
    s = TeachingSession(SessionConfig(seed=1))
    ticks(s, 40)
    theta0 = s.theta
    s.handle(KeyDown("ArrowLeft"))
    ticks(s, 1)
    assert np.sum(s.theta - theta0) < 0


def test_held_key_repeat_is_suppressed_and_logged():
    s = TeachingSession(SessionConfig(seed=1))
    ticks(s, 40)
    s.handle(KeyDown("ArrowRight"))
    [again] = s.handle(KeyDown("ArrowRight"))
    assert not again.is_applied and again.reason == "repeat"
    ticks(s, 1)
    assert s.frame().n_corrections == 1
    [up] = s.handle(KeyUp("ArrowRight"))
    assert up.kind == "up" and up.is_applied


def test_unknown_key_is_an_error_and_changes_nothing():
    s = TeachingSession(SessionConfig())
    [err] = s.handle(KeyDown("KeyQ"))
    assert isinstance(err, ErrorRaised) and err.code == "unknown_key"
    assert s.frame().held == ()


def test_pause_stops_time_and_refuses_corrections():
    s = TeachingSession(SessionConfig(seed=2))
    ticks(s, 10)
    effects = s.handle(Control("pause"))
    assert of_type(effects, ControlLogged)[0].action == "pause"
    assert of_type(effects, PublishState)[0].frame.is_paused
    state = s.state
    assert ticks(s, 20) == []
    assert np.array_equal(s.state, state) and s.frame_id == 10
    [fb] = s.handle(KeyDown("ArrowRight"))
    assert not fb.is_applied and fb.reason == "paused"
    s.handle(Control("resume"))
    ticks(s, 1)
    assert s.frame_id == 11


def test_speed_changes_steps_per_tick():
    s = TeachingSession(SessionConfig(seed=2))
    s.handle(Control("speed", 4))
    ticks(s, 5)
    assert s.frame_id == 20
    s.handle(Control("speed", 0.25))
    ticks(s, 8)
    assert s.frame_id == 22
    [err] = s.handle(Control("speed", 10))
    assert isinstance(err, ErrorRaised) and err.code == "bad_value"


def test_reset_restarts_the_episode_and_undoes_its_corrections():
    s = TeachingSession(SessionConfig(seed=3))
    ticks(s, 40)
    theta0 = s.theta
    s.handle(KeyDown("ArrowRight"))
    ticks(s, 5)
    assert not np.array_equal(s.theta, theta0)
    effects = s.handle(Control("reset"))
    assert of_type(effects, ControlLogged) and not of_type(effects, EpisodeEnded)
    assert s.step == 0 and s.i_episode == 0
    assert np.array_equal(s.theta, theta0)
    assert s.frame().n_corrections == 0


def test_end_episode_counts_and_is_logged():
    s = TeachingSession(SessionConfig(seed=3))
    ticks(s, 30)
    effects = s.handle(Control("end_episode"))
    [ended] = of_type(effects, EpisodeEnded)
    assert ended.reason == "ended" and ended.n_steps == 30 and ended.i_episode == 0
    assert ended.theta.shape == (256, 1)
    assert s.i_episode == 1 and s.step == 0 and s.costs == [ended.cost]


def test_teleop_keys_drive_the_actuator_and_leave_the_policy_alone():
    s = TeachingSession(SessionConfig(mode="teleop", seed=4))
    ticks(s, 3)
    s.handle(KeyDown("ArrowRight"))
    ticks(s, 1)
    assert s.frame().action == (10.0,)
    s.handle(KeyUp("ArrowRight"))
    s.handle(KeyDown("ArrowLeft"))
    ticks(s, 1)
    assert s.frame().action == (-10.0,)
    s.handle(KeyUp("ArrowLeft"))
    ticks(s, 1)
    assert s.frame().action == (0.0,)
    assert not np.any(s.theta), "tele-operation must not teach"


def test_mode_switch_ends_the_episode():
    s = TeachingSession(SessionConfig(seed=4))
    ticks(s, 10)
    effects = s.handle(Control("mode", "teleop"))
    [ended] = of_type(effects, EpisodeEnded)
    assert ended.reason == "mode" and ended.mode == "teach"
    assert s.mode == "teleop"


def test_episode_ends_on_failure_with_the_paper_cost():
    s = TeachingSession(SessionConfig(seed=5))
    effects = ticks(s, 500)
    ended = of_type(effects, EpisodeEnded)
    assert ended, "an untaught cart-pole with start noise falls"
    first = ended[0]
    assert first.reason == "failed"
    # C = sum(|x| - 1): close to -n_steps for a pole that falls near the centre.
    assert -first.n_steps <= first.cost < -0.9 * first.n_steps


def test_max_episodes_finishes_the_session():
    s = TeachingSession(SessionConfig(seed=5, max_episodes=2, max_steps=20))
    effects = ticks(s, 60)
    assert len(of_type(effects, EpisodeEnded)) == 2
    assert of_type(effects, SessionFinished)
    assert s.is_finished and ticks(s, 5) == []


def lqr_teacher_session(config: SessionConfig, n_ticks: int, seed: int = 0) -> TeachingSession:
    """Drive a session with a simulated teacher through the same events a browser sends."""
    rng = np.random.default_rng(seed)
    s = TeachingSession(config)
    for _ in range(n_ticks):
        if rng.random() < 0.3:
            teacher = float(np.clip(-LQR_K @ s.state, -10, 10))
            diff = teacher - s.policy_action()[0]
            if abs(diff) > 0.5:
                key = "ArrowRight" if diff > 0 else "ArrowLeft"
                s.handle(KeyDown(key))
                s.handle(KeyUp(key))
        s.handle(Tick())
    return s


def test_simulated_teacher_through_events_teaches_coach():
    config = SessionConfig(seed=7, immediate_credit=True, max_steps=500)
    s = lqr_teacher_session(config, 3000)
    assert len(s.costs) >= 3
    # Untaught episodes last ~60 steps (cost ~ -55); taught ones balance for the whole horizon.
    assert min(s.costs[-2:]) < -400, s.costs


def test_simultaneous_runs_ps_updates_between_rollouts():
    config = SessionConfig(
        agent="simultaneous", seed=8, max_steps=30, n_samples=3, immediate_credit=True
    )
    s = TeachingSession(config)
    ticks(s, 30 * 7)
    assert s._agent.n_updates >= 2
    assert s.phase == "simultaneous"


def test_sequential_switches_to_policy_search_and_ignores_keys():
    config = SessionConfig(agent="sequential", seed=9, max_steps=20, n_coach_episodes=2)
    s = TeachingSession(config)
    ticks(s, 20 * 2)
    assert s.phase == "ps"
    [fb] = s.handle(KeyDown("ArrowRight"))
    assert not fb.is_applied and fb.reason == "ps_phase"
    theta_a = s.theta
    ticks(s, 20)
    assert not np.array_equal(theta_a, s.theta), "each PS rollout runs a fresh sample"


def test_sequential_refines_the_taught_policy_with_a_small_exploration():
    """The PS phase explores with SequentialConfig's fraction of sigma0 (0.3 N, not 30 N)."""
    config = SessionConfig(agent="sequential", seed=4, max_steps=20, n_coach_episodes=1)
    s = TeachingSession(config)
    ended = of_type(ticks(s, 20 * 3), EpisodeEnded)
    taught, sample_1, sample_2 = (np.asarray(e.theta) for e in ended)
    for sample in (sample_1, sample_2):
        std = float(np.std(sample - taught))
        assert 0.2 < std < 0.4, std


def test_robust_drops_a_harmful_teacher_and_then_ignores_his_keys():
    """A teacher pushing right at every tick topples the cart-pole sooner and sooner.

    The robust hybrid (learners/robust.py) teaches its first ``n_sure`` = 2 blocks of M = 10
    rollouts; its taught stream's costs then do not point down at all (the episodes got
    shorter: the least-squares slope of the cost is positive), so it gets no third block, and
    policy search has not run, so the 3rd block is the PS stream's: its rollouts start from the
    untaught start weights' distribution and take no correction (``ps_phase``, like
    Sequential's PS phase).
    """
    config = SessionConfig(agent="robust", seed=2, max_steps=200, n_samples=10)
    s = TeachingSession(config)
    phases, starts = [s.phase], [s.theta]  # of each episode, taken before it runs
    ended: list[EpisodeEnded] = []
    refused: list[FeedbackLogged] = []
    while len(ended) < 30:
        for e in s.handle(KeyDown("ArrowRight")):
            if isinstance(e, FeedbackLogged) and not e.is_applied:
                refused.append(e)
        s.handle(KeyUp("ArrowRight"))
        done = of_type(s.handle(Tick()), EpisodeEnded)
        if done:
            ended += done
            phases.append(s.phase)
            starts.append(s.theta)
    assert phases[:20] == ["simultaneous"] * 20 and phases[20:30] == ["ps"] * 10
    assert [e.phase for e in ended] == phases[:30]
    steps = [e.n_steps for e in ended]
    assert np.mean(steps[10:20]) < np.mean(steps[:10]), "the pushes made it worse"
    assert sum(e.n_feedback for e in ended[20:30]) == 0
    assert {e.reason for e in refused} == {"ps_phase"} and len(refused) >= sum(steps[20:30]) - 10
    for e, start in zip(ended[20:30], starts[20:30], strict=True):  # no correction moved them
        np.testing.assert_array_equal(e.theta, start)
    assert SessionConfig.from_dict(config.to_dict()).agent == "robust"


def recording(s):
    """A feed for session ``s`` and the inputs (as logged) and episode ends it records."""
    inputs: list[LoggedInput] = []
    ended: list[EpisodeEnded] = []

    def feed(event):
        for e in s.handle(event):
            if isinstance(e, FeedbackLogged | ControlLogged):
                inputs.append(LoggedInput(e.seq, e.frame_id, event))
            if isinstance(e, EpisodeEnded):
                ended.append(e)

    return feed, inputs, ended


def tap_randomly(feed, rng, n_ticks, p_tap, at=None):
    """Feed ``n_ticks`` ticks, each after a tap of a random arrow with probability ``p_tap``.

    ``at`` maps a tick index to events fed after that tick's tap and before the tick.
    """
    for i in range(n_ticks):
        if rng.random() < p_tap:
            key = "ArrowRight" if rng.random() < 0.5 else "ArrowLeft"
            feed(KeyDown(key))
            feed(KeyUp(key))
        for event in (at or {}).get(i, ()):
            feed(event)
        feed(Tick())


def test_replay_reproduces_costs_and_thetas_bit_for_bit():
    config = SessionConfig(agent="simultaneous", seed=11, max_steps=80, n_samples=3)
    s = TeachingSession(config)
    rng = np.random.default_rng(0)
    feed, inputs, ended = recording(s)

    paused_tap = [Control("pause"), KeyDown("ArrowLeft"), KeyUp("ArrowLeft"), Control("resume")]
    controls = {300: paused_tap, 500: [Control("speed", 2.0)], 700: [Control("reset")],
                900: [Control("mode", "teleop")], 1000: [Control("mode", "teach")]}  # fmt: skip
    tap_randomly(feed, rng, 1500, 0.1, controls)
    assert len(ended) > 10
    result = replay(config, inputs, len(ended))
    assert result.costs == tuple(e.cost for e in ended)
    assert all(np.array_equal(a, e.theta) for a, e in zip(result.thetas, ended, strict=True))


def test_config_round_trips_through_a_dict():
    config = SessionConfig(agent="sequential", error_magnitude=(5.0,), task_params={"x": 1.0})
    assert SessionConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="unknown"):
        SessionConfig.from_dict({"bogus": 1})


class _FakeSpec:
    def __init__(self, name, n_action):
        self.name, self.n_action = name, n_action


class _FakeTask:
    def __init__(self, name, n_action):
        self.spec = _FakeSpec(name, n_action)


def test_arm_keys_select_a_joint_and_give_its_sign():
    km = keymap_for(_FakeTask("arm", 3))
    assert isinstance(km, JointKeyMap)
    state = np.zeros(6)
    assert km.select("ArrowDown", 0) == 1 and km.select("ArrowUp", 0) == 2
    assert km.select("3", 0) == 2 and km.select("ArrowLeft", 0) is None
    assert km.correction("ArrowLeft", state, 1).tolist() == [0.0, -1.0, 0.0]
    assert km.correction("ArrowRight", state, 2).tolist() == [0.0, 0.0, 1.0]


def test_wedge_and_cartpole_use_left_right():
    for name in ("wedge", "cartpole"):
        km = keymap_for(_FakeTask(name, 1))
        assert isinstance(km, AxisKeyMap) and km.keys == ("ArrowLeft", "ArrowRight")


def test_pendulum_effector_rule():
    from coachlab.sims.registry import make

    try:
        task = make("pendulum")
    except ImportError:
        pytest.skip("pendulum task not available")
    km = keymap_for(task)
    down = np.array([0.0, 0.0])  # hanging: right pushes +, up is a dead point
    assert km.correction("ArrowRight", down, 0).tolist() == [1.0]
    assert km.correction("ArrowLeft", down, 0).tolist() == [-1.0]
    side = np.array([np.pi / 2, 0.0])  # weight to the side: up pushes +
    assert km.correction("ArrowUp", side, 0).tolist() == [1.0]
    assert km.correction("ArrowDown", side, 0).tolist() == [-1.0]


def test_a_state_dependent_key_is_read_in_the_state_the_person_saw():
    # Pendulum: right means h = sign(cos theta) ("push the weight right", DESIGN.md).
    s = TeachingSession(SessionConfig(task="pendulum", seed=0))
    s.handle(Tick())
    seen_id, seen = s.frame_id, np.array(s.frame().state)  # hanging: cos > 0, so right = +1
    assert np.cos(seen[0]) > 0
    s.handle(Tick())
    s._episode.rollout.states[0] = [2.5, 0.0]  # it swung past horizontal: cos < 0 now

    def h_of(session, frame_id):
        (logged,) = of_type(
            session.handle(KeyDown("ArrowRight", frame_id=frame_id)), FeedbackLogged
        )
        session.handle(KeyUp("ArrowRight"))
        return logged.h

    assert h_of(s, seen_id) == (1.0,)
    assert h_of(s, None) == (-1.0,)  # no frame id: the arrival state
    assert h_of(s, s.frame_id + 5) == (-1.0,)  # a frame not shown yet: the arrival state
    legacy = TeachingSession(SessionConfig(task="pendulum", seed=0, keys_at_seen_state=False))
    legacy.handle(Tick())
    legacy_id = legacy.frame_id
    legacy.handle(Tick())
    legacy._episode.rollout.states[0] = [2.5, 0.0]
    assert h_of(legacy, legacy_id) == (-1.0,)
    # Configs stored before the field existed replay with the arrival state (and paper step).
    old = SessionConfig.from_dict({"task": "pendulum"})
    assert not old.keys_at_seen_state and not old.normalised_model


def test_pendulum_features_wrap_at_the_top_and_stored_sessions_keep_the_plain_grid():
    # Just below the top (pi - 0.02) and just past it (wrapped: -pi + 0.02) are 0.04 rad apart.
    states = np.array([[np.pi - 0.02, 0.0], [-np.pi + 0.02, 0.0]])

    def theta_factors(config):
        session = TeachingSession(config)
        return session._grid.factors(session.task.observe(states))[0]

    wrapped = theta_factors(SessionConfig(task="pendulum", seed=0))
    # Periodic: 20 centres -pi + k 2 pi / 20; both states are 0.02 rad from the centre -pi = pi
    # (k = 0) and mirror each other about it (k <-> 20 - k).
    assert wrapped.argmax(axis=1).tolist() == [0, 0]
    np.testing.assert_allclose(wrapped[0], np.roll(wrapped[1][::-1], 1), rtol=1e-12)
    plain = theta_factors(SessionConfig(task="pendulum", seed=0, periodic_features=False))
    # Plain grid: centres linspace(-pi, pi, 20); the states sit at the two ends, width 2 pi / 19,
    # so they share nothing (the far end is 19 widths away: exp(-0.5 19^2) ~ 1e-79).
    assert plain.argmax(axis=1).tolist() == [19, 0]
    assert np.minimum(plain[0], plain[1]).sum() < 1e-15
    # Configs stored before the option existed replay with the plain grid.
    assert not SessionConfig.from_dict({"task": "pendulum"}).periodic_features
    assert SessionConfig.from_dict(SessionConfig(task="pendulum").to_dict()).periodic_features


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_speed_moves_a_calibrated_window_and_replays(backend):
    if backend == "numba":
        pytest.importorskip("numba")
    config = SessionConfig(seed=2, delay_median=0.3, delay_spread=0.01)
    s = TeachingSession(config, backend=backend)
    # N(0.3, 0.02 floor) s: taps 0 ... round(0.36 / 0.02) = 18, peak at 15 steps back, and
    # 128 zero taps of room to count it back from the shown frame (SHOWN_LAG_STEPS).
    assert s._coach.config.credit.n_taps == 19 + 128
    inputs = []

    def feed(event):
        inputs.append(LoggedInput(len(inputs), s.frame_id, event))
        return s.handle(event)

    ticks(s, 30)
    feed(KeyDown("ArrowRight"))
    feed(KeyUp("ArrowRight"))
    ticks(s, 5)
    feed(Control("speed", 4.0))
    # 0.3 s of wall time at speed 4: N(1.2, 0.04) s, taps 0 ... 66, peak 60 steps back.
    credit = s._coach.config.credit
    assert credit.n_taps == 67 + 128 and int(np.argmax(credit.weights)) == 60
    for _ in range(40):
        ticks(s, 1)
        if s.step % 3 == 0:
            feed(KeyDown("ArrowLeft"))
            feed(KeyUp("ArrowLeft"))
    feed(Control("end_episode"))
    stored = TeachingSession(SessionConfig.from_dict({"seed": 2}), backend=backend)
    stored.handle(Control("speed", 4.0))
    assert stored._coach.config.credit.n_taps == 31  # stored before: the window not scaled
    # Replayed with the other kernel: the same weights bit for bit (the speed is an input).
    other = "numpy" if backend == "numba" else "numba"
    again = TeachingSession(config, backend=other)
    for item in inputs:
        again.advance_to(item.frame_id)
        again.handle(item.event)
    np.testing.assert_array_equal(again.theta, s.theta)
    assert again.costs == s.costs and len(s.costs) >= 1


def _window(credit):
    """(first, last) step with credit and the number of taps."""
    nonzero = np.flatnonzero(credit.weights)
    return int(nonzero[0]), int(nonzero[-1]), credit.n_taps


def test_the_default_window_is_in_wall_clock_seconds_and_stored_sessions_keep_theirs():
    # 0.2-0.6 s of a person's time; dt = 0.02 s. Speed 1: steps 10 ... 30 back (21 taps, 1/21
    # each). Speed 4: 0.8-2.4 s simulated, steps 40 ... 120 (81 with credit, 1/81 each).
    # Speed 0.5: 0.1-0.3 s, steps 5 ... 15. Each with 128 zero taps of room for the shown frame.
    s = TeachingSession(SessionConfig(seed=1))
    assert _window(s._coach.config.credit) == (10, 30, 31 + 128)
    s.handle(Control("speed", 4.0))
    credit = s._coach.config.credit
    assert _window(credit) == (40, 120, 121 + 128)
    np.testing.assert_allclose(credit.weights[40:121], 1 / 81, rtol=1e-12)
    s.handle(Control("speed", 0.5))
    assert _window(s._coach.config.credit) == (5, 15, 16 + 128)
    # Immediate credit does not depend on the speed.
    now = TeachingSession(SessionConfig(seed=1, immediate_credit=True))
    now.handle(Control("speed", 4.0))
    assert now._coach.config.credit.weights == (1.0,) + (0.0,) * 128
    # A config stored before the option existed keeps 10 ... 30 at every speed, and replays
    # as it ran: the same inputs at speed 4 give its weights, not the new default's.
    old = {k: v for k, v in SessionConfig(seed=1).to_dict().items() if k != "credit_wall_clock"}
    stored = SessionConfig.from_dict(old)
    assert not stored.credit_wall_clock
    assert SessionConfig.from_dict(SessionConfig(seed=1).to_dict()).credit_wall_clock

    def taught(config):
        session, inputs = TeachingSession(config), []
        for event in (Control("speed", 4.0), *[KeyDown("ArrowRight"), KeyUp("ArrowRight")] * 3):
            session.advance_to(session.frame_id + 7)
            inputs.append(LoggedInput(len(inputs), session.frame_id, event))
            session.handle(event)
        assert _window(session._coach.config.credit)[:2] == (
            (10, 30) if not config.credit_wall_clock else (40, 120)
        )
        session.advance_to(session.frame_id + 5)
        return session, inputs

    ran, inputs = taught(SessionConfig(seed=1, credit_wall_clock=False))  # as before the option
    again = TeachingSession(stored)
    for item in inputs:
        again.advance_to(item.frame_id)
        again.handle(item.event)
    again.advance_to(ran.frame_id)
    np.testing.assert_array_equal(again.theta, ran.theta)
    new, _ = taught(SessionConfig(seed=1))
    assert not np.array_equal(new.theta, ran.theta)


def test_a_pendulum_key_is_read_in_the_shown_frame_less_the_calibrated_delay():
    # A 0.1 s calibrated delay is 5 steps at speed 1 and 10 at speed 2 (dt = 0.02 s). The
    # effector rule (DESIGN.md): right -> h = sign(cos theta), up -> h = sign(sin theta).
    def session(**calibration):
        s = TeachingSession(SessionConfig(task="pendulum", seed=0, **calibration))
        ticks(s, 30)
        # Shown frame 30: low right (cos +, sin +); 25: high right (cos -, sin +);
        # 20: high left (cos -, sin -). The current state hangs low (cos +).
        for frame, theta in ((30, 0.1), (25, 0.9 * np.pi), (20, -0.9 * np.pi)):
            s._seen[frame % 128] = (theta, 0.0)
        return s

    assert _h(session(), "ArrowRight", 30) == (1.0,)  # uncalibrated: the shown frame itself
    calibrated = session(delay_median=0.1, delay_spread=0.01)
    # Frame 25: right is -1 (cos < 0), up is +1 (sin > 0).
    assert (_h(calibrated, "ArrowRight", 30), _h(calibrated, "ArrowUp", 30)) == ((-1.0,), (1.0,))
    calibrated.handle(Control("speed", 2.0))
    # Frame 20: right -1 and up -1 (neither frame 25, 30 nor the current state).
    assert (_h(calibrated, "ArrowRight", 30), _h(calibrated, "ArrowUp", 30)) == ((-1.0,), (-1.0,))
    early = TeachingSession(
        SessionConfig(task="pendulum", seed=0, delay_median=0.1, delay_spread=0.01)
    )
    ticks(early, 3)
    early._seen[0] = (0.9 * np.pi, 0.0)  # the episode's first frame
    early._seen[3] = (0.1, 0.0)
    assert _h(early, "ArrowRight", 3) == (-1.0,)  # 3 - 5 < 0: not before the first frame


def _h(s, key, frame_id):
    [logged] = s.handle(KeyDown(key, frame_id=frame_id))
    s.handle(KeyUp(key))
    return logged.h


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_credit_is_counted_back_from_the_frame_shown_at_the_press(backend):
    if backend == "numba":
        pytest.importorskip("numba")

    # A 0.3 s window (one tap: round(0.3 / 0.02) = 15 steps back). A key arrives at step 100
    # about the frame shown at step 90: it credits the features of step 90 - 15 = 75, not
    # those of 100 - 15 = 85 (the arrival step's window, which stored sessions keep).
    def delta(config, frame_id):
        s = TeachingSession(config, backend=backend)
        states = {}
        while s.frame_id < 100:  # step k shows theta = 0.03 k rad (all distinct features)
            s._episode.rollout.states[0] = (0.03 * s.frame_id, 0.0)
            states[s.frame_id] = np.array(s._episode.state)
            s.handle(Tick())
        s._episode.rollout.states[0] = (3.0, 0.0)
        before = s.theta
        # Up: h = sign(sin theta) = +1 for every theta here (DESIGN.md's effector rule).
        [logged] = s.handle(KeyDown("ArrowUp", frame_id=frame_id))
        assert logged.h == (1.0,) and logged.frame_id == 100
        s.handle(Tick())
        return s.theta - before, states, s

    window = {"task": "pendulum", "seed": 0, "credit_low": 0.3, "credit_high": 0.3}
    moved, states, s = delta(SessionConfig(**window), 90)

    def features(k):
        return s._grid(s.task.observe(states[k][None]))[0][:, None]

    # First press from psi = 0 with the normalised model: H = beta h, so alpha = 0.3; e = 2 V
    # (half of +-2 V): delta theta = 0.3 * 1 * 2 * f(s_75).
    np.testing.assert_allclose(moved, 0.6 * features(75), rtol=1e-12, atol=1e-15)
    assert np.abs(features(75) - features(85)).max() > 0.05  # the two really differ
    # No frame id, a frame not shown yet, and a config stored before the option: step 85.
    newer = {"normalised_model": True, "periodic_features": True, "credit_wall_clock": True}
    for config, frame_id in (
        (SessionConfig(**window), None),
        (SessionConfig(**window), 101),
        (SessionConfig.from_dict(window | newer), 90),  # stored, but with the other new options
    ):
        moved, _, _ = delta(config, frame_id)
        np.testing.assert_allclose(moved, 0.6 * features(85), rtol=1e-12, atol=1e-15)
    assert not SessionConfig.from_dict(window).credit_at_shown_frame
    assert SessionConfig.from_dict(SessionConfig(**window).to_dict()).credit_at_shown_frame
    # At step 200 the oldest frame still counted back from is 200 - 128 = 72; 71 is too old.
    while s.frame_id < 200:
        s.handle(Tick())
    assert (s._credit_shift(72), s._credit_shift(71), s._credit_shift(200)) == (128, 0, 0)


def test_a_delay_calibrated_window_is_counted_back_from_the_shown_frame():
    # Hand-worked: a key arriving at step 100 about the frame shown at step 90, with a 0.3 s
    # calibrated delay at dt 0.02 s, credits around step 90 - 15 = 75.
    s = TeachingSession(SessionConfig(seed=0, delay_median=0.3, delay_spread=0.02))
    s.advance_to(100)
    shift = s._credit_shift(90)
    peak = int(np.argmax(s._coach.config.credit.weights))
    assert (shift, peak, s.frame_id - shift - peak) == (10, 15, 75)


def test_step_adaptation_is_off_for_stored_configs_and_replays():
    # Configs stored before the option existed replay with the paper's step.
    assert SessionConfig.from_dict({"task": "pendulum"}).step_adaptation is False
    assert TeachingSession(SessionConfig.from_dict({}))._coach.config.step_adaptation is None
    # New sessions: on for the pendulum only, and stored resolved.
    assert SessionConfig(task="cartpole").step_adaptation is False
    config = SessionConfig(task="pendulum", seed=4, max_steps=60)
    assert config.step_adaptation is True and config.to_dict()["step_adaptation"] is True
    assert SessionConfig.from_dict(config.to_dict()).step_adaptation is True
    s = TeachingSession(config)
    assert s._coach.config.step_adaptation == StepAdaptation(memory=0.01)
    rng = np.random.default_rng(2)
    feed, inputs, ended = recording(s)
    tap_randomly(feed, rng, 400, 0.3, {150: [Control("reset")]})
    assert len(ended) >= 5
    assert s._coach.gain.min() < 1.0  # the rule acted
    result = replay(config, inputs, len(ended))
    assert result.costs == tuple(e.cost for e in ended)
    assert all(np.array_equal(a, e.theta) for a, e in zip(result.thetas, ended, strict=True))
    # Without the option the same presses give other weights.
    plain = replay(replace(config, step_adaptation=False), inputs, len(ended))
    assert not np.array_equal(plain.thetas[-1], ended[-1].theta)


def test_step_memory_of_stored_configs_is_the_one_they_ran_with_and_replays():
    # A pendulum session stored with step adaptation before step_memory existed ran with the
    # sign memory's rate 0.1; new sessions get 0.01.
    stored = SessionConfig(task="pendulum", seed=5, max_steps=60, step_memory=0.1).to_dict()
    del stored["step_memory"]
    old = SessionConfig.from_dict(stored)
    assert (old.step_adaptation, old.step_memory) == (True, 0.1)
    assert SessionConfig(task="pendulum").step_memory == 0.01
    s = TeachingSession(SessionConfig(task="pendulum", seed=5, max_steps=60, step_memory=0.1))
    assert s._coach.config.step_adaptation == StepAdaptation(memory=0.1)
    rng = np.random.default_rng(7)
    feed, inputs, ended = recording(s)
    tap_randomly(feed, rng, 300, 0.3)
    result = replay(old, inputs, len(ended))
    assert all(np.array_equal(a, e.theta) for a, e in zip(result.thetas, ended, strict=True))
    # The new default's memory gives the same presses other weights.
    new = replay(replace(old, step_memory=0.01), inputs, len(ended))
    assert not np.array_equal(new.thetas[-1], ended[-1].theta)
    with pytest.raises(ValueError, match="step_memory"):
        SessionConfig(step_memory=0.0)
