"""Simulation: headless steps/s of every task against Gymnasium and pymunk, and where a step goes.

An adapter over :mod:`coachlab.bench.headless` (its measurement functions, imported, not
copied); every figure beside its reference, measured in the same process just before:

- **Full rollouts** (features + policy + cost + dynamics), every task, numpy and compiled
  kernels, 1 and 50 runs per batch, on one core and on all cores (the experiments'
  ``WorkerPool``, one single-threaded process per core). Reference: Gymnasium CartPole-v1
  driven by the same RBF(256) policy through this repository's numpy code, its envs stepped one
  at a time and through ``gymnasium.vector.SyncVectorEnv``, on the same number of cores.
- **Physics only** (dynamics + failure test): numpy batch, the compiled loop and the pymunk
  backends against Gymnasium's ``env.step`` one env at a time and ``SyncVectorEnv.step``.
- **The split**: time per row-step in the features, the policy and the physics, each measured
  on its own, against the whole step measured in the first table.
- **Periodic features**: a periodic grid's compiled features against the same grid unwrapped.
- **The live tick**: one cart-pole ``TeachingSession.handle(Tick())``, compiled vs numpy step.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any

from coachlab.bench import headless
from coachlab.bench.progress import log
from coachlab.bench.report import ratio, section
from coachlab.sims.registry import make, task_names

KERNELS = (("numpy", "numpy"), ("numba", "compiled"))
RUNS = (1, 50)
#: Envs of the Gymnasium references (as many as the larger batch).
N_ENVS = 50
#: Steps per timed repeat: numpy, compiled (so a repeat lasts ~0.1-2 s on one core).
MIN_STEPS = {"numpy": 5_000, "numba": 200_000}
#: Tasks with a pymunk backend (:mod:`coachlab.sims.pymunk_backend`).
PYMUNK_TASKS = ("cartpole", "wedge")


def _rollout_table(
    quick: bool, names: tuple[str, ...], repeats: int, measure: Callable[..., float] | None,
    workers: int,
) -> tuple[list[dict[str, Any]], dict[tuple[str, str, int], float]]:  # fmt: skip
    """Rows of the full-rollout table, and the one-core steps/CPU-s per (task, backend, runs)."""
    runs = (1, 5) if quick else RUNS
    n_envs, n_steps = (5, 10) if quick else (N_ENVS, 100)
    seconds = 0.3 if quick else 1.0
    gym = {1: headless.gymnasium_policy_steps_per_second(n_envs, n_steps, repeats)[1]}
    vec = {1: headless.gymnasium_policy_steps_per_second(n_envs, n_steps * 4, repeats,
                                                         vector=True)[1]}  # fmt: skip
    # Per CPU second x cores, per (kind, cores): what the cores deliver when they are ours.
    cpu: dict[tuple[str, int], float] = {("gym", 1): gym[1], ("vec", 1): vec[1]}
    if measure is not None:  # (a quick run only checks that the pool measures)
        log(f"gymnasium references on 1 core done; on {workers} workers")
        gym[workers], cpu[("gym", workers)] = measure("gym", (n_envs, n_steps), seconds)
        if not quick:
            vec[workers], cpu[("vec", workers)] = measure(
                "gym-vector", (n_envs, n_steps * 4), seconds
            )
    rows: list[dict[str, Any]] = []
    for cores in gym:
        for key, label, rates in (("gym", "Gymnasium, envs one at a time", gym),
                                  ("vec", "Gymnasium SyncVectorEnv", vec)):  # fmt: skip
            if cores in rates:
                per_cpu = cpu[(key, cores)]
                rows.append(
                    {"task": "cartpole (Gymnasium CartPole-v1)", "kernel": label,
                     "runs": n_envs, "cores": cores, "value": rates[cores], "cpu_value": per_cpu,
                     "ratio": ratio(per_cpu, cpu[("gym", cores)]),
                     "vs_vector": ratio(per_cpu, cpu.get(("vec", cores), math.nan)),
                     "vs_numpy": math.nan, "vs_one_core": ratio(per_cpu, rates[1])}
                )  # fmt: skip
    one_core: dict[tuple[str, str, int], float] = {}
    scale = 20 if quick else 1
    for name in names:
        for backend, label in KERNELS:
            for n_runs in runs:
                min_steps = MIN_STEPS[backend] // scale
                try:
                    rate = headless.task_steps_per_second(name, backend, n_runs, repeats,
                                                          min_steps)[1]  # fmt: skip
                except ValueError:  # numba missing: no compiled rows
                    continue
                one_core[(name, backend, n_runs)] = rate
                log(f"{name} {backend} {n_runs} run(s), 1 core: {rate:,.0f} steps/CPU-s")
                rates, per_cpu = {1: rate}, {1: rate}
                if measure is not None and not quick:
                    rates[workers], per_cpu[workers] = measure(
                        "task", (name, backend, n_runs, min_steps), seconds
                    )
                    log(f"  on {workers} workers: {rates[workers]:,.0f} steps/s")
                for cores, value in rates.items():
                    numpy_rate = one_core[(name, "numpy", n_runs)] if cores == 1 else None
                    mine = per_cpu[cores]
                    rows.append(
                        {"task": name, "kernel": label, "runs": n_runs, "cores": cores,
                         "value": value, "cpu_value": mine,
                         "ratio": ratio(mine, cpu[("gym", cores)]),
                         "vs_vector": ratio(mine, cpu.get(("vec", cores), math.nan)),
                         "vs_numpy": ratio(mine, numpy_rate) if numpy_rate else math.nan,
                         "vs_one_core": ratio(per_cpu[cores], rate),
                         "_numpy_key": (name, n_runs, cores)}
                    )  # fmt: skip
    # numpy on all cores is the compiled rows' reference there too (same task, runs, cores).
    by_key = {r["_numpy_key"]: r["cpu_value"] for r in rows if r.get("kernel") == "numpy"}
    for r in rows:
        key = r.pop("_numpy_key", None)
        if key is not None and math.isnan(r["vs_numpy"]) and key in by_key:
            r["vs_numpy"] = ratio(r["cpu_value"], by_key[key])
    return rows, one_core


def _physics_table(quick: bool, names: tuple[str, ...], repeats: int) -> list[dict[str, Any]]:
    """Rows of the physics-only table (steps per CPU second, one core)."""
    n_envs = 5 if quick else N_ENVS
    horizon = 100 if quick else 20_000
    ref = headless.gymnasium_steps_per_second(n_envs, 20 if quick else 400, repeats)[1]
    vec = headless.gymnasium_vector_steps_per_second(n_envs, 20 if quick else 400, repeats)[1]
    gym_task = "cartpole (Gymnasium CartPole-v1)"
    rows = [
        {"task": gym_task, "simulator": "Gymnasium env.step, one at a time", "rows": n_envs,
         "value": ref, "ratio": 1.0, "vs_numpy": math.nan},
        {"task": gym_task, "simulator": "Gymnasium SyncVectorEnv.step", "rows": n_envs,
         "value": vec, "ratio": ratio(vec, ref), "vs_numpy": math.nan},
    ]  # fmt: skip
    for name in names:
        numpy_rate = headless.physics_rate(name, "numpy", n_envs, horizon, repeats)[1]
        cases: list[tuple[str, int, float]] = [("coachlab numpy, batched", n_envs, numpy_rate)]
        try:
            fast = headless.physics_rate(name, "numba", n_envs, horizon, repeats)[1]
            cases.append(("coachlab compiled", n_envs, fast))
        except ValueError:
            pass
        if name in PYMUNK_TASKS:
            n_rows, n_steps = (2, 5) if quick else (10, 50)
            default = headless.pymunk_rate(name, n_rows, n_steps, None, repeats)[1]
            cases.append(("pymunk backend, default solver (20 sub-steps)", n_rows, default))
            single = headless.pymunk_rate(name, n_rows, n_steps * 10, 1, repeats)[1]
            cases.append(("pymunk backend, 1 sub-step", n_rows, single))
        for simulator, n_rows, value in cases:
            rows.append(
                {"task": name, "simulator": simulator, "rows": n_rows, "value": value,
                 "ratio": ratio(value, ref), "vs_numpy": ratio(value, numpy_rate)}
            )  # fmt: skip
    return rows


def _split_table(
    quick: bool, names: tuple[str, ...], repeats: int, one_core: dict[tuple[str, str, int], float]
) -> list[dict[str, Any]]:
    """Rows of the split table: µs per row-step in each part vs the whole measured step."""
    rows = []
    runs = (1, 5) if quick else RUNS
    for name in names:
        cases: list[tuple[str, int, dict[str, float], float]] = []
        for n_runs in runs:
            parts = headless.numpy_split(name, n_runs, 20 if quick else 200, repeats)
            cases.append(("numpy", n_runs, parts, one_core[(name, "numpy", n_runs)]))
        if (name, "numba", runs[-1]) in one_core:
            parts = headless.compiled_split(name, 500 if quick else 20_000, repeats)
            cases.append(("compiled", runs[-1], parts, one_core[(name, "numba", runs[-1])]))
        for kernel, n_runs, parts, rate in cases:
            whole = 1e6 / rate
            us = {k: v * 1e6 for k, v in parts.items()}
            total = sum(us.values())
            rows.append(
                {"task": name, "kernel": kernel, "runs": n_runs, "features": us["features"],
                 "policy": us["policy"], "physics": us["physics"], "sum": total, "whole": whole,
                 "f_share": us["features"] / whole, "p_share": us["policy"] / whole,
                 "d_share": us["physics"] / whole, "ratio": ratio(total, whole)}
            )  # fmt: skip
    return rows


def _wrap_table(quick: bool, names: tuple[str, ...], repeats: int) -> list[dict[str, Any]]:
    """Rows of the periodic-features table: a wrapped grid's features vs the same unwrapped."""
    rows = []
    for name in names:
        if not any(p is not None for p in make(name).spec.feature_periods or ()):
            continue
        wrapped, plain = headless.compiled_wrap_cost(name, 500 if quick else 20_000, repeats)
        rows.append(
            {"task": name, "wrapped": wrapped * 1e6, "plain": plain * 1e6,
             "ratio": ratio(wrapped, plain)}
        )  # fmt: skip
    return rows


