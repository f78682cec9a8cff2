"""Any Gymnasium environment with a Box action space as a coachlab task: ``gym:ENV_ID``.

``make("gym:Pendulum-v1")`` (see :mod:`coachlab.sims.registry`) builds a :class:`GymTask`:

- **Costs** are the negated rewards (cost = -reward per step, summed over the episode), so an
  env's return R is the episode cost -R.
- **Failure** is the env's ``terminated``; the horizon is the env's ``max_episode_steps`` (its
  ``TimeLimit`` is removed so that only coachlab's horizon ends an episode).
- **Feature bounds** (the RBF grid) come from the observation space's finite bounds, or from the
  options ``feature_low`` / ``feature_high`` (needed when the space is unbounded).
- **Key maps** come from the action dimensions (one action: left / right; several: select a
  dimension with up / down or digits), see :func:`coachlab.teaching.keymaps.keymap_for`.
- **View**: no 3-D scene; the env's ``render()`` (``rgb_array``) frames are streamed to the page
  as its 2-D view (:meth:`GymTask.render_frame`).

Options follow the id as a query string: ``gym:MountainCarContinuous-v0?centres=7&max_steps=500``
(keys: ``feature_low``, ``feature_high`` (comma-separated, one per observation variable),
``centres`` (one int, or one per variable), ``max_steps``, and ``env.NAME=VALUE`` for keyword
arguments of ``gymnasium.make``), see docs/tasks.md.

The task functions are the :class:`~coachlab.sims.base.Task` contract over a *handle* state: a
state row is ``(pool, slot, obs_0, ..., obs_{n-1})``; the env copies themselves hold the real
state. ``reset(n_runs)`` makes a pool of ``n_runs`` copies (one ``gymnasium.Env`` for one run, as
a live session has; ``gymnasium.vector.SyncVectorEnv`` for more, as headless runs have) and
``step`` steps the copies its rows name. ``step_cost`` followed by ``step`` with the same rows and
actions (the order of :mod:`coachlab.teaching.episodes`) steps the copies once. These tasks have
no compiled kernel (``algebra`` is None): they always run on the numpy path.
"""

from __future__ import annotations

import base64
import dataclasses
import io
import itertools
import math
import os
import threading
from collections import OrderedDict
from collections.abc import Mapping
from typing import Any
from urllib.parse import parse_qsl

import gymnasium
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from coachlab.sims.base import BoolArray, FloatArray, Scene, TaskSpec, check_actions

#: Task name prefix of Gymnasium environments.
PREFIX = "gym:"

#: Option keys a gym task understands (besides ``env.*``).
OPTION_KEYS = ("feature_low", "feature_high", "centres", "max_steps")

#: Largest default RBF grid [features]: centres per variable = floor(256 ** (1 / n_obs)).
DEFAULT_MAX_FEATURES = 256
#: Centres per variable of the default grid are kept within these [centres].
DEFAULT_CENTRES_RANGE = (2, 9)
#: Horizon of envs registered without ``max_episode_steps`` [steps].
DEFAULT_MAX_STEPS = 1000
#: Env pools one task keeps open (a live session holds one; a headless batch one at a time).
MAX_POOLS = 4
#: Longest side of a streamed render frame [px].
FRAME_MAX_SIDE = 320
#: JPEG quality of streamed frames (0-100).
FRAME_QUALITY = 70


class GymTaskError(ValueError):
    """A ``gym:`` task that cannot be built; the message names what is needed."""


def split_name(name: str) -> tuple[str, dict[str, str]]:
    """Split ``gym:ENV_ID?k=v&...`` into the env id and its options.

    Raises:
        GymTaskError: If ``name`` does not start with ``gym:`` or has no env id.
    """
    if not name.startswith(PREFIX):
        raise GymTaskError(f"{name!r} is not a gym task (it must start with {PREFIX!r})")
    env_id, _, query = name[len(PREFIX) :].partition("?")
    if not env_id:
        raise GymTaskError(f"{name!r}: give the Gymnasium env id after {PREFIX!r}")
    return env_id, dict(parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)))


def _floats(key: str, value: str, n: int) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value.split(","))
    except ValueError as exc:
        raise GymTaskError(
            f"option {key}: comma-separated numbers expected, got {value!r}"
        ) from exc
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise GymTaskError(f"option {key}: {n} finite numbers expected, got {value!r}")
    return out


def _env_kwarg(value: str) -> Any:
    """An ``env.NAME`` option's value: a number or true/false when it reads as one, else text."""
    lowered = value.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            continue
    return value


