"""Scaling: how the cost grows with runs per batch, RBF features, and live sessions.

Three sweeps, each stated against its own smallest case measured in the same run (ratio =
cost / cost at the smallest size; "linear" is the size ratio, i.e. what proportional growth
would give):

- **runs**: one :func:`~coachlab.teaching.episodes.run_batch` of ``n`` cart-pole rollouts of
  the shipped balancing teacher's weights (``RUNS_HORIZON`` steps each, none fails), numpy and
  compiled kernels, for ``n`` in :data:`RUNS`: time per step of the whole batch;
- **features**: the same with ``k^4`` RBF centres (256 -> 4096 features, θ = 0 so that every
  size runs the same trajectories until the pole falls) per executed row-step;
- **sessions**: ``n`` cart-pole :class:`~coachlab.teaching.session.TeachingSession` objects
  each handling one ``Tick``, back to back (the live loop's compute, no transport; the median
  tick), with the compiled step (the kernel warmed first, as the server does at start).

A log-log plot of the three is written to ``bench/scaling.png``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from coachlab.bench.report import ROOT, ratio, section
from coachlab.learners.features import RBFGrid
from coachlab.sims.registry import make
from coachlab.teaching.episodes import run_batch
from coachlab.teaching.teachers import teacher_file

RUNS = (1, 50, 500)
RUNS_HORIZON = 500
CENTRES = (4, 5, 6, 7, 8)  # per observed variable: 256, 625, 1296, 2401, 4096 features
FEATURE_ROWS = 200
FEATURE_HORIZON = 300
SESSIONS = (1, 10, 50, 100)
SESSION_TICKS = 250
PLOT = ROOT / "bench" / "scaling.png"


def _best_of(fn: Any, repeats: int) -> float:
    """Fastest of ``repeats`` timed calls of ``fn()`` [s] (the least disturbed by other jobs)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def runs_sweep(backend: str, sizes: tuple[int, ...], horizon: int, repeats: int) -> list[float]:
    """Seconds per step of a whole batch of ``n`` balancing rollouts (all rows), per size."""
    task = make("cartpole")
    grid = RBFGrid.for_task(task.spec)
    theta = np.asarray(json.loads(teacher_file("cartpole").read_text())["theta"])
    out = []
    for n in sizes:
        thetas = np.repeat(theta[None], n, axis=0)
        rng = np.random.default_rng(0)
        run_batch(task, grid, thetas[:1], rng=rng, max_steps=3, backend=backend)  # compile/warm

        def once(thetas: np.ndarray = thetas, rng: np.random.Generator = rng) -> None:
            run_batch(task, grid, thetas, rng=rng, max_steps=horizon, backend=backend)

        out.append(_best_of(once, repeats) / horizon)
    return out


def features_sweep(
    backend: str, centres: tuple[int, ...], n_rows: int, horizon: int, repeats: int
) -> list[tuple[int, float]]:
    """(features, seconds per executed row-step) per grid size."""
    task = make("cartpole")
    base = RBFGrid.for_task(task.spec)
    out = []
    for k in centres:
        grid = RBFGrid(base.low, base.high, (k,) * len(base.n_centres))
        # Zero weights: every grid size then runs the same trajectories (the pole falls in the
        # same step), so the batch shrinks alike and only the feature count differs.
        theta = np.zeros((n_rows, grid.n_features, 1))
        run_batch(task, grid, theta[:1], rng=np.random.default_rng(0), max_steps=3, backend=backend)
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            batch = run_batch(
                task, grid, theta, rng=np.random.default_rng(0), max_steps=horizon, backend=backend
            )
            best = min(best, (time.perf_counter() - start) / float(batch.n_steps.sum()))
        out.append((grid.n_features, best))
    return out


def sessions_sweep(sizes: tuple[int, ...], n_ticks: int) -> list[float]:
    """Median seconds of compute per tick (all sessions) for ``n`` live sessions, per size.

    The median over ticks, so that other jobs preempting this process now and then (a shared
    box) do not set the figure; episode ends (learning updates) fall within the ticks timed.
    """
    from coachlab.sims.registry import make as make_task
    from coachlab.teaching.episodes import warm_kernel
    from coachlab.teaching.events import Tick
    from coachlab.teaching.session import SessionConfig, TeachingSession

    warm_kernel(make_task("cartpole"))  # ticks take the compiled step, as a warm server's do
    out = []
    tick = Tick()
    for n in sizes:
        sessions = [TeachingSession(SessionConfig(task="cartpole", seed=i)) for i in range(n)]
        for s in sessions:  # warm up (first-call costs, compiled paths)
            for _ in range(5):
                s.handle(tick)
        times = []
        for _ in range(n_ticks):
            start = time.perf_counter()
            for s in sessions:
                s.handle(tick)
            times.append(time.perf_counter() - start)
        out.append(float(np.median(times)))
    return out


