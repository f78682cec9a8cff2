"""Every registered task passes the contract checker and replays bit-for-bit from a seed."""

from __future__ import annotations

import numpy as np
import pytest

from coachlab.sims import registry
from coachlab.sims.cartpole import CartPole
from coachlab.sims.checker import TaskCheckError, check_task

TASK_NAMES = registry.task_names()


@pytest.mark.parametrize("name", TASK_NAMES)
def test_check_task_passes(name: str) -> None:
    check_task(registry.make(name))


@pytest.mark.parametrize("name", TASK_NAMES)
def test_same_seed_rollout_is_identical(name: str) -> None:
    def rollout(seed: int) -> np.ndarray:
        task = registry.make(name)
        rng = np.random.default_rng(seed)
        low, high = task.spec.action_bounds
        states = task.reset(4, rng=rng)
        history = [states]
        for _ in range(50):
            actions = rng.uniform(low, high, size=(4, task.spec.n_action))
            states = task.step(states, actions)
            history.append(states)
        return np.stack(history)

    np.testing.assert_array_equal(rollout(5), rollout(5))


@pytest.mark.parametrize("name", TASK_NAMES)
def test_rows_are_independent(name: str) -> None:
    """A row's next state does not depend on the other rows of the batch."""
    task = registry.make(name)
    rng = np.random.default_rng(2)
    low, high = task.spec.action_bounds
    states = task.reset(5, rng=rng)
    actions = rng.uniform(low, high, size=(5, task.spec.n_action))
    batch = task.step(states, actions)
    for i in range(5):
        np.testing.assert_array_equal(task.step(states[i : i + 1], actions[i : i + 1])[0], batch[i])


def test_unknown_task_lists_known_names() -> None:
    with pytest.raises(KeyError) as info:
        registry.make("no-such-task")
    for name in TASK_NAMES:
        assert name in str(info.value)


def test_registry_names_match_specs() -> None:
    for name in TASK_NAMES:
        assert registry.make(name).spec.name == name


class _Unclipped(CartPole):
    """A broken task: forgets to clip the force."""

    def step(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        from coachlab.sims import cartpole

        return cartpole.step(self.params, np.asarray(states, float), np.asarray(actions)[:, 0])


class _NoScenePose(CartPole):
    """A broken task: its scene forgets a body."""

    def scene(self):  # type: ignore[no-untyped-def]
        scene = super().scene()
        poses = scene.poses

        def fewer(state: np.ndarray) -> dict:  # type: ignore[type-arg]
            out = poses(state)
            out.pop("/pole")
            return out

        return type(scene)(scene.bodies, fewer)


@pytest.mark.parametrize(
    ("task", "message"), [(_Unclipped(), "clipped"), (_NoScenePose(), "poses")]
)
def test_checker_catches_broken_tasks(task: CartPole, message: str) -> None:
    with pytest.raises(TaskCheckError, match=message):
        check_task(task)