class _Pool:
    """``n`` copies of one env, stepped together; remembers the last step's terminations."""

    def __init__(self, make_env: Any, n: int) -> None:
        self.n = n
        self.vector = n > 1
        self.env: Any = (
            gymnasium.vector.SyncVectorEnv([make_env] * n) if self.vector else make_env()
        )
        self.terminated = np.zeros(n, dtype=bool)
        self.last_action: FloatArray | None = None

    def reset(self, seeds: list[int]) -> FloatArray:
        if self.vector:
            obs, _ = self.env.reset(seed=seeds)
        else:
            obs, _ = self.env.reset(seed=seeds[0])
            obs = np.asarray(obs)[None]
        self.terminated[:] = False
        return np.asarray(obs, dtype=np.float64).reshape(self.n, -1)

    def step(self, slots: NDArray[np.int64], actions: FloatArray, neutral: FloatArray) -> Any:
        """Step the copies ``slots`` under ``actions``; others (finished rows) get ``neutral``."""
        if self.vector:
            full = np.broadcast_to(neutral, (self.n, neutral.shape[0])).copy()
            full[slots] = actions
            obs, reward, term, _trunc, _info = self.env.step(full.astype(self._dtype()))
            obs = np.asarray(obs, dtype=np.float64).reshape(self.n, -1)[slots]
            reward = np.asarray(reward, dtype=np.float64)[slots]
            term = np.asarray(term, dtype=bool)[slots]
        else:
            o, r, t, _trunc, _info = self.env.step(actions[0].astype(self._dtype()))
            obs = np.asarray(o, dtype=np.float64).reshape(1, -1)
            reward, term = np.array([float(r)]), np.array([bool(t)])
        self.terminated[slots] = term
        return obs, reward, term

    def _dtype(self) -> Any:
        space = self.env.single_action_space if self.vector else self.env.action_space
        return space.dtype

    def render(self, slot: int) -> Any:
        env = self.env.envs[slot] if self.vector else self.env
        return env.render()

    def close(self) -> None:
        self.env.close()