def _tick_table(quick: bool, notes: list[str]) -> list[dict[str, Any]]:
    n_ticks, repeats = (200, 1) if quick else (3000, 3)
    numpy_tick = headless.live_tick_microseconds("numpy", n_ticks, repeats)[1]
    try:
        fast_tick = headless.live_tick_microseconds("numba", n_ticks, repeats)[1]
    except ValueError as exc:
        notes.append(f"live tick, compiled: unavailable: {exc}")
        return []
    return [
        {"figure": "cart-pole TeachingSession.handle(Tick()), compiled step", "value": fast_tick,
         "reference": numpy_tick, "ratio": ratio(fast_tick, numpy_tick)}
    ]  # fmt: skip


def _autogroup_note() -> list[str]:
    """Why wall figures on this box fall short: the scheduler's autogroups (Linux only)."""
    try:
        enabled = open("/proc/sys/kernel/sched_autogroup_enabled").read().strip() == "1"
    except OSError:
        return []
    if not enabled:
        return []
    return [
        "This kernel schedules by autogroup (`/proc/sys/kernel/sched_autogroup_enabled` = 1): "
        "each session's processes share one slice of the CPUs, and `nice` only orders "
        "processes within their session, so other sessions' `nice -n 19` jobs still take "
        "their share of the wall clock from these workers."
    ]


