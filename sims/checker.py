"""One contract check for every task, in the spirit of Gymnasium's ``utils/env_checker.py``.

``check_task(task)`` exercises a task through its public functions only and raises
:class:`TaskCheckError` naming the first broken promise: spec consistency, shapes and float64
dtypes, same-seed determinism, clipping of out-of-range actions, ``ValueError`` for malformed
input, inputs left unmodified, and scene poses that are finite with unit quaternions.
"""

from __future__ import annotations

import numpy as np

from coachlab.sims.base import FloatArray, Task, TaskSpec


class TaskCheckError(Exception):
    """A task broke its contract; the message says which part."""


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise TaskCheckError(message)


def _check_spec(spec: TaskSpec) -> None:
    name = spec.name
    _require(bool(name), "spec.name must not be empty")
    _require(len(spec.state_names) > 0, f"{name}: no state variables")
    _require(
        len(spec.state_names) == len(spec.state_units),
        f"{name}: {len(spec.state_names)} state names but {len(spec.state_units)} units",
    )
    _require(len(set(spec.state_names)) == spec.n_state, f"{name}: duplicate state names")
    n_action = spec.n_action
    _require(n_action > 0, f"{name}: no action dimensions")
    for field_name in ("action_units", "action_low", "action_high"):
        _require(
            len(getattr(spec, field_name)) == n_action,
            f"{name}: {field_name} must have {n_action} entries",
        )
    low, high = spec.action_bounds
    _require(bool(np.all(np.isfinite(low) & np.isfinite(high))), f"{name}: infinite bounds")
    _require(bool(np.all(low < high)), f"{name}: need action_low < action_high")
    n_obs = len(spec.feature_low)
    _require(
        len(spec.feature_high) == n_obs == len(spec.n_centres) > 0,
        f"{name}: feature_low, feature_high and n_centres must have the same non-zero length",
    )
    _require(
        all(lo < hi for lo, hi in zip(spec.feature_low, spec.feature_high, strict=True)),
        f"{name}: need feature_low < feature_high",
    )
    _require(all(n >= 1 for n in spec.n_centres), f"{name}: n_centres must be >= 1")
    _require(spec.max_steps > 0, f"{name}: max_steps must be positive")
    _require(spec.dt > 0, f"{name}: dt must be positive")
    _require(spec.aggregate in ("sum", "mean"), f"{name}: aggregate must be 'sum' or 'mean'")
    _require(np.isfinite(spec.perfect_cost), f"{name}: perfect_cost must be finite")


def _check_array(
    value: object, shape: tuple[int, ...], dtype: type, what: str, finite: bool = True
) -> None:
    _require(isinstance(value, np.ndarray), f"{what} must be a numpy array, got {type(value)}")
    assert isinstance(value, np.ndarray)
    _require(value.shape == shape, f"{what} must have shape {shape}, got {value.shape}")
    _require(value.dtype == dtype, f"{what} must be {np.dtype(dtype)}, got {value.dtype}")
    if finite:
        _require(bool(np.all(np.isfinite(value))), f"{what} must be finite")


def _random_actions(spec: TaskSpec, n_runs: int, rng: np.random.Generator) -> FloatArray:
    low, high = spec.action_bounds
    return rng.uniform(low, high, size=(n_runs, spec.n_action))


def _rollout(task: Task, n_runs: int, n_steps: int, seed: int) -> list[FloatArray]:
    rng = np.random.default_rng(seed)
    states = task.reset(n_runs, rng=rng)
    out = [states]
    for _ in range(n_steps):
        states = task.step(states, _random_actions(task.spec, n_runs, rng))
        out.append(states)
    return out


def _expect_value_error(call: object, what: str) -> None:
    assert callable(call)
    try:
        call()
    except ValueError:
        return
    raise TaskCheckError(f"{what} must raise ValueError")


def _check_functions(task: Task, n_runs: int) -> None:
    spec = task.spec
    name = spec.name
    rng = np.random.default_rng(0)
    states = task.reset(n_runs, rng=rng)
    _check_array(states, (n_runs, spec.n_state), np.float64, f"{name}: reset()")
    actions = _random_actions(spec, n_runs, rng)
    before_s, before_a = states.copy(), actions.copy()
    new = task.step(states, actions)
    _check_array(new, (n_runs, spec.n_state), np.float64, f"{name}: step()")
    _require(
        np.array_equal(states, before_s) and np.array_equal(actions, before_a),
        f"{name}: step() must not modify its inputs",
    )
    obs = task.observe(states)
    _check_array(obs, (n_runs, len(spec.feature_low)), np.float64, f"{name}: observe()")
    cost = task.step_cost(states, actions)
    _check_array(cost, (n_runs,), np.float64, f"{name}: step_cost()")
    failed = task.is_failed(new)
    _check_array(failed, (n_runs,), np.bool_, f"{name}: is_failed()", finite=False)
    _require(not bool(np.any(task.is_failed(states))), f"{name}: reset states must not fail")
    fail_cost = task.fail_cost(new, np.ones(n_runs, dtype=np.int64))
    _check_array(fail_cost, (n_runs,), np.float64, f"{name}: fail_cost()")


