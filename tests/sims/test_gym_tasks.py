"""``gym:ENV_ID`` tasks (coachlab.sims.gymnasium_task) against raw Gymnasium envs, their errors,
a headless COACH run that improves, and task plugins found through the entry-point group."""

from __future__ import annotations

import importlib.metadata as md
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces

from coachlab.learners.coach import Coach, CoachConfig
from coachlab.learners.credit import CreditAssigner
from coachlab.learners.features import RBFGrid
from coachlab.sims import registry
from coachlab.sims.gymnasium_task import GymTask, GymTaskError
from coachlab.teaching.compiled import driver_for
from coachlab.teaching.episodes import run_batch
from coachlab.teaching.experiment import ExperimentSpec
from coachlab.teaching.keymaps import keymap_for
from coachlab.teaching.rollout import TeacherRun

PENDULUM = "gym:Pendulum-v1"
CAR = "gym:MountainCarContinuous-v0"


def raw_returns(env_id: str, seeds: list[int], policy: Any, n_steps: int, **kw: Any) -> Any:
    """Sum of -reward per seed of the plain Gymnasium env (no coachlab code)."""
    out = []
    for seed in seeds:
        env = gymnasium.make(env_id, **kw)
        obs, _ = env.reset(seed=seed)
        total = 0.0
        for _ in range(n_steps):
            action = np.asarray(policy(np.asarray(obs, float)), dtype=np.float32)
            obs, reward, terminated, _, _ = env.step(action)
            total -= float(reward)
            if terminated:
                break
        out.append(total)
        env.close()
    return np.array(out)


def batch_seeds(rng_seed: int, n: int) -> list[int]:
    """The env seeds ``GymTask.reset`` draws from ``default_rng(rng_seed)`` (documented)."""
    return [int(s) for s in np.random.default_rng(rng_seed).integers(0, 2**31 - 1, size=n)]


# ---------------------------------------------------------------------- against raw Gymnasium


def test_pendulum_steps_like_the_raw_env() -> None:
    task = registry.make(PENDULUM)
    assert task.spec.max_steps == 200  # Pendulum-v1's max_episode_steps
    assert task.spec.feature_low == (-1.0, -1.0, -8.0)  # its observation space
    states = task.reset(1)  # no rng: seed 0
    ref = gymnasium.make("Pendulum-v1")
    obs, _ = ref.reset(seed=0)
    np.testing.assert_allclose(task.observe(states)[0], obs)
    for u in (1.5, -2.0, 0.3, 5.0):
        a = np.array([[u]])
        cost = task.step_cost(states, a)
        states = task.step(states, a)
        obs, reward, *_ = ref.step(np.array([min(u, 2.0)], dtype=np.float32))
        np.testing.assert_allclose(task.observe(states)[0], obs, rtol=1e-6)
        np.testing.assert_allclose(cost, [-reward], rtol=1e-6)  # cost = -reward


def test_vector_batch_costs_equal_independent_raw_envs() -> None:
    """A headless batch (SyncVectorEnv) of a zero policy gives each seed's raw return."""
    task = registry.make(PENDULUM)
    grid = RBFGrid.for_task(task.spec)
    batch = run_batch(task, grid, np.zeros((3, grid.n_features, 1)), rng=np.random.default_rng(7))
    expected = raw_returns("Pendulum-v1", batch_seeds(7, 3), lambda o: [0.0], 200)
    np.testing.assert_allclose(batch.costs, expected, rtol=1e-6)
    assert np.all(batch.n_steps == 200)


def test_mountain_car_terminates_at_the_goal_like_the_raw_env() -> None:
    """Pumping energy (push along the velocity) reaches the flag; terminated is the failure."""
    task = registry.make(CAR)
    states = task.reset(1)
    steps, total = 0, 0.0
    for steps in range(1, 999):  # noqa: B007
        a = np.array([[1.0 if task.observe(states)[0, 1] >= 0 else -1.0]])
        total += float(task.step_cost(states, a)[0])
        states = task.step(states, a)
        if task.is_failed(states)[0]:
            break
    pump = raw_returns("MountainCarContinuous-v0", [0], lambda o: [1.0 if o[1] >= 0 else -1.0], 999)
    assert task.is_failed(states)[0] and steps < 998
    np.testing.assert_allclose(total, pump[0], rtol=1e-6)
    assert total < 0  # the +100 goal bonus outweighs the 0.1 u^2 action costs


