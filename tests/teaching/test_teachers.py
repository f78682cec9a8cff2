"""Shipped teachers rebuild from their recorded recipe, bit-identically (issue 10, item 2).

The full recipe (10 candidates x 1500 rollouts) is rebuilt by ``coachlab teachers build
cartpole --check`` (wall time in docs/reproduction.md); here a reduced recipe, whose output is
committed as tests/teaching/data/reduced_cartpole_teacher.json, must come out with the same bits.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from coachlab.learners.features import RBFGrid
from coachlab.sims.registry import make
from coachlab.teaching import teachers as t

REDUCED = Path(__file__).parent / "data" / "reduced_cartpole_teacher.json"


def test_reduced_recipe_rebuilds_bit_identically() -> None:
    stored = json.loads(REDUCED.read_text())
    rebuilt = t.build_teacher(t.recipe_of(REDUCED), progress=False)
    assert t.same_bits(stored, rebuilt)
    assert stored["candidate_costs"] == rebuilt["candidate_costs"]
    assert stored["chosen"] == rebuilt["chosen"]


def test_another_seed_makes_another_teacher() -> None:
    recipe = t.recipe_of(REDUCED)
    other = t.build_teacher(
        type(recipe)(**{**recipe.__dict__, "seed": recipe.seed + 1}), progress=False
    )
    assert not t.same_bits(json.loads(REDUCED.read_text()), other)


def test_selection_picks_the_lowest_own_cost() -> None:
    stored = json.loads(REDUCED.read_text())
    costs = stored["candidate_costs"]
    assert stored["chosen"] == min(range(len(costs)), key=costs.__getitem__)


@pytest.mark.parametrize("path", t.teacher_files("cartpole"), ids=lambda p: p.name)
def test_every_shipped_teacher_records_its_recipe_and_own_cost(path: Path) -> None:
    data = json.loads(path.read_text())
    recipe = t.recipe_of(path)
    assert recipe.task == "cartpole"
    assert data["command"] == "coachlab teachers build cartpole"
    task = make("cartpole")
    grid = RBFGrid.for_task(task.spec)
    policy = t.rbf_teacher(np.asarray(data["theta"]), task)
    costs = t.run_policy(task, grid, policy, t.N_EVAL_STARTS, np.random.default_rng(t.EVAL_SEED))
    assert float(np.mean(costs)) == pytest.approx(data["cost"], rel=1e-9)


def test_costs_from_given_starts_are_a_plain_step_loop_from_them() -> None:
    # The pendulum's cost is the sum of -(theta / pi)^4 over its 500 steps (no failure); here
    # a random RBF policy and the expert from three hand-picked starts, against a loop written
    # out with the task's step, clipped linear action and that cost.
    task = make("pendulum")
    grid = RBFGrid.for_task(task.spec)
    low, high = task.spec.action_bounds
    starts = np.array([[0.05, 0.0], [-0.08, 0.0], [3.0, 1.0]])
    theta = np.random.default_rng(5).normal(0.0, 1.5, (grid.n_features, 1))
    expert = t.load_teacher("pendulum")[0]
    for policy in (t.rbf_teacher(theta, task), expert):
        states, expected = starts.copy(), np.zeros(3)
        for _ in range(task.spec.max_steps):
            obs = task.observe(states)
            linear = grid(obs) @ theta
            u = np.clip(expert(obs, grid(obs)) if policy is expert else linear, low, high)
            expected += -((states[:, 0] / np.pi) ** 4)
            states = task.step(states, u)
        got = t.costs_from(task, grid, policy, starts)
        np.testing.assert_allclose(got, expected, rtol=1e-9)
