"""The live session is one row of the headless kernel: same trajectory, cost and theta.

A TeachingSession driven by scripted key presses (numpy or compiled steps, one per tick) is
compared with a headless batch whose row 0 gets the same corrections as an input array (the
other rows get other inputs, so row 0 must not depend on them), run in one call by the other
backend.
"""

import numpy as np
import pytest

from coachlab.learners.coach import Coach, CoachConfig
from coachlab.learners.credit import CreditAssigner
from coachlab.learners.features import RBFGrid
from coachlab.sims.registry import task_names
from coachlab.teaching.episodes import Inputs, Rollout, advance, finish
from coachlab.teaching.events import EpisodeEnded, FeedbackLogged, KeyDown, KeyUp, Tick
from coachlab.teaching.session import SessionConfig, TeachingSession

pytest.importorskip("numba")

HORIZON = 300


def _live(name, backend, seed=3):
    """One episode taught by random key presses; per-step states, the end effect, the inputs."""
    config = SessionConfig(task=name, seed=seed, max_steps=HORIZON, max_episodes=1)
    s = TeachingSession(config, backend=backend)
    n_action = s.task.spec.n_action
    rng = np.random.default_rng(7)
    h = np.zeros((HORIZON, 1, 2, n_action))
    states, ended = [], None
    for t in range(HORIZON):
        for m in range(2 if rng.random() < 0.1 else 1):
            if rng.random() < 0.3:
                key = s.keymap.keys[rng.integers(len(s.keymap.keys))]
                for e in s.handle(KeyDown(key)):
                    if isinstance(e, FeedbackLogged) and e.is_applied and e.reason is None:
                        h[t, 0, m] = e.h
                s.handle(KeyUp(key))
        for e in s.handle(Tick()):
            if isinstance(e, EpisodeEnded):
                ended = e
        if ended is None:
            states.append(s.state)
        else:
            break
    return s, np.array(states), ended, h


@pytest.mark.parametrize("name", task_names())
@pytest.mark.parametrize("live_backend,batch_backend", [("numpy", "numba"), ("numba", "numpy")])
def test_live_session_equals_a_row_of_the_headless_kernel(name, live_backend, batch_backend):
    session, states, ended, h = _live(name, live_backend)
    assert ended is not None and ended.n_feedback > 0
    task, spec = session.task, session.task.spec
    grid = RBFGrid.for_task(spec)
    low, high = spec.action_bounds
    n_rows = 3
    credit = CreditAssigner.uniform(0.2, 0.6, spec.dt)
    config = CoachConfig(
        credit=credit,
        normalised_model=session.config.normalised_model,
        step_adaptation=session._coach.config.step_adaptation,  # the pendulum's: on
    )
    coach = Coach(config, np.zeros((n_rows, grid.n_features, spec.n_action)), low, high)
    given = np.concatenate(
        [
            h,
            np.random.default_rng(1).choice(
                [-1.0, 0.0, 1.0], (HORIZON, n_rows - 1, 2, spec.n_action)
            ),
        ],
        axis=1,
    )
    rollout = Rollout.start(task, n_rows, np.random.default_rng(3))
    rollout.states[1:] = rollout.states[0]
    trajectory = []
    for t in range(ended.n_steps):  # step by step, to compare the whole trajectory
        advance(task, grid, coach.theta, rollout, 1, coach=coach,
                inputs=Inputs(h=given[t:t + 1]), backend=batch_backend)  # fmt: skip
        trajectory.append(rollout.states[0].copy())
    np.testing.assert_array_equal(np.array(trajectory)[: len(states)], states)
    np.testing.assert_array_equal(coach.theta[0], ended.theta)
    batch = finish(task, rollout.totals, rollout.states, rollout.n_steps, rollout.failed,
                   rollout.n_feedback, HORIZON)  # fmt: skip
    assert batch.costs[0] == ended.cost
    assert rollout.n_steps[0] == ended.n_steps
    assert not np.array_equal(coach.theta[1], coach.theta[0])


@pytest.mark.parametrize("name", task_names())
def test_headless_one_call_equals_step_by_step(name):
    """A whole episode in one kernel call == the live session's one step per tick."""
    session, states, ended, h = _live(name, "numba")
    task, spec = session.task, session.task.spec
    grid = RBFGrid.for_task(spec)
    low, high = spec.action_bounds
    credit = CreditAssigner.uniform(0.2, 0.6, spec.dt)
    config = CoachConfig(
        credit=credit,
        normalised_model=session.config.normalised_model,
        step_adaptation=session._coach.config.step_adaptation,  # the pendulum's: on
    )
    coach = Coach(config, np.zeros((1, grid.n_features, spec.n_action)), low, high)
    rollout = Rollout.start(task, 1, np.random.default_rng(3))
    advance(task, grid, coach.theta, rollout, ended.n_steps, coach=coach, inputs=Inputs(h=h),
            backend="numpy")  # fmt: skip
    np.testing.assert_array_equal(coach.theta[0], ended.theta)
    batch = finish(task, rollout.totals, rollout.states, rollout.n_steps, rollout.failed,
                   rollout.n_feedback, HORIZON)  # fmt: skip
    assert batch.costs[0] == ended.cost


def _many_episodes(name, backend, n_ticks=400):
    """Every published frame and every episode's end of a session over several short episodes."""
    config = SessionConfig(task=name, seed=5, max_steps=40, max_episodes=6, agent="simultaneous")
    s = TeachingSession(config, backend=backend)
    rng = np.random.default_rng(11)
    frames, ends = [], []
    for _ in range(n_ticks):
        if rng.random() < 0.3:
            key = s.keymap.keys[rng.integers(len(s.keymap.keys))]
            s.handle(KeyDown(key))
            s.handle(KeyUp(key))
        for e in s.handle(Tick()):
            if isinstance(e, EpisodeEnded):
                ends.append((e.i_episode, e.cost, e.n_steps, e.n_feedback, e.theta.tobytes()))
            elif hasattr(e, "frame"):
                frames.append(e.frame)
    return frames, ends


@pytest.mark.parametrize("name", ["cartpole", "arm"])
def test_compiled_live_equals_numpy_live_across_episodes(name):
    """Each new episode (a new rollout, the agent's next weights) keeps compiled == numpy."""
    frames_numpy, ends_numpy = _many_episodes(name, "numpy")
    frames_numba, ends_numba = _many_episodes(name, "numba")
    assert len(ends_numpy) == 6  # all six episodes ran, so the rollout was swapped five times
    assert ends_numba == ends_numpy
    assert frames_numba == frames_numpy