def test_options_bounds_centres_horizon_and_make_kwargs() -> None:
    name = f"{PENDULUM}?feature_low=-1,-1,-4&feature_high=1,1,4&centres=3,3,5&max_steps=50&env.g=5"
    task = registry.make(name)
    assert task.spec.feature_low == (-1.0, -1.0, -4.0)
    assert task.spec.feature_high == (1.0, 1.0, 4.0)
    assert task.spec.n_centres == (3, 3, 5) and task.spec.n_features == 45
    assert task.spec.max_steps == 50
    grid = RBFGrid.for_task(task.spec)
    batch = run_batch(task, grid, np.zeros((1, grid.n_features, 1)), rng=np.random.default_rng(1))
    expected = raw_returns("Pendulum-v1", batch_seeds(1, 1), lambda o: [0.0], 50, g=5.0)
    np.testing.assert_allclose(batch.costs, expected, rtol=1e-6)
    default = registry.make(PENDULUM)
    assert default.spec.n_centres == (6, 6, 6)  # floor(256 ** (1/3)) = 6


def test_no_compiled_path_and_generic_keymap() -> None:
    task = registry.make(CAR)
    assert task.algebra is None and driver_for(task) is None
    keymap = keymap_for(task)
    assert keymap.keys == ("ArrowLeft", "ArrowRight")
    np.testing.assert_array_equal(keymap.correction("ArrowRight", task.reset(1)[0], 0), [1.0])
    with pytest.raises(NotImplementedError, match="no expert"):
        task.expert_actions(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="compiled kernel does not apply"):
        grid = RBFGrid.for_task(task.spec)
        run_batch(task, grid, np.zeros((1, grid.n_features, 1)), rng=np.random.default_rng(0),
                  backend="numba")  # fmt: skip


def test_render_frame_is_a_small_jpeg() -> None:
    import base64
    import io

    from PIL import Image

    task = registry.make(PENDULUM)
    assert isinstance(task, GymTask) and task.can_render
    url = task.render_frame(task.reset(1)[0])
    assert url is not None and url.startswith("data:image/jpeg;base64,")
    image = Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1])))
    assert image.format == "JPEG" and max(image.size) <= 320  # Pendulum renders 500 x 500
    assert not task.scene().bodies


# ---------------------------------------------------------------------- errors


class _UnboundedEnv(gymnasium.Env[Any, Any]):
    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
        super().reset(seed=seed)
        return np.zeros(2), {}

    def step(self, action: Any) -> Any:
        return np.array([float(action[0]), 1.0]), -abs(float(action[0])), False, False, {}


@pytest.fixture(scope="module")
def unbounded_id() -> str:
    env_id = "coachlab_test/Unbounded-v0"
    if env_id not in gymnasium.registry:
        gymnasium.register(env_id, entry_point=_UnboundedEnv, max_episode_steps=10)
    return env_id


@pytest.mark.parametrize(
    ("name", "needed"),
    [
        ("gym:NoSuchEnv-v0", "unknown Gymnasium env id 'NoSuchEnv-v0'"),
        ("gym:CartPole-v1", "action space must be a one-dimensional gymnasium.spaces.Box"),
        ("gym:", "give the Gymnasium env id"),
        (f"{PENDULUM}?colour=red", "unknown option"),
        (f"{PENDULUM}?feature_low=1,2", "3 finite numbers expected"),
        (f"{PENDULUM}?max_steps=-3", "max_steps must be positive"),
    ],
)
def test_bad_gym_tasks_say_what_is_needed(name: str, needed: str) -> None:
    with pytest.raises(GymTaskError, match=needed):
        registry.check_name(name)
    with pytest.raises(ValueError, match=needed):
        registry.make(name)


def test_unbounded_observations_need_feature_bounds(unbounded_id: str) -> None:
    with pytest.raises(GymTaskError, match="unbounded; give the feature grid with options"):
        registry.make(f"gym:{unbounded_id}")
    task = registry.make(f"gym:{unbounded_id}?feature_low=-1,0&feature_high=1,2")
    assert task.spec.feature_low == (-1.0, 0.0) and task.spec.max_steps == 10
    states = task.reset(2)
    np.testing.assert_allclose(task.step_cost(states, np.array([[0.5], [-1.0]])), [0.5, 1.0])


