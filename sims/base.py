"""The task contract every simulated robot implements, plus the scene description for viewers.

A task is a set of pure, vectorised functions over a leading run axis: ``reset`` makes
``(n_runs, n_state)`` states, ``step`` advances them by ``dt`` under ``(n_runs, n_action)`` actions,
``step_cost`` and ``is_failed`` judge them. Nothing here knows about time, sockets or databases.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal, NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Control period of every task [s] (50 Hz, paper Sect. 4).
DT = 0.02


@dataclass(frozen=True)
class Body:
    """One rigid shape of a scene.

    Attributes:
        name: Unique path-like name ("/cart", "/cart/pole"); a child moves with its parent.
        shape: "box" (dimensions x, y, z), "cylinder" (radius, height on +Z) or "sphere" (radius).
        size: Shape dimensions [m].
        color: RGB in 0..255.
    """

    name: str
    shape: Literal["box", "cylinder", "sphere"]
    size: tuple[float, ...]
    color: tuple[int, int, int]


@dataclass(frozen=True)
class Scene:
    """Plain-data drawing description of a task, enough for any viewer.

    Attributes:
        bodies: The shapes to draw.
        poses: Maps one state ``(n_state,)`` to ``{body name: (position xyz [m], quaternion wxyz)}``
            in world coordinates (+Z up).
        camera_position: A good default camera position [m].
        camera_look_at: The point the default camera looks at [m].
    """

    bodies: tuple[Body, ...]
    poses: Callable[[FloatArray], dict[str, tuple[FloatArray, FloatArray]]]
    camera_position: tuple[float, float, float] = (0.0, -3.0, 1.0)
    camera_look_at: tuple[float, float, float] = (0.0, 0.0, 0.5)


@dataclass(frozen=True)
class TaskSpec:
    """Static description of a task: state and action layout, units, bounds, feature grid.

    Attributes:
        name: Registry name ("cartpole").
        state_names: Names of the state variables, in order.
        state_units: Units of the state variables, in order.
        action_names: Names of the action dimensions.
        action_units: Units of the action dimensions.
        action_low: Lower action bounds ``(n_action,)``.
        action_high: Upper action bounds ``(n_action,)``.
        max_steps: Episode length cap [steps].
        feature_low: Lower edge of the RBF centre grid per observed variable ``(n_obs,)``.
        feature_high: Upper edge of the RBF centre grid per observed variable ``(n_obs,)``.
        n_centres: Number of RBF centres per observed variable ``(n_obs,)``.
        feature_periods: Period of each observed variable in its unit, None where it is not
            periodic (an angle that wraps); empty: none is. A periodic variable's RBFs wrap
            around (``learners.features.RBFGrid``), and then ``feature_high - feature_low``
            must equal its period.
        aggregate: How per-step costs become the episode cost: "sum" or "mean".
        perfect_cost: The best achievable episode cost (for plots and docs).
        dt: Control period [s].
    """

    name: str
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    action_names: tuple[str, ...]
    action_units: tuple[str, ...]
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    max_steps: int
    feature_low: tuple[float, ...]
    feature_high: tuple[float, ...]
    n_centres: tuple[int, ...]
    feature_periods: tuple[float | None, ...] = ()
    aggregate: Literal["sum", "mean"] = "sum"
    perfect_cost: float = 0.0
    dt: float = DT

    @property
    def n_state(self) -> int:
        """Number of state variables."""
        return len(self.state_names)

    @property
    def n_action(self) -> int:
        """Number of action dimensions."""
        return len(self.action_names)

    @property
    def n_features(self) -> int:
        """Number of RBF features (product of the per-variable centre counts)."""
        return int(np.prod(self.n_centres))

    @property
    def action_bounds(self) -> tuple[FloatArray, FloatArray]:
        """Action bounds as arrays ``((n_action,), (n_action,))`` (fresh copies)."""
        return np.asarray(self.action_low, float), np.asarray(self.action_high, float)

    @cached_property
    def bounds_arrays(self) -> tuple[FloatArray, FloatArray]:
        """The action bounds as arrays made once (for kernels; do not write to them)."""
        low, high = self.action_bounds
        return low, high


class TaskAlgebra(NamedTuple):
    """A task's equations, written once as elementwise functions (see :mod:`coachlab.sims.ops`).

    Each function takes the coefficient record first and *columns* after it: ``s[i]`` is state
    variable i, ``u[j]`` action j, ``o[k]`` observed variable k (numpy: ``(n_rows,)`` arrays;
    compiled: floats of one row). Results are tuples of columns (or one column).

    Attributes:
        coeffs: A NamedTuple of floats (and float arrays) the functions read.
        step: ``(c, s, u) -> next state columns``; ``u`` is already within the action bounds.
        cost: ``(c, s, u) -> step cost`` of taking ``u`` in ``s``.
        failed: ``(c, s) -> bool``: the state ends the episode.
        observe: ``(c, s) -> observed columns`` (what the RBF grid covers).
        expert: ``(c, o) -> action columns`` of the task's own teacher, within bounds.
        helpers: Task-module functions the above call (compiled along with them).
    """

    coeffs: Any
    step: Callable[..., Any]
    cost: Callable[..., Any]
    failed: Callable[..., Any]
    observe: Callable[..., Any]
    expert: Callable[..., Any]
    helpers: tuple[Callable[..., Any], ...] = ()


def columns_to_rows(cols: Sequence[Any] | Any, n_rows: int, dtype: Any = np.float64) -> Any:
    """Stack the columns an algebra function returned into ``(n_rows, n_cols)``.

    A single column (not a tuple) gives ``(n_rows,)``; scalars are broadcast.
    """
    if isinstance(cols, tuple):
        out = np.empty((n_rows, len(cols)), dtype)
        for i, col in enumerate(cols):
            out[:, i] = col  # broadcasts scalars
        return out
    single = np.empty(n_rows, dtype)
    single[:] = cols
    return single


class AlgebraTask:
    """The numpy (batched over rows) face of a task's :class:`TaskAlgebra`.

    Subclasses set ``spec`` and ``algebra`` and add ``reset``, ``fail_cost`` and ``scene``.
    """

    spec: TaskSpec
    algebra: TaskAlgebra

    def step(self, states: FloatArray, actions: FloatArray) -> FloatArray:
        """Advance ``(n_runs, n_state)`` states by dt; actions are clipped to the bounds."""
        states = check_states(states, self.spec)
        a = check_actions(actions, self.spec, states.shape[0])
        alg = self.algebra
        out: FloatArray = columns_to_rows(alg.step(alg.coeffs, states.T, a.T), states.shape[0])
        return out

    def step_cost(self, states: FloatArray, actions: FloatArray) -> FloatArray:
        """Cost ``(n_runs,)`` of taking ``actions`` (within bounds) in ``states``."""
        alg = self.algebra
        a = np.asarray(actions, dtype=np.float64).reshape(states.shape[0], -1)
        out: FloatArray = columns_to_rows(alg.cost(alg.coeffs, states.T, a.T), states.shape[0])
        return out

    def is_failed(self, states: FloatArray) -> BoolArray:
        """Whether each state ends the episode early ``(n_runs,)``."""
        alg = self.algebra
        out: BoolArray = columns_to_rows(alg.failed(alg.coeffs, states.T), states.shape[0], bool)
        return out

    def observe(self, states: FloatArray) -> FloatArray:
        """The policy's input ``(n_runs, n_obs)``."""
        alg = self.algebra
        out: FloatArray = columns_to_rows(alg.observe(alg.coeffs, states.T), states.shape[0])
        return out

    def expert_actions(self, obs: FloatArray) -> FloatArray:
        """The task's own teacher on ``(n_runs, n_obs)`` observations: ``(n_runs, n_action)``."""
        alg = self.algebra
        obs = np.asarray(obs, dtype=np.float64)
        out: FloatArray = columns_to_rows(alg.expert(alg.coeffs, obs.T), obs.shape[0])
        return out


