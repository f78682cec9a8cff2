"""Gymnasium wrappers: env_checker, registration, settable state, termination and truncation."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from coachlab.sims import registry
from coachlab.sims.gym import ENV_IDS, TaskEnv


@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_env_checker_passes(env_id: str) -> None:
    env = gymnasium.make(env_id)
    with warnings.catch_warnings():
        # Physical (non-normalised) action units are deliberate.
        warnings.filterwarnings("ignore", message=".*symmetric and normalized space.*")
        check_env(env.unwrapped)


def test_all_tasks_have_an_env() -> None:
    assert sorted(ENV_IDS.values()) == sorted(registry.task_names())


def test_state_is_settable_and_reward_is_minus_cost() -> None:
    env = gymnasium.make("coachlab/CartPole-v0")
    env.reset(seed=0)
    env.unwrapped.state = np.array([0.5, 0.0, 0.1, 0.0])  # type: ignore[attr-defined]
    obs, reward, terminated, truncated, info = env.step(np.array([2.0]))
    task = registry.make("cartpole")
    expected = task.step(np.array([[0.5, 0.0, 0.1, 0.0]]), np.array([[2.0]]))[0]
    np.testing.assert_array_equal(obs, expected)
    assert reward == pytest.approx(-(0.5 - 1.0))
    assert info["cost"] == pytest.approx(-0.5)
    assert not terminated and not truncated
    with pytest.raises(ValueError):
        env.unwrapped.state = np.zeros(3)  # type: ignore[attr-defined]


def test_terminates_on_failure() -> None:
    env = TaskEnv("wedge")
    env.reset(seed=0)
    n_steps = 0
    terminated = truncated = False
    while not (terminated or truncated) and n_steps < 100:
        _, _, terminated, truncated, _ = env.step(np.zeros(1))
        n_steps += 1
    assert terminated and not truncated and n_steps < 30


def test_truncates_at_max_steps() -> None:
    env = TaskEnv("arm")
    env.reset(seed=1)
    steps = 0
    truncated = False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(np.array([0.0, 0.8, -1.6]))
        assert not terminated
        steps += 1
    assert steps == env.unwrapped.task.spec.max_steps == 20 * 25