def test_unknown_names_and_experiment_spec_validation() -> None:
    with pytest.raises(registry.UnknownTaskError, match="gym:ENV_ID"):
        registry.check_name("nosuchtask")
    with pytest.raises(ValueError, match="action space must be"):
        ExperimentSpec(task="gym:CartPole-v1", agents=("coach",))
    spec = ExperimentSpec(task=PENDULUM, agents=("pibb-cma",))
    assert spec.resolved_sigma0() == 2.0  # half Pendulum-v1's torque range [-2, 2]


# ---------------------------------------------------------------------- headless COACH


def swing_up(obs: Any) -> Any:
    """An energy-pumping swing-up with PD near the top, for Pendulum-v1 (rows of obs).

    Pendulum-v1: theta_ddot = 3 g / (2 l) sin(theta) + 3 u / (m l^2) with g = 10, m = l = 1,
    so E = 0.5 theta_dot^2 + 15 cos(theta) is conserved without torque and E_top = 15; torque
    along theta_dot adds energy.
    """
    c, s, w = obs[:, 0], obs[:, 1], obs[:, 2]
    energy = 0.5 * w**2 + 15.0 * (c - 1.0)
    pump = np.where(w >= 0, 2.0, -2.0) * np.where(energy < 0, 1.0, -1.0)
    pd = -10.0 * np.arctan2(s, c) - 2.0 * w
    return np.clip(np.where(c > 0.9, pd, pump), -2.0, 2.0)[:, None]


def test_headless_coach_learns_pendulum_from_a_teacher() -> None:
    """COACH corrected by the swing-up teacher lowers Pendulum-v1's cost.

    The direction is checked independently first: on raw Gymnasium envs the teacher's cost is far
    below the zero policy's (where COACH starts), so learning from it should lower the cost.
    """
    seeds = list(range(6))
    teacher_raw = raw_returns("Pendulum-v1", seeds, lambda o: swing_up(o[None])[0], 200)
    zero_raw = raw_returns("Pendulum-v1", seeds, lambda o: [0.0], 200)
    assert teacher_raw.mean() < 0.5 * zero_raw.mean()

    task = registry.make(PENDULUM)
    grid = RBFGrid.for_task(task.spec)
    n_runs = 8
    low, high = task.spec.action_bounds
    config = CoachConfig(credit=CreditAssigner.immediate())
    coach = Coach(config, np.zeros((n_runs, grid.n_features, 1)), low, high)
    teacher = TeacherRun(lambda o, f: swing_up(o), np.full(n_runs, 0.6), np.zeros(n_runs))
    rng = np.random.default_rng(0)
    for _ in range(30):
        run_batch(task, grid, coach.theta, rng=rng, coach=coach, teacher=teacher)
    assert np.all(coach.n_corrections > 0)
    # Evaluate without the teacher, learned vs. the start (zero) policy on the same starts.
    learned = run_batch(task, grid, coach.theta.copy(), rng=np.random.default_rng(5)).costs
    start = run_batch(task, grid, np.zeros_like(coach.theta), rng=np.random.default_rng(5)).costs
    assert learned.mean() < 0.9 * start.mean()
    assert np.sum(learned < start) >= 6


# ---------------------------------------------------------------------- plugins


class _Plugin:
    """A minimal plugin task built from the cart-pole (only its name differs)."""

    def __new__(cls) -> Any:
        from dataclasses import replace

        task = registry.make("cartpole")
        task.spec = replace(task.spec, name="plugged")
        return task


def test_injected_entry_point_is_loaded_like_an_installed_one() -> None:
    ep = md.EntryPoint("plugged", f"{__name__}:_Plugin", registry.ENTRY_POINT_GROUP)
    clash = md.EntryPoint("cartpole", f"{__name__}:_Plugin", registry.ENTRY_POINT_GROUP)
    registry.set_plugin_entry_points([ep, clash])
    try:
        assert registry.task_names()[-1] == "plugged"
        assert registry.task_names().count("cartpole") == 1  # a plugin cannot take a built-in
        assert registry.make("plugged").spec.name == "plugged"
        assert registry.make("cartpole").spec.name == "cartpole"
    finally:
        registry.set_plugin_entry_points(None)
    assert "plugged" not in registry.task_names()