@runtime_checkable
class Task(Protocol):
    """What every task offers. All array functions are vectorised over the leading run axis."""

    spec: TaskSpec
    algebra: TaskAlgebra

    def reset(self, n_runs: int, *, rng: np.random.Generator | None = None) -> FloatArray:
        """Initial states ``(n_runs, n_state)``; ``rng`` adds the task's optional start noise."""
        ...

    def step(self, states: FloatArray, actions: FloatArray) -> FloatArray:
        """Advance ``(n_runs, n_state)`` states by ``dt`` under ``(n_runs, n_action)`` actions.

        Actions are clipped to the action bounds (never scaled).
        """
        ...

    def step_cost(self, states: FloatArray, actions: FloatArray) -> FloatArray:
        """Cost ``(n_runs,)`` of taking ``actions`` in ``states`` (before the step)."""
        ...

    def is_failed(self, states: FloatArray) -> BoolArray:
        """Whether each state ``(n_runs, n_state)`` ends the episode early (fall, limit)."""
        ...

    def observe(self, states: FloatArray) -> FloatArray:
        """The policy's input ``(n_runs, n_obs)`` (the variables the RBF grid covers)."""
        ...

    def fail_cost(self, states: FloatArray, n_steps: NDArray[np.int64]) -> FloatArray:
        """Extra episode cost ``(n_runs,)`` charged when an episode fails after ``n_steps``."""
        ...

    def expert_actions(self, obs: FloatArray) -> FloatArray:
        """The task's own teacher ``(n_runs, n_action)`` on ``(n_runs, n_obs)`` observations."""
        ...

    def scene(self) -> Scene:
        """Drawing description for viewers."""
        ...


