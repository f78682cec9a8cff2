"""Learning efficiency: the repo's agents vs pycma's CMA-ES, same budget, same policy, same cost.

Every learner searches the same parameters, the weights θ ``(n_features, n_action)`` of the
task's RBF policy (``RBFGrid.for_task``), starting from θ = 0, and every rollout's cost is the
episode cost :func:`coachlab.teaching.episodes.run_batch` returns (the experiment runner's cost:
it is what :func:`coachlab.teaching.experiments.blocks.run_block` records). The repo's agents run
through :func:`~coachlab.teaching.experiments.blocks.run_block` with the experiment runner's
configuration (``ExperimentSpec.agent_config``, the hybrids with the simulated teacher at
η = 0); CMA-ES is pycma's ``CMAEvolutionStrategy`` with default settings (population
4 + ⌊3 ln n⌋, its own step-size and covariance adaptation), started at θ = 0 with the task's
calibrated exploration std ``PS_SIGMA0`` as its σ0, and given the same number of rollouts.

Figure: per run, the rollouts until the run's trailing mean cost over the last ``FINAL_WINDOW``
rollouts (:func:`coachlab.teaching.experiments.report.rollouts_to_reach`, the runner's own measure)
falls to the task's threshold (:data:`THRESHOLDS`); runs that never reach it count as budget + 1.
The table gives the median over runs with a 95 % bootstrap confidence interval, the share of runs
that reached the threshold, the mean final cost (last ``FINAL_WINDOW`` rollouts, 95 % CI), and the
wall time per run and to the threshold, each as a ratio to CMA-ES measured in the same run.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from coachlab.bench.report import fmt, ratio, section
from coachlab.learners.features import RBFGrid
from coachlab.sims.registry import make
from coachlab.teaching.defaults import PS_SIGMA0
from coachlab.teaching.episodes import run_batch
from coachlab.teaching.experiments.blocks import Block, run_block
from coachlab.teaching.experiments.report import FINAL_WINDOW, rollouts_to_reach
from coachlab.teaching.experiments.spec import ExperimentSpec

#: Cost thresholds per task [episode cost]. Costs are negative rewards, perfect = -max_steps.
#: Cart-pole: balanced for 1000 of the 5000 steps (20 s, 20 % of perfect); the pendulum: 60 %
#: of perfect (-300 of -500), i.e. swung up and held near the top for most of the 10 s.
THRESHOLDS: dict[str, float] = {"cartpole": -1000.0, "pendulum": -300.0}
#: The repo's learners compared (the hybrids are advised by the simulated teacher, eta = 0).
AGENTS = ("pibb", "pibb-cma", "sequential", "simultaneous")
#: (runs, rollouts) per learner and task: full mode fits ~5 minutes on 2 cores.
FULL = {"cartpole": (10, 400), "pendulum": (10, 300)}
QUICK = {"cartpole": (2, 20), "pendulum": (2, 20)}
REFERENCE = "cma-es"
SEED = 0


def cma_es_costs(task_name: str, n_runs: int, n_rollouts: int, seed: int) -> np.ndarray:
    """Executed rollout costs ``(n_runs, n_rollouts)`` of pycma's CMA-ES (default settings).

    The runs ask in lock-step, and each generation's candidates of all runs are rolled out in
    one :func:`run_batch` (rows are independent), like the repo's agents batch their runs.
    """
    import cma

    task = make(task_name)
    grid = RBFGrid.for_task(task.spec)
    shape = (grid.n_features, task.spec.n_action)
    n_params = shape[0] * shape[1]
    rng = np.random.default_rng(seed)
    strategies = [
        cma.CMAEvolutionStrategy(
            np.zeros(n_params), PS_SIGMA0[task_name], {"seed": seed + 1 + i, "verbose": -9}
        )
        for i in range(n_runs)
    ]
    costs = np.full((n_runs, n_rollouts), np.nan)
    done = 0
    while done < n_rollouts:
        candidates = [np.asarray(es.ask()) for es in strategies]
        pop = candidates[0].shape[0]
        thetas = np.concatenate(candidates).reshape(n_runs * pop, *shape)
        batch = run_batch(task, grid, thetas, rng=rng).costs.reshape(n_runs, pop)
        take = min(pop, n_rollouts - done)
        costs[:, done : done + take] = batch[:, :take]
        for es, x, c in zip(strategies, candidates, batch, strict=True):
            es.tell(list(x), list(c))
        done += take
    return costs


def agent_costs(task_name: str, agent: str, n_runs: int, n_rollouts: int, seed: int) -> np.ndarray:
    """Executed rollout costs ``(n_runs, n_rollouts)`` of a repo agent via the experiment runner."""
    spec = ExperimentSpec(
        task=task_name, agents=(agent,), runs=n_runs, rollouts=n_rollouts, seed=seed
    )
    return run_block(spec, Block(agent, 0.0, 0, n_runs)).cost


def per_run_reach(costs: np.ndarray, threshold: float) -> np.ndarray:
    """Rollouts to the threshold per run ``(n_runs,)``; budget + 1 where it was not reached."""
    budget = costs.shape[1]
    out = []
    for row in costs:
        reach = rollouts_to_reach(row[None, :], threshold)
        out.append(budget + 1 if reach is None else reach)
    return np.asarray(out, dtype=float)


def bootstrap_ci(
    values: np.ndarray, stat: Any, *, n_boot: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap 95 % confidence interval of ``stat`` over ``values`` ``(n,)``."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, values.size, size=(n_boot, values.size))
    stats = np.array([stat(values[i]) for i in idx])
    lo, hi = np.percentile(stats, [2.5, 97.5])
    return float(lo), float(hi)


def summarise(costs: np.ndarray, seconds: float, threshold: float) -> dict[str, float]:
    """The row figures of one learner: reach median + CI, share reached, final cost + CI, time."""
    reach = per_run_reach(costs, threshold)
    final = np.nanmean(costs[:, -FINAL_WINDOW:], axis=1)
    lo, hi = bootstrap_ci(reach, np.median)
    flo, fhi = bootstrap_ci(final, np.mean)
    # Wall time to the threshold per run: its rollouts to the threshold x the learner's measured
    # wall time per rollout (the runs ran batched in lock-step, so not timed one by one).
    per_rollout = seconds / costs.size
    wall = reach * per_rollout
    wlo, whi = bootstrap_ci(wall, np.median)
    return {
        "reach_median": float(np.median(reach)),
        "reach_lo": lo,
        "reach_hi": hi,
        "reached": float(np.mean(reach <= costs.shape[1])),
        "final_mean": float(final.mean()),
        "final_lo": flo,
        "final_hi": fhi,
        "seconds_per_run": seconds / costs.shape[0],
        "wall_median": float(np.median(wall)),
        "wall_lo": wlo,
        "wall_hi": whi,
    }


def run(quick: bool) -> dict[str, Any]:
    """Measure every learner on cart-pole and the pendulum (see the module docstring)."""
    import cma  # noqa: F401 - imported here so its import time is not in CMA-ES's wall time

    sizes = QUICK if quick else FULL
    rows = []
    for task_name, (n_runs, n_rollouts) in sizes.items():
        threshold = THRESHOLDS[task_name]
        agent_costs(task_name, "pibb", 1, 2, SEED)  # compile the kernels outside the timing
        results = {}
        for learner in (REFERENCE, *AGENTS):
            start = time.perf_counter()
            if learner == REFERENCE:
                costs = cma_es_costs(task_name, n_runs, n_rollouts, SEED)
            else:
                costs = agent_costs(task_name, learner, n_runs, n_rollouts, SEED)
            results[learner] = summarise(costs, time.perf_counter() - start, threshold)
        ref = results[REFERENCE]
        for learner, r in results.items():
            rows.append(
                {
                    "task": task_name,
                    "learner": learner,
                    "budget": f"{n_runs} x {n_rollouts}",
                    "threshold": threshold,
                    **r,
                    "reach_ci": f"[{fmt(r['reach_lo'])}, {fmt(r['reach_hi'])}]",
                    "final_ci": f"[{fmt(r['final_lo'])}, {fmt(r['final_hi'])}]",
                    "wall_ci": f"[{fmt(r['wall_lo'])}, {fmt(r['wall_hi'])}]",
                    "wall_ratio": ratio(r["wall_median"], ref["wall_median"]),
                    "ratio": ratio(r["reach_median"], ref["reach_median"]),
                    "time_ratio": ratio(r["seconds_per_run"], ref["seconds_per_run"]),
                }
            )
    command = "python -m coachlab.bench --only learning" + (" --quick" if quick else "")
    return section(
        "Learning efficiency vs pycma CMA-ES",
        command,
        "pycma's CMA-ES (`cma`, default settings, σ0 = the task's PS_SIGMA0, θ0 = 0) on the same "
        "RBF policy parameters, the same episode cost and the same rollout budget, run in the "
        "same process just before the repo's learners.",
        [
            ("task", "task"),
            ("learner", "learner"),
            ("budget", "runs x rollouts"),
            ("threshold", "threshold"),
            ("reach_median", "rollouts to threshold (median)"),
            ("reach_ci", "95 % CI"),
            ("reached", "share of runs reaching it"),
            ("ratio", "rollouts / CMA-ES"),
            ("final_mean", "final cost (mean)"),
            ("final_ci", "95 % CI"),
            ("seconds_per_run", "wall s per run"),
            ("time_ratio", "time / CMA-ES"),
            ("wall_median", "wall s to threshold (median)"),
            ("wall_ci", "95 % CI"),
            ("wall_ratio", "wall to threshold / CMA-ES"),
        ],
        rows,
        [
            "Rollouts to threshold: first rollout at which a run's trailing mean cost over the "
            f"last {FINAL_WINDOW} rollouts is at or below the threshold "
            "(`teaching.report.rollouts_to_reach`); a run that never gets there counts as "
            "budget + 1, so a median of budget + 1 means most runs did not reach it.",
            "Confidence intervals: percentile bootstrap (2000 resamples) over the runs.",
            "The hybrids (sequential, simultaneous) are advised by the simulated teacher "
            "(η = 0): they use information CMA-ES and pure PI^BB do not have.",
            "Wall time per run includes every rollout of the run (runs are batched in "
            "lock-step, as the experiment runner does); the compiled kernel is warmed up first. "
            "Wall time to threshold per run = its rollouts to the threshold x the learner's "
            "wall time per rollout (total wall / runs x rollouts), with the same bootstrap; a "
            "run that never reached the threshold counts budget + 1 rollouts, so for learners "
            "with a share below 1 it is a lower bound.",
        ],
    )
