"""Cart-pole dynamics against Gymnasium's CartPole-v1, one step at a time.

Gymnasium's episode ends at 12 deg and 2.4 m (ours: 45 deg and 4 m), so only the raw dynamics
are compared: the Gymnasium state is set before every step and its termination bookkeeping reset.
Its discrete action pushes with +-force_mag; intermediate forces set force_mag = |F|.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from coachlab.sims.cartpole import CartPole


def _gym_step(env: gymnasium.Env, state: np.ndarray, force: float) -> np.ndarray:  # type: ignore[type-arg]
    raw = env.unwrapped
    raw.state = state.copy()
    raw.force_mag = abs(force)
    raw.steps_beyond_terminated = None
    env.step(1 if force > 0 else 0)
    return np.asarray(raw.state, dtype=np.float64)


@pytest.fixture(scope="module")
def gym_env() -> gymnasium.Env:  # type: ignore[type-arg]
    env = gymnasium.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    return env


@pytest.mark.parametrize("force", [10.0, -10.0, 3.7, -0.25, 7.5])
def test_single_steps_match(gym_env: gymnasium.Env, force: float) -> None:  # type: ignore[type-arg]
    task = CartPole()
    rng = np.random.default_rng(int(abs(force) * 100))
    states = rng.uniform([-3, -2, -0.7, -3], [3, 2, 0.7, 3], size=(50, 4))
    ours = task.step(states, np.full((50, 1), force))
    theirs = np.stack([_gym_step(gym_env, s, force) for s in states])
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12)


def test_trajectory_matches(gym_env: gymnasium.Env) -> None:  # type: ignore[type-arg]
    """200 steps of a varying force, each side stepping its own state."""
    task = CartPole()
    ours = np.array([[0.0, 0.0, 0.02, 0.0]])
    theirs = ours[0].copy()
    for t in range(200):
        force = 10.0 * np.sin(0.07 * t) if t % 3 else 10.0
        ours = task.step(ours, np.array([[force]]))
        theirs = _gym_step(gym_env, theirs, force)
        np.testing.assert_allclose(ours[0], theirs, rtol=1e-9, atol=1e-9)
