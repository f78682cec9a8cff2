"""Simulation: headless steps/s of the batched kernel vs Gymnasium CartPole-v1 (one env at a time).

An adapter over :mod:`coachlab.bench.headless` (its measurement functions, imported, not
copied): cart-pole rollouts of the shipped balancing teacher's weights (5000 steps each, the
256 RBF features, the policy and the dynamics), with the numpy reference kernel and the
compiled kernel, 1 and 50 runs per batch, against Gymnasium CartPole-v1 stepped env by env
(physics only) measured just before in the same process.
"""

from __future__ import annotations

from typing import Any

from coachlab.bench.headless import batched_steps_per_second, gymnasium_steps_per_second
from coachlab.bench.report import ratio, section


def run(quick: bool) -> dict[str, Any]:
    """Steps/s per backend and batch size, and the ratio to the Gymnasium loop."""
    n_envs, n_steps = (5, 100) if quick else (50, 400)
    ref = gymnasium_steps_per_second(n_envs, n_steps)
    cases = [("numpy", 1)] if quick else [("numpy", 1), ("numpy", 50), ("numba", 1), ("numba", 50)]
    rows = []
    notes = []
    for backend, n_runs in cases:
        try:
            rate = batched_steps_per_second(backend, n_runs)
        except ValueError as exc:
            notes.append(f"{backend} unavailable: {exc}")
            continue
        rows.append(
            {
                "kernel": "compiled (numba)" if backend == "numba" else "numpy",
                "runs": n_runs,
                "value": rate,
                "reference": ref,
                "ratio": ratio(rate, ref),
            }
        )
    notes.append(
        "Ours includes the 256 RBF features and the policy in every step; the Gymnasium "
        "reference steps the physics alone (actions alternate 0/1, resets when an env ends)."
    )
    command = "python -m coachlab.bench --only simulation" + (" --quick" if quick else "")
    return section(
        "Simulation: headless cart-pole steps/s",
        command,
        f"Gymnasium CartPole-v1, {n_envs} envs stepped one at a time for {n_steps} steps each "
        "(`bench/headless.py: gymnasium_steps_per_second`), in the same process just before.",
        [
            ("kernel", "kernel"),
            ("runs", "runs per batch"),
            ("value", "steps/s"),
            ("reference", "Gymnasium steps/s"),
            ("ratio", "ratio"),
        ],  # fmt: skip
        rows,
        notes,
    )