def _check_clipping(task: Task, n_runs: int) -> None:
    spec = task.spec
    low, high = spec.action_bounds
    states = task.reset(n_runs, rng=np.random.default_rng(1))
    span = high - low
    for side in (-1.0, 1.0):
        wild = np.broadcast_to(
            np.where(side > 0, high + 3.0 * span, low - 3.0 * span), (n_runs, spec.n_action)
        )
        edge = np.broadcast_to(np.where(side > 0, high, low), (n_runs, spec.n_action))
        _require(
            np.array_equal(task.step(states, wild.copy()), task.step(states, edge.copy())),
            f"{spec.name}: out-of-range actions must be clipped to the bounds",
        )
        _require(
            np.array_equal(
                task.step_cost(states, wild.copy()), task.step_cost(states, edge.copy())
            ),
            f"{spec.name}: step_cost must see clipped actions",
        )


def _check_bad_input(task: Task, n_runs: int) -> None:
    spec = task.spec
    name = spec.name
    states = task.reset(n_runs)
    good = np.zeros((n_runs, spec.n_action))
    nan_actions = good.copy()
    nan_actions[0, 0] = np.nan
    nan_states = states.copy()
    nan_states[0, 0] = np.nan
    cases = {
        "step() with actions of the wrong width": lambda: task.step(
            states, np.zeros((n_runs, spec.n_action + 1))
        ),
        "step() with actions for the wrong number of runs": lambda: task.step(
            states, np.zeros((n_runs + 1, spec.n_action))
        ),
        "step() with NaN actions": lambda: task.step(states, nan_actions),
        "step() with states of the wrong width": lambda: task.step(
            np.zeros((n_runs, spec.n_state + 1)), good
        ),
        "step() with 1-D states": lambda: task.step(states[0], good),
        "step() with NaN states": lambda: task.step(nan_states, good),
    }
    for what, call in cases.items():
        _expect_value_error(call, f"{name}: {what}")


def _check_determinism(task: Task, n_runs: int, n_steps: int) -> None:
    first = _rollout(task, n_runs, n_steps, seed=123)
    second = _rollout(task, n_runs, n_steps, seed=123)
    for t, (a, b) in enumerate(zip(first, second, strict=True)):
        _require(np.array_equal(a, b), f"{task.spec.name}: same seed, different state at step {t}")


def _check_scene(task: Task, states: list[FloatArray]) -> None:
    name = task.spec.name
    scene = task.scene()
    names = [body.name for body in scene.bodies]
    _require(len(names) > 0, f"{name}: scene has no bodies")
    _require(len(set(names)) == len(names), f"{name}: duplicate body names {names}")
    for body in scene.bodies:
        _require(body.shape in ("box", "cylinder", "sphere"), f"{name}: bad shape {body.shape}")
        expected = {"box": 3, "cylinder": 2, "sphere": 1}[body.shape]
        _require(len(body.size) == expected, f"{name}: {body.name} needs {expected} sizes")
        _require(all(s > 0 for s in body.size), f"{name}: {body.name} sizes must be positive")
        _require(all(0 <= c <= 255 for c in body.color), f"{name}: {body.name} colour range")
    for state in states:
        poses = scene.poses(state)
        _require(set(poses) == set(names), f"{name}: poses must cover exactly the bodies")
        for body_name, (position, wxyz) in poses.items():
            pos = np.asarray(position, dtype=np.float64)
            quat = np.asarray(wxyz, dtype=np.float64)
            _require(pos.shape == (3,), f"{name}: {body_name} position must be (3,)")
            _require(quat.shape == (4,), f"{name}: {body_name} quaternion must be (4,)")
            _require(
                bool(np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))),
                f"{name}: {body_name} pose must be finite",
            )
            _require(
                abs(float(np.linalg.norm(quat)) - 1.0) < 1e-9,
                f"{name}: {body_name} quaternion must have unit norm",
            )


def check_task(task: Task, *, n_runs: int = 3, n_steps: int = 20) -> None:
    """Validate a task against the :class:`~coachlab.sims.base.Task` contract.

    Args:
        task: The task to check.
        n_runs: Batch size used for the checks (also checked with a single run).
        n_steps: Length of the random-action rollouts used for determinism and scene checks.

    Raises:
        TaskCheckError: Naming the first broken promise.
    """
    _require(isinstance(task, Task), f"{type(task).__name__} does not implement the Task protocol")
    _check_spec(task.spec)
    for n in (1, n_runs):
        _check_functions(task, n)
    _check_clipping(task, n_runs)
    _check_bad_input(task, n_runs)
    _check_determinism(task, n_runs, n_steps)
    rollout = _rollout(task, 1, n_steps, seed=7)
    _check_scene(task, [s[0] for s in rollout])
