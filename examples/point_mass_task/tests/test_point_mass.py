"""The example task plugin: installed as a distribution with a ``coachlab.tasks`` entry point,
found by coachlab's registry, and a working task.

``pip install -e`` would take a minute in the test's venv, so the test installs the package the
way an installer lays it out: the module on ``sys.path`` and a ``*.dist-info`` folder with
``METADATA`` and ``entry_points.txt`` (read from this package's pyproject.toml). The registry then
finds the task through ``importlib.metadata.entry_points`` exactly as for a pip-installed one.
"""

from __future__ import annotations

import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from coachlab.sims import registry

HERE = Path(__file__).resolve().parents[1]


def install_as_distribution(site: Path) -> None:
    """Lay the example out in ``site`` as an installed distribution (module + dist-info)."""
    project = tomllib.loads((HERE / "pyproject.toml").read_text())["project"]
    name, version = project["name"], project["version"]
    (site / "coachlab_point_mass.py").write_text((HERE / "coachlab_point_mass.py").read_text())
    info = site / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    lines = []
    for group, entries in project["entry-points"].items():
        lines.append(f"[{group}]")
        lines.extend(f"{k} = {v}" for k, v in entries.items())
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n")


@pytest.fixture
def installed(tmp_path: Path) -> Iterator[None]:
    install_as_distribution(tmp_path)
    sys.path.insert(0, str(tmp_path))
    registry.reload_plugins()
    try:
        yield
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("coachlab_point_mass", None)
        registry.reload_plugins()


def test_not_known_before_install() -> None:
    registry.reload_plugins()
    assert "pointmass" not in registry.task_names()
    with pytest.raises(KeyError, match="unknown task 'pointmass'"):
        registry.make("pointmass")


def test_registry_finds_the_installed_plugin(installed: None) -> None:
    assert "pointmass" in registry.task_names()
    ep = registry.plugin_entry_points()["pointmass"]
    assert ep.dist is not None and ep.dist.name == "coachlab-point-mass"
    task = registry.make("pointmass")
    assert type(task).__name__ == "PointMass"
    assert registry.check_name("pointmass") == "pointmass"
    assert registry.module_of("pointmass") == "coachlab_point_mass"


def test_dynamics_and_cost_by_hand(installed: None) -> None:
    task = registry.make("pointmass")
    s = np.array([[1.0, 0.5]])
    u = np.array([[2.0]])
    # x' = x + dt v = 1 + 0.02 * 0.5; v' = v + dt u / m = 0.5 + 0.02 * 2 / 1.
    np.testing.assert_allclose(task.step(s, u), [[1.01, 0.54]])
    # cost = x^2 + 0.1 v^2 = 1 + 0.025.
    np.testing.assert_allclose(task.step_cost(s, u), [1.025])
    np.testing.assert_array_equal(task.is_failed(np.array([[2.1, 0.0], [1.9, 0.0]])), [True, False])


def test_expert_beats_doing_nothing_and_keys(installed: None) -> None:
    from coachlab.learners.features import RBFGrid
    from coachlab.teaching.episodes import run_batch
    from coachlab.teaching.keymaps import keymap_for

    task = registry.make("pointmass")
    grid = RBFGrid.for_task(task.spec)
    weights = np.zeros((1, grid.n_features, 1))
    idle = run_batch(task, grid, weights, rng=np.random.default_rng(0), backend="numpy")
    # Doing nothing: the mass rests at x = 1 m, 500 steps at cost 1 each.
    np.testing.assert_allclose(idle.costs, [500.0])
    # The PD expert, stepped here by hand (not through the task), drives the cost far lower.
    x, v, total = 1.0, 0.0, 0.0
    for _ in range(500):
        u = float(np.clip(-(4.0 * x + 4.0 * v), -2.0, 2.0))
        total += x * x + 0.1 * v * v
        x, v = x + 0.02 * v, v + 0.02 * u
    assert total < 100.0
    obs = task.observe(task.reset(1))
    np.testing.assert_allclose(task.expert_actions(obs), [[-2.0]])  # -(4 * 1) clipped
    keymap = keymap_for(task)
    assert keymap.keys == ("ArrowLeft", "ArrowRight")
    np.testing.assert_array_equal(keymap.correction("ArrowLeft", np.zeros(2), 0), [-1.0])
