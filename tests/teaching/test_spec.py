"""ExperimentSpec checks and normalises its own fields (the CLI, the REST API and Python alike)."""

from __future__ import annotations

import numpy as np
import pytest

from coachlab.teaching.experiments.presets import PRESETS, resolve
from coachlab.teaching.experiments.spec import ExperimentSpec, Placement, spec_from_dict


def test_values_are_normalised_so_equal_specs_have_equal_keys():
    plain = ExperimentSpec(task="cartpole", agents=("coach",), eta=(0.0, 0.2), runs=3, sigma0=30.0)
    loose = ExperimentSpec(
        task="cartpole",
        agents=["coach", "coach"],  # a list, repeated
        eta=[0, 0.2, 0.2],  # an int, repeated
        runs=np.int64(3),  # a numpy integer
        sigma0=30,
    )
    assert loose == plain and loose.key() == plain.key()
    assert type(loose.runs) is int and loose.eta == (0.0, 0.2) and type(loose.sigma0) is float


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"task": "nope"}, "unknown task 'nope'; known tasks: cartpole"),
        ({"agents": ("coach", "magic")}, "unknown agents magic"),
        ({"agents": ()}, "agents needs at least one value"),
        ({"eta": (0.5, 1.5)}, "eta values must be in [0, 1], got (0.5, 1.5)"),
        ({"eta": tuple(i / 20 for i in range(11))}, "eta takes at most 10 values"),
        ({"runs": 0}, "runs must be in [1, 1000000], got 0"),
        ({"rollouts": 2.5}, "rollouts takes int values"),
        ({"seed": -1}, "seed must be in [0, "),
        ({"sigma0": 0.0}, "sigma0 must be > 0, got 0.0"),
        ({"epsilon_decay": 0.0}, "epsilon_decay must be in (0, 1], got 0.0"),
        ({"delay": 101}, "delay must be in [0, 100], got 101"),
        ({"teacher": "oracle"}, "unknown teacher oracle; known: auto, rbf, expert"),
        ({"block_runs": True}, "block_runs takes int values"),
    ],
)
def test_bad_values_name_the_field(changes, message):
    with pytest.raises(ValueError) as info:
        ExperimentSpec(**{"task": "cartpole", **changes})
    assert message in str(info.value)


def test_placement_address_needs_ray():
    with pytest.raises(ValueError, match="address needs executor ray"):
        Placement(address="auto")
    assert Placement("ray", "auto").address == "auto"


def test_stored_specs_under_the_old_names_are_read():
    old = {
        "task": "pendulum",
        "agents": ["coach"],
        "etas": [0.2],
        "n_runs": 3,
        "n_rollouts": 40,
        "runs_per_block": 2,
        "n_coach_episodes": 7,
        "delay_steps": 4,
    }
    spec = spec_from_dict(old)
    assert (spec.eta, spec.runs, spec.rollouts, spec.block_runs) == ((0.2,), 3, 40, 2)
    assert (spec.coach_episodes, spec.delay) == (7, 4)


def test_presets_resolve_with_the_given_fields_on_top():
    spec = resolve("fig6", {"runs": 3})
    assert (spec.task, spec.eta, spec.rollouts, spec.runs) == ("cartpole", (0.2,), 300, 3)
    assert resolve("fig6", {}).runs == 50  # the spec's default where the preset says nothing
    for problem, message in [
        (("fig99", {}), "unknown preset"),
        (("fig6", {"task": "arm"}), "not both"),
        ((None, {"runs": 3}), "give a task"),
    ]:
        with pytest.raises(ValueError, match=message):
            resolve(*problem)
    assert set(PRESETS) == {"fig4", "fig5", "fig6", "fig7", "fig10", "fig12"}


def test_a_spec_stored_before_robust_chance_until_keeps_its_key_and_its_rule():
    # A spec as stored before the option existed (its JSON has no robust_chance_until): it
    # loads unset (the rule as it ran), and its resume key is still the hash of exactly those
    # fields, so its finished blocks are found again.
    import hashlib
    import json
    from dataclasses import asdict

    from coachlab import __version__

    before = asdict(ExperimentSpec(task="cartpole", agents=("robust",), eta=(0.4,), runs=3))
    del before["robust_chance_until"]
    spec = spec_from_dict(before)
    assert spec.robust_chance_until is None and spec.agent_config().robust.chance_until is None
    payload = json.dumps(before, sort_keys=True) + __version__
    assert spec.key() == hashlib.sha256(payload.encode()).hexdigest()[:16]
    later = spec_from_dict({**before, "robust_chance_until": 5})
    assert later.agent_config().robust.chance_until == 5 and later.key() != spec.key()