def run(quick: bool) -> dict[str, Any]:
    """Every table of the section (see the module docstring)."""
    names = ("cartpole",) if quick else tuple(task_names())
    repeats = 1 if quick else 3
    workers = os.cpu_count() or 1
    notes: list[str] = []
    with headless.single_threaded():
        if workers > 1:
            with headless.worker_pool(workers) as measure:
                rollout_rows, one_core = _rollout_table(quick, names, repeats, measure, workers)
        else:
            rollout_rows, one_core = _rollout_table(quick, names, repeats, None, workers)
            notes.append("one CPU: no all-cores rows")
        log("physics only")
        physics_rows = _physics_table(quick, names, repeats)
        log("split")
        split_rows = _split_table(quick, names, repeats, one_core)
        log("periodic features")
        wrap_rows = _wrap_table(quick, tuple(task_names()), repeats)  # quick: the pendulum too
        log("live tick")
        tick_rows = _tick_table(quick, notes)
    command = "python -m coachlab.bench --only simulation" + (" --quick" if quick else "")
    return section(
        "Simulation: headless steps/s against Gymnasium and pymunk, and where a step goes",
        command,
        "Gymnasium CartPole-v1 driven by the same RBF(256) linear policy (the shipped teacher's "
        "weights, evaluated with this repository's numpy code, its sign picking the push), "
        f"{N_ENVS} envs stepped one at a time (`ratio`) and through "
        "`gymnasium.vector.SyncVectorEnv` (the policy once per step on the batch), on the same "
        "number of cores as the row, measured in the same process just before "
        "(`bench/headless.py`).",
        [
            ("task", "task"),
            ("kernel", "kernel"),
            ("runs", "runs per batch"),
            ("cores", "cores"),
            ("value", "steps/s (wall)"),
            ("cpu_value", "steps/CPU-s x cores"),
            ("ratio", "/ Gymnasium one at a time"),
            ("vs_vector", "/ SyncVectorEnv"),
            ("vs_numpy", "/ numpy (same task, runs, cores)"),
            ("vs_one_core", "/ same row on 1 core"),
        ],
        rollout_rows,
        [
            "Every step of a row: observation, RBF features (cart-pole 256, "
            "pendulum 400, wedge 245, arm 125), the linear policy, the step cost, the dynamics "
            "and the failure test (`run_batch`). Cart-pole rows run the shipped teacher's "
            "weights (they balance for the whole 5000 steps); the other tasks small random "
            "weights (N(0, 0.01)), their rollouts repeated until a repeat has "
            f"{MIN_STEPS['numpy']:,} (numpy) or {MIN_STEPS['numba']:,} (compiled) steps.",
            "1 core: single-threaded on both sides (BLAS pools and numba limited to one "
            "thread), steps per CPU second of the process, the best of "
            f"{repeats} repeats. All cores: the experiments' `WorkerPool` with one "
            "single-threaded process per CPU (what `coachlab experiment --jobs N` runs; the "
            "compiled kernel has no numba-thread mode, see `teaching/fastkernel.py`), all "
            "workers running at once for about a second after a barrier: `steps/s (wall)` is "
            "the steps of all workers per wall second (what the box gave just then), "
            "`steps/CPU-s x cores` the workers' steps per CPU second of their own times the "
            "cores (what the cores deliver when nothing else runs on them). Every ratio is "
            "taken on `steps/CPU-s x cores` against the reference measured the same way on the "
            "same number of cores (the Gymnasium loops ran in the same pool), so load that "
            "changes during the run does not enter it; on a shared box the wall figure falls "
            "below one core's by what other processes took. On 1 core both columns are the "
            "CPU figure.",
            "DESIGN.md's target: compiled kernels >= 40x Gymnasium CartPole-v1 one env at a "
            "time, per core, for every task (the `/ Gymnasium one at a time` column of the "
            "compiled 1-core rows).",
            *notes,
            *_autogroup_note(),
        ],
        tables=[
            {
                "title": "Physics only: dynamics and failure test, no features, no policy",
                "reference": "Gymnasium CartPole-v1 `env.step` with actions alternating 0/1, "
                f"{N_ENVS} envs one at a time, one core, measured just before (`ratio`); "
                "`/ numpy` is the same task's batched numpy step.",
                "columns": [
                    ("task", "task"),
                    ("simulator", "simulator"),
                    ("rows", "rows"),
                    ("value", "steps/CPU-s"),
                    ("ratio", "/ Gymnasium env.step"),
                    ("vs_numpy", "/ numpy (same task)"),
                ],
                "rows": physics_rows,
                "notes": [
                    "Actions alternate between the bounds each step and failed rows restart, on "
                    "every simulator. The pymunk backends build a fresh space per row and step "
                    "(bitwise deterministic, meant for validation: `sims/pymunk_backend.py`).",
                ],
            },
            {
                "title": "The split: µs per row-step in features, policy and physics",
                "reference": "the whole step of the same task, kernel and runs per batch: "
                "1 / its one-core steps/CPU-s in the first table (`whole`); `ratio` = the "
                "parts' sum / whole.",
                "columns": [
                    ("task", "task"),
                    ("kernel", "kernel"),
                    ("runs", "runs per batch"),
                    ("features", "features [µs]"),
                    ("policy", "policy [µs]"),
                    ("physics", "physics [µs]"),
                    ("sum", "sum [µs]"),
                    ("whole", "whole step [µs]"),
                    ("f_share", "features / whole"),
                    ("p_share", "policy / whole"),
                    ("d_share", "physics / whole"),
                    ("ratio", "sum / whole"),
                ],
                "rows": split_rows,
                "notes": [
                    "Each part timed on its own, per row-step, one core. numpy: the batch "
                    "path's calls timed around each part of the step "
                    "(features = `task.observe` + `RBFGrid`; policy = `act`; physics = "
                    "`step_cost` + `step` + `is_failed`); per-call overhead is why 1 run costs "
                    "far more per row than 50. Compiled: the kernel's own `_features` and "
                    "`_dot` + clip in a compiled loop over recorded observations, and its "
                    "dynamics-only loop (step + failure test, no cost). What the sum misses "
                    "of the whole is the loop itself (slicing the running rows, bookkeeping; "
                    "the step cost in the compiled case).",
                ],
            },
            {
                "title": "Periodic features: the wrapped distances' cost",
                "reference": "the same compiled `_features` call on the same observations and "
                "centres with every period set to 0 (no distance wrapped), measured alternately "
                "in the same process (`plain`); `ratio` = wrapped / plain.",
                "columns": [
                    ("task", "task"),
                    ("wrapped", "features, periodic grid [µs]"),
                    ("plain", "same grid unwrapped [µs]"),
                    ("ratio", "wrapped / plain"),
                ],
                "rows": wrap_rows,
                "notes": [
                    "Tasks whose feature grid has a periodic variable (`TaskSpec."
                    "feature_periods`): each of its centres' distances is wrapped to half a "
                    "period (`ops.wrap_period`) every step. The compiled wrap finds numpy's "
                    "remainder without calling the C library's `fmod` where that is exact "
                    "(`teaching/fastkernel.py`); a ratio well above 1 means the wrap is back "
                    "to a libm call per centre.",
                ],
            },
            {
                "title": "The live tick",
                "reference": "the same tick with the numpy step, measured just before.",
                "columns": [
                    ("figure", "figure"),
                    ("value", "µs of session work (CPU)"),
                    ("reference", "numpy step [µs]"),
                    ("ratio", "ratio"),
                ],
                "rows": tick_rows,
                "notes": [
                    "One kernel step, the state frame and the publish effect; the best of the "
                    "repeats. Issue 16's target: 20 µs of session work per tick.",
                ],
            },
        ],
    )