def check_actions(actions: FloatArray, spec: TaskSpec, n_runs: int) -> FloatArray:
    """Validate an action batch and clip it to the bounds.

    Args:
        actions: ``(n_runs, n_action)`` or ``(n_runs,)`` for one-dimensional actions.
        spec: The task's spec.
        n_runs: Expected number of rows.

    Returns:
        ``(n_runs, n_action)`` float64 actions clipped to ``[action_low, action_high]``.

    Raises:
        ValueError: On a wrong shape or a non-finite action.
    """
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim == 1 and spec.n_action == 1 and a.shape[0] == n_runs:
        a = a[:, None]
    if a.shape != (n_runs, spec.n_action):
        raise ValueError(
            f"{spec.name}: actions must have shape ({n_runs}, {spec.n_action}), got {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{spec.name}: actions must be finite, got {a[~np.isfinite(a)][:3]}")
    low, high = spec.action_bounds
    return np.clip(a, low, high)


def check_states(states: FloatArray, spec: TaskSpec) -> FloatArray:
    """Validate a state batch ``(n_runs, n_state)``.

    Raises:
        ValueError: On a wrong shape or a non-finite state.
    """
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != spec.n_state:
        raise ValueError(
            f"{spec.name}: states must have shape (n_runs, {spec.n_state}) "
            f"[{', '.join(spec.state_names)}], got {s.shape}"
        )
    if not np.all(np.isfinite(s)):
        raise ValueError(f"{spec.name}: states must be finite")
    return s


def discrete_lqr(
    a: FloatArray,
    b: FloatArray,
    q: FloatArray,
    r: FloatArray | float,
    *,
    max_iter: int,
    tol: float,
    relative: bool = False,
) -> FloatArray:
    """Discrete LQR gain K ``(n_action, n_state)`` of u = -K x, by Riccati value iteration.

    Args:
        a: ``(n_state, n_state)`` discrete dynamics.
        b: ``(n_state, n_action)`` input matrix.
        q: ``(n_state, n_state)`` state weight.
        r: ``(n_action, n_action)`` input weight (or a scalar for one action).
        max_iter: Most iterations.
        tol: Stop when max |P_next - P| < tol (times max |P_next| if ``relative``).
        relative: Whether ``tol`` is relative.
    """
    p = q.copy()
    for _ in range(max_iter):
        gain = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p_next = q + a.T @ p @ (a - b @ gain)
        scale = np.max(np.abs(p_next)) if relative else 1.0
        if np.max(np.abs(p_next - p)) < tol * scale:
            p = p_next
            break
        p = p_next
    out: FloatArray = np.asarray(np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a), dtype=np.float64)
    return out


def axis_angle_wxyz(axis: FloatArray, angle: float) -> FloatArray:
    """Unit quaternion (w, x, y, z) for a rotation of ``angle`` [rad] about ``axis``."""
    # Scalar arithmetic: this runs for every body of every live frame (50 Hz per session), where
    # numpy's per-call overhead (norm, concatenate) cost more than the maths.
    x, y, z = (float(a) for a in axis)
    half = 0.5 * float(angle)
    s = math.sin(half) / math.sqrt(x * x + y * y + z * z)
    return np.array([math.cos(half), s * x, s * y, s * z])


def quat_mul(q1: FloatArray, q2: FloatArray) -> FloatArray:
    """Hamilton product of two (w, x, y, z) quaternions."""
    w1, x1, y1, z1 = q1
    w2, x2, y2, z2 = q2
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


IDENTITY_WXYZ = np.array([1.0, 0.0, 0.0, 0.0])
