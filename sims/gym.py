"""Gymnasium wrappers: each task as a ``gymnasium.Env`` over its batched functions with one run.

``import coachlab`` (and so importing this module) registers ``coachlab/CartPole-v0``,
``coachlab/Pendulum-v0``, ``coachlab/Wedge-v0`` and ``coachlab/Arm3DoF-v0``, so
``gymnasium.make("coachlab/Wedge-v0")`` works. Observations are ``task.observe(state)``, the
reward is ``-step_cost`` (also for the tasks whose episode cost is a mean), an episode terminates
on failure and is truncated at ``spec.max_steps``. ``env.unwrapped.state`` is the full task state
in the spec's order and may be set, e.g. to start from a chosen state.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from coachlab.sims.base import FloatArray, Task
from coachlab.sims.registry import make

#: Gymnasium id -> registry task name.
ENV_IDS: dict[str, str] = {
    "coachlab/CartPole-v0": "cartpole",
    "coachlab/Pendulum-v0": "pendulum",
    "coachlab/Wedge-v0": "wedge",
    "coachlab/Arm3DoF-v0": "arm",
}

#: Known observation bounds per task, (low, high) per observed variable: the pendulum's wrap and
#: velocity clip. The arm observes its targets, which lie inside its feature grid. Others are
#: unbounded (float64 max).
_OBS_BOUNDS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "pendulum": ((-np.pi, -30.0), (np.pi, 30.0)),
}
_OBS_IN_FEATURE_BOX = frozenset({"arm"})
_BIG = float(np.finfo(np.float64).max)


class TaskEnv(gymnasium.Env[FloatArray, FloatArray]):
    """A task as a single-run Gymnasium environment.

    Args:
        task: A task instance, or a registry name.
        render_mode: Only ``None`` is supported (viewers draw ``task.scene()`` themselves).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, task: Task | str = "cartpole", render_mode: str | None = None) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported")
        self.task: Task = make(task) if isinstance(task, str) else task
        spec = self.task.spec
        low, high = spec.action_bounds
        self.action_space = spaces.Box(low, high, dtype=np.float64)
        n_obs = len(spec.feature_low)
        obs_low, obs_high = _OBS_BOUNDS.get(spec.name, ((-_BIG,) * n_obs, (_BIG,) * n_obs))
        if spec.name in _OBS_IN_FEATURE_BOX:
            obs_low, obs_high = spec.feature_low, spec.feature_high
        self.observation_space = spaces.Box(
            np.asarray(obs_low, dtype=np.float64),
            np.asarray(obs_high, dtype=np.float64),
            dtype=np.float64,
        )
        self._state = self.task.reset(1)[0]
        self._n_steps = 0

    @property
    def state(self) -> FloatArray:
        """The task state ``(n_state,)`` in ``task.spec.state_names`` order (a copy)."""
        return self._state.copy()

    @state.setter
    def state(self, value: FloatArray) -> None:
        s = np.asarray(value, dtype=np.float64)
        n_state = self.task.spec.n_state
        if s.shape != (n_state,) or not np.all(np.isfinite(s)):
            raise ValueError(f"state must be a finite array of shape ({n_state},), got {s.shape}")
        self._state = s.copy()

    def _obs(self) -> FloatArray:
        obs: FloatArray = self.task.observe(self._state[None, :])[0].copy()
        return obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        """Start a new episode (the task's start state, with its noise drawn from ``np_random``)."""
        super().reset(seed=seed)
        self._state = self.task.reset(1, rng=self.np_random)[0]
        self._n_steps = 0
        return self._obs(), {}

    def step(self, action: FloatArray) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` ``(n_action,)`` (clipped to the bounds) for one dt.

        Returns:
            observation, reward = -step_cost, terminated (failure), truncated (horizon), info
            with the step cost.
        """
        spec = self.task.spec
        a = np.asarray(action, dtype=np.float64).reshape(1, spec.n_action)
        low, high = spec.action_bounds
        states = self._state[None, :]
        cost = float(self.task.step_cost(states, np.clip(a, low, high))[0])
        new = self.task.step(states, a)
        self._state = new[0]
        self._n_steps += 1
        terminated = bool(self.task.is_failed(new)[0])
        truncated = not terminated and self._n_steps >= spec.max_steps
        return self._obs(), -cost, terminated, truncated, {"cost": cost}


def register_envs() -> None:
    """Register the coachlab environments with Gymnasium (idempotent)."""
    for env_id, task_name in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id, entry_point="coachlab.sims.gym:TaskEnv", kwargs={"task": task_name}
            )