def _rows(axis: str, what: str, sizes: list[int], costs: list[float], unit: str, scale: float):
    ref = costs[0]
    return [
        {"axis": axis, "what": what, "size": n, "value": c * scale, "unit": unit,
         "reference": ref * scale, "ratio": ratio(c, ref), "linear": n / sizes[0]}
        for n, c in zip(sizes, costs, strict=True)
    ]  # fmt: skip


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """Log-log plot of cost ratio vs size ratio, one panel per axis, with the linear line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_names = ["runs", "features", "sessions"]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
    for ax, name in zip(axes, axes_names, strict=True):
        mine = [r for r in rows if r["axis"] == name]
        for what in dict.fromkeys(r["what"] for r in mine):
            pts = [r for r in mine if r["what"] == what]
            x = [r["size"] for r in pts]
            y = [r["value"] for r in pts]
            ax.loglog(x, y, "o-", label=f"{what} [{pts[0]['unit']}]")
            ax.loglog(x, [y[0] * xi / x[0] for xi in x], ":", color="grey")
        sizes = sorted({r["size"] for r in mine})
        ax.set_xticks(sizes, [str(v) for v in sizes], minor=False)
        ax.minorticks_off()
        ax.set_xlabel(name)
        ax.set_title(f"cost vs {name} (dotted: linear)")
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(quick: bool) -> dict[str, Any]:
    """The three sweeps, the table and the plot."""
    runs = (1, 5) if quick else RUNS
    horizon = 20 if quick else RUNS_HORIZON
    centres = (4, 5) if quick else CENTRES
    sessions = (1, 5) if quick else SESSIONS
    repeats = 1 if quick else 3
    rows: list[dict[str, Any]] = []
    for backend in ("numpy", "numba"):
        try:
            per_step = runs_sweep(backend, runs, horizon, repeats)
        except ValueError:
            continue
        rows += _rows("runs", f"{backend}: per batch step", list(runs), per_step, "µs", 1e6)
    for backend in ("numpy", "numba"):
        try:
            feats = features_sweep(
                backend, centres, 5 if quick else FEATURE_ROWS, 20 if quick else FEATURE_HORIZON,
                repeats,
            )  # fmt: skip
        except ValueError:
            continue
        rows += _rows(
            "features", f"{backend}: per row-step", [f for f, _ in feats],
            [c for _, c in feats], "µs", 1e6,
        )  # fmt: skip
    per_tick = sessions_sweep(sessions, 20 if quick else SESSION_TICKS)
    rows += _rows("sessions", "compute per tick, all sessions", list(sessions), per_tick, "ms", 1e3)
    path = PLOT if not quick else Path("/tmp") / "coachlab-bench-scaling-quick.png"
    plot(rows, path)
    per_session = [c / n * 1e6 for n, c in zip(sessions, per_tick, strict=True)]
    command = "python -m coachlab.bench --only scaling" + (" --quick" if quick else "")
    out = section(
        "Scaling: runs, features, sessions",
        command,
        "each sweep's smallest case, measured in the same run (runs: 1 run per batch; "
        "features: 256; sessions: 1); `linear` is the size ratio, i.e. proportional growth.",
        [
            ("axis", "axis"),
            ("what", "cost measured"),
            ("size", "size"),
            ("value", "cost"),
            ("unit", "unit"),
            ("reference", "cost at smallest size"),
            ("ratio", "cost ratio"),
            ("linear", "size ratio"),
        ],  # fmt: skip
        rows,
        [
            "runs: time of one step of the whole batch (every row's features, policy and "
            "physics); a cost ratio below the size ratio is what batching saves. features: time "
            "per executed row-step; a cost ratio at the size ratio is linear growth. Both: the "
            "best of the repeats.",
            "sessions: one live tick of every session back to back (compiled step), as the "
            "server's loop does "
            f"(median over {20 if quick else SESSION_TICKS} ticks); compute per session-tick "
            + ", ".join(f"{v:.0f} µs at {n}" for n, v in zip(sessions, per_session, strict=True))
            + " (issue 16's target: 20 µs).",
        ],
    )
    if not quick:
        out["images"] = ["scaling.png"]
    return out
