"""Simulation: headless steps/s of the batched kernel, every task, and the live tick's work.

An adapter over :mod:`coachlab.bench.headless` (its measurement functions, imported, not
copied), each figure beside its reference measured just before in the same process:

- cart-pole rollouts of the shipped balancing teacher's weights (5000 steps each, the 256 RBF
  features, the policy and the dynamics), numpy and compiled kernels, 1 and 50 runs per
  batch, against Gymnasium CartPole-v1 stepped env by env (physics only);
- every task's compiled steps/s against its numpy steps/s (20 full-length rollouts);
- one live cart-pole ``TeachingSession`` tick, compiled step against the numpy step [µs].
"""

from __future__ import annotations

from typing import Any

from coachlab.bench import headless
from coachlab.bench.report import ratio, section
from coachlab.sims.registry import task_names


def _cartpole_rows(quick: bool) -> tuple[list[dict[str, Any]], list[str], float]:
    n_envs, n_steps = (5, 100) if quick else (50, 400)
    repeats = 1 if quick else 3
    ref = headless.gymnasium_steps_per_second(n_envs, n_steps, repeats)
    cases = [("numpy", 1)] if quick else [("numpy", 1), ("numpy", 50), ("numba", 1), ("numba", 50)]
    rows, notes = [], []
    for backend, n_runs in cases:
        try:
            rate = headless.batched_steps_per_second(backend, n_runs, repeats)
        except ValueError as exc:
            notes.append(f"{backend} unavailable: {exc}")
            continue
        kernel = "compiled" if backend == "numba" else "numpy"
        rows.append(
            {"figure": f"cart-pole, {kernel}, {n_runs} run(s) per batch", "value": rate,
             "unit": "steps/s", "reference": ref,
             "ref_is": f"Gymnasium CartPole-v1, {n_envs} envs one at a time (steps/s)",
             "ratio": ratio(rate, ref)}
        )  # fmt: skip
    return rows, notes, ref


def run(quick: bool) -> dict[str, Any]:
    """Steps/s per backend and batch size, per task, and the live tick (see the docstring)."""
    rows, notes, _ = _cartpole_rows(quick)
    for name in ("cartpole",) if quick else task_names():
        numpy_rate = headless.task_steps_per_second(name, "numpy", 2 if quick else 20)
        try:
            fast = headless.task_steps_per_second(name, "numba", 2 if quick else 20)
        except ValueError as exc:
            notes.append(f"{name}: compiled kernel unavailable: {exc}")
            continue
        rows.append(
            {"figure": f"{name}, compiled, {2 if quick else 20} runs", "value": fast,
             "unit": "steps/s", "reference": numpy_rate, "ref_is": "same task, numpy (steps/s)",
             "ratio": ratio(fast, numpy_rate)}
        )  # fmt: skip
    n_ticks = 200 if quick else 3000
    numpy_tick = headless.live_tick_microseconds("numpy", n_ticks, 1 if quick else 3)
    try:
        fast_tick = headless.live_tick_microseconds("numba", n_ticks, 1 if quick else 3)
    except ValueError as exc:
        notes.append(f"live tick, compiled: unavailable: {exc}")
    else:
        rows.append(
            {"figure": "live cart-pole session tick (handle(Tick())), compiled step",
             "value": fast_tick, "unit": "µs of session work", "reference": numpy_tick,
             "ref_is": "same tick, numpy step (µs)", "ratio": ratio(fast_tick, numpy_tick)}
        )  # fmt: skip
    notes.append(
        "Cart-pole rows include the 256 RBF features and the policy in every step; the "
        "Gymnasium reference steps the physics alone (actions alternate 0/1). Each figure is "
        "the best of the repeats (`bench/headless.py`); issue 16's target for the live tick is "
        "20 µs of session work."
    )
    command = "python -m coachlab.bench --only simulation" + (" --quick" if quick else "")
    return section(
        "Simulation: headless steps/s and the live tick",
        command,
        "per row (`bench/headless.py`), measured just before in the same process: Gymnasium "
        "CartPole-v1 for the cart-pole batches, the numpy kernel for every task and the tick.",
        [
            ("figure", "figure"),
            ("value", "value"),
            ("unit", "unit"),
            ("reference", "reference"),
            ("ref_is", "reference is"),
            ("ratio", "ratio"),
        ],  # fmt: skip
        rows,
        notes,
    )