class GymTask:
    """A Gymnasium env (Box actions, Box observations) as a task; see the module docstring.

    Args:
        name: ``gym:ENV_ID`` with optional ``?options``.

    Raises:
        GymTaskError: For an unknown env id, a non-Box action or observation space, an unbounded
            observation space without ``feature_low`` / ``feature_high``, or bad options.
    """

    algebra = None  # no compiled kernel: the numpy path only

    def __init__(self, name: str) -> None:
        self.name = name
        self.env_id, options = split_name(name)
        unknown = [k for k in options if k not in OPTION_KEYS and not k.startswith("env.")]
        if unknown:
            raise GymTaskError(
                f"{name}: unknown option(s) {', '.join(unknown)}; known: "
                f"{', '.join(OPTION_KEYS)}, env.<make keyword>"
            )
        self.env_kwargs = {
            k[len("env.") :]: _env_kwarg(v) for k, v in options.items() if k.startswith("env.")
        }
        try:
            env_spec = gymnasium.spec(self.env_id)
        except gymnasium.error.Error as exc:
            raise GymTaskError(
                f"{name}: unknown Gymnasium env id {self.env_id!r} ({exc}); give a registered id "
                "such as gym:Pendulum-v1 or gym:MountainCarContinuous-v0"
            ) from exc
        self._env_spec = dataclasses.replace(env_spec, max_episode_steps=None)
        self._render_mode: str | None = None
        probe = self._make_env()
        try:
            act_space, obs_space = probe.action_space, probe.observation_space
            metadata = dict(probe.metadata or {})
        finally:
            probe.close()
        if "rgb_array" in metadata.get("render_modes", ()):
            self._render_mode = "rgb_array"
        if not isinstance(act_space, spaces.Box) or len(act_space.shape) != 1:
            raise GymTaskError(
                f"{name}: the action space must be a one-dimensional gymnasium.spaces.Box "
                f"(continuous actions), got {act_space}"
            )
        if not (np.all(np.isfinite(act_space.low)) and np.all(np.isfinite(act_space.high))):
            raise GymTaskError(f"{name}: the action space must be bounded, got {act_space}")
        if not isinstance(obs_space, spaces.Box) or len(obs_space.shape) != 1:
            raise GymTaskError(
                f"{name}: the observation space must be a one-dimensional gymnasium.spaces.Box, "
                f"got {obs_space}"
            )
        n_obs = int(obs_space.shape[0])
        low = self._bound(options, "feature_low", obs_space.low, n_obs)
        high = self._bound(options, "feature_high", obs_space.high, n_obs)
        if any(h <= lo for lo, h in zip(low, high, strict=True)):
            raise GymTaskError(f"{name}: feature_high must exceed feature_low in every variable")
        centres = self._centres(options, n_obs)
        max_steps = env_spec.max_episode_steps or DEFAULT_MAX_STEPS
        if "max_steps" in options:
            try:
                max_steps = int(options["max_steps"])
            except ValueError as exc:
                raise GymTaskError(f"{name}: option max_steps must be an integer") from exc
            if max_steps <= 0:
                raise GymTaskError(f"{name}: option max_steps must be positive")
        n_action = int(act_space.shape[0])
        fps = metadata.get("render_fps")
        threshold = env_spec.reward_threshold
        self.spec = TaskSpec(
            name=name,
            state_names=("pool", "slot", *(f"obs{i}" for i in range(n_obs))),
            state_units=("", "", *("" for _ in range(n_obs))),
            action_names=tuple(f"a{j}" for j in range(n_action)),
            action_units=tuple("" for _ in range(n_action)),
            action_low=tuple(float(v) for v in act_space.low),
            action_high=tuple(float(v) for v in act_space.high),
            max_steps=int(max_steps),
            feature_low=low,
            feature_high=high,
            n_centres=centres,
            aggregate="sum",
            perfect_cost=-float(threshold) if threshold is not None else 0.0,
            dt=1.0 / float(fps) if fps else 0.02,
        )
        self._neutral = np.clip(0.0, *self.spec.action_bounds)
        self._pools: OrderedDict[int, _Pool] = OrderedDict()
        self._ids = itertools.count()
        self._pending: tuple[bytes, FloatArray, FloatArray] | None = None
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ construction

    def _make_env(self) -> Any:
        if self._render_mode is not None:  # pygame draws off-screen; no display, no sound
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
            os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
        kwargs = dict(self.env_kwargs)
        if self._render_mode is not None:  # envs without render modes may not take the keyword
            kwargs["render_mode"] = self._render_mode
        try:
            return gymnasium.make(self._env_spec, disable_env_checker=True, **kwargs)
        except (TypeError, gymnasium.error.Error) as exc:
            raise GymTaskError(f"{self.name}: gymnasium.make failed: {exc}") from exc

    def _bound(
        self, options: Mapping[str, str], key: str, space_bound: Any, n_obs: int
    ) -> tuple[float, ...]:
        if key in options:
            return _floats(key, options[key], n_obs)
        values = np.asarray(space_bound, dtype=np.float64)
        # float32 max counts as unbounded too (Gymnasium spaces use it for "no bound").
        if not np.all(np.isfinite(values)) or np.any(np.abs(values) >= np.finfo(np.float32).max):
            raise GymTaskError(
                f"{self.name}: the observation space {space_bound.tolist()} is unbounded; give "
                f"the feature grid with options feature_low and feature_high ({n_obs} "
                f"comma-separated numbers each), e.g. {PREFIX}{self.env_id}?feature_low=...&"
                "feature_high=..."
            )
        return tuple(float(v) for v in values)

    def _centres(self, options: Mapping[str, str], n_obs: int) -> tuple[int, ...]:
        if "centres" not in options:
            lo, hi = DEFAULT_CENTRES_RANGE
            per = int(min(hi, max(lo, math.floor(DEFAULT_MAX_FEATURES ** (1.0 / n_obs) + 1e-9))))
            return (per,) * n_obs
        parts = options["centres"].split(",")
        try:
            values = tuple(int(v) for v in parts)
        except ValueError as exc:
            raise GymTaskError(f"{self.name}: option centres must be integers") from exc
        if len(values) == 1:
            values = values * n_obs
        if len(values) != n_obs or min(values) < 1:
            raise GymTaskError(f"{self.name}: option centres needs 1 or {n_obs} positive integers")
        return values

    # ------------------------------------------------------------------ the task contract

    def reset(self, n_runs: int, *, rng: np.random.Generator | None = None) -> FloatArray:
        """A fresh pool of ``n_runs`` env copies, reset with seeds drawn from ``rng``.

        Without ``rng`` the copies are seeded 0 ... n_runs - 1.

        Returns:
            ``(n_runs, 2 + n_obs)`` handle states (pool, slot, observation).
        """
        if rng is not None:
            seeds = [int(s) for s in rng.integers(0, 2**31 - 1, size=n_runs)]
        else:
            seeds = list(range(n_runs))
        with self._lock:
            pool = _Pool(self._make_env, n_runs)
            pool_id = next(self._ids)
            self._pools[pool_id] = pool
            while len(self._pools) > MAX_POOLS:
                _, old = self._pools.popitem(last=False)
                old.close()
        obs = pool.reset(seeds)
        out = np.empty((n_runs, 2 + obs.shape[1]))
        out[:, 0] = pool_id
        out[:, 1] = np.arange(n_runs)
        out[:, 2:] = obs
        return out

    def _pool_of(self, states: FloatArray) -> tuple[_Pool, NDArray[np.int64]]:
        ids = np.unique(states[:, 0])
        if ids.size != 1:
            raise ValueError(f"{self.name}: states must come from one reset, got pools {ids}")
        pool = self._pools.get(int(ids[0]))
        if pool is None:
            raise ValueError(
                f"{self.name}: pool {int(ids[0])} was closed (more than {MAX_POOLS} resets since)"
            )
        return pool, states[:, 1].astype(np.int64)

    def _transition(self, states: FloatArray, actions: FloatArray) -> tuple[FloatArray, FloatArray]:
        states = np.asarray(states, dtype=np.float64)
        a = check_actions(actions, self.spec, states.shape[0])
        pool, slots = self._pool_of(states)
        obs, reward, _term = pool.step(slots, a, self._neutral)
        new = np.empty_like(states)
        new[:, :2] = states[:, :2]
        new[:, 2:] = obs
        return new, -reward

    @staticmethod
    def _key(states: FloatArray, actions: FloatArray) -> bytes:
        return np.ascontiguousarray(states).tobytes() + np.ascontiguousarray(actions).tobytes()

    def step_cost(self, states: FloatArray, actions: FloatArray) -> FloatArray:
        """Cost = -reward ``(n_runs,)`` of ``actions`` in ``states``: steps the env copies.

        The next :meth:`step` with the same states and actions returns this step's result.
        """
        new, cost = self._transition(states, actions)
        self._pending = (self._key(states, actions), new, cost)
        return cost

    def step(self, states: FloatArray, actions: FloatArray) -> FloatArray:
        """The states after ``actions``: the env copies' new observations."""
        pending, self._pending = self._pending, None
        if pending is not None and pending[0] == self._key(states, actions):
            return pending[1]
        return self._transition(states, actions)[0]

    def is_failed(self, states: FloatArray) -> BoolArray:
        """The env's ``terminated`` of the last step of each row's copy ``(n_runs,)``."""
        pool, slots = self._pool_of(np.asarray(states, dtype=np.float64))
        out: BoolArray = pool.terminated[slots].copy()
        return out

    def observe(self, states: FloatArray) -> FloatArray:
        """The env's observations ``(n_runs, n_obs)``."""
        out: FloatArray = np.asarray(states, dtype=np.float64)[:, 2:]
        return out

    def fail_cost(self, states: FloatArray, n_steps: NDArray[np.int64]) -> FloatArray:
        """No extra charge: the env's rewards are the whole cost."""
        return np.zeros(np.asarray(states).shape[0])

    def expert_actions(self, obs: FloatArray) -> FloatArray:
        """Gym tasks have no expert teacher.

        Raises:
            NotImplementedError: Always: give a teacher policy (or teach it yourself).
        """
        raise NotImplementedError(
            f"{self.name} has no expert teacher; use a teacher policy or a person"
        )

    def scene(self) -> Scene:
        """No bodies: the page shows :meth:`render_frame` images as the 2-D view."""
        return Scene(bodies=(), poses=lambda state: {})

    # ------------------------------------------------------------------ rendering

    @property
    def can_render(self) -> bool:
        """Whether the env renders ``rgb_array`` frames."""
        return self._render_mode == "rgb_array"

    def render_frame(self, state: FloatArray) -> str | None:
        """The env copy of ``state`` ``(n_state,)`` drawn now, as a JPEG data URL.

        Downscaled by an integer factor so the longest side is at most :data:`FRAME_MAX_SIDE`
        px. None if the env
        cannot render or its pool is closed.
        """
        if not self.can_render:
            return None
        s = np.asarray(state, dtype=np.float64)
        pool = self._pools.get(int(s[0]))
        if pool is None:
            return None
        rgb = pool.render(int(s[1]))
        if rgb is None:
            return None
        return encode_frame(np.asarray(rgb))


def encode_frame(rgb: NDArray[np.uint8], max_side: int = FRAME_MAX_SIDE) -> str:
    """An ``(height, width, 3)`` uint8 image as a downscaled JPEG ``data:`` URL."""
    from PIL import Image  # noqa: PLC0415 (only live sessions with a view need Pillow)

    image = Image.fromarray(np.ascontiguousarray(rgb[..., :3], dtype=np.uint8))
    factor = math.ceil(max(image.size) / max_side)
    if factor > 1:
        image = image.reduce(factor)  # box filter by an integer factor: a fraction of a ms
    buf = io.BytesIO()
    image.save(buf, format="JPEG", quality=FRAME_QUALITY)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")
