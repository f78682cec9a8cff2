"""Experiment outputs, made the same way for the CLI and the server.

curves.csv and its JSON twin, summary.json (final costs, rollouts to the threshold, speed-ups),
summary.md and the plots.
"""

from __future__ import annotations

import csv
import io
import json
import math
import platform
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from coachlab import __version__
from coachlab.sims.base import FloatArray
from coachlab.teaching.agents import PS_AGENTS, Curves
from coachlab.teaching.experiments.runner import CURVE_COLUMNS, Results

#: Rollouts averaged at the end of a curve for "final cost" (one PS update's worth).
FINAL_WINDOW = 10


def curves_csv(results: Results) -> str:
    """The text of curves.csv.

    Columns :data:`CURVE_COLUMNS`, values to 6 significant digits, policy_cost empty where not
    evaluated, CRLF line ends (the ``csv`` module's).
    """
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(CURVE_COLUMNS)
    for agent, eta, run, i, cost, policy, n_fb in results.rows():
        writer.writerow(
            [
                agent,
                f"{eta:g}",
                run,
                i,
                f"{cost:.6g}",
                "" if np.isnan(policy) else f"{policy:.6g}",
                n_fb,
            ]
        )
    return buf.getvalue()


def curves_json(results: Results) -> str:
    """The rows of curves.csv as JSON ``{"columns": [...], "rows": [...]}``.

    Made from :meth:`Results.rows`, at full precision; policy_cost null where not evaluated.
    """
    rows = [
        [agent, eta, run, i, cost, None if math.isnan(policy) else policy, n_fb]
        for agent, eta, run, i, cost, policy, n_fb in results.rows()
    ]
    return json.dumps({"columns": list(CURVE_COLUMNS), "rows": rows}, separators=(",", ":"))


def read_curves(path: Path) -> dict[tuple[str, float], Curves]:
    """Read curves.csv back into per-(agent, eta) arrays."""
    raw: dict[tuple[str, float], list[tuple[int, int, float, float, int]]] = {}
    with path.open() as fh:
        for row in csv.DictReader(fh):
            key = (row["agent"], float(row["eta"]))
            policy = float(row["policy_cost"]) if row["policy_cost"] else np.nan
            raw.setdefault(key, []).append(
                (
                    int(row["run"]),
                    int(row["rollout"]),
                    float(row["cost"]),
                    policy,
                    int(row["n_feedback"]),
                )
            )
    out = {}
    for key, rows in raw.items():
        n_runs = max(r[0] for r in rows) + 1
        n_rollouts = max(r[1] for r in rows) + 1
        curves = Curves.empty(n_runs, n_rollouts)
        for run, i, cost, policy, n_fb in rows:
            curves.cost[run, i] = cost
            curves.policy_cost[run, i] = policy
            curves.n_feedback[run, i] = n_fb
        out[key] = curves
    return out


def smoothed_mean(cost: FloatArray, window: int = FINAL_WINDOW) -> FloatArray:
    """Mean over runs, then a trailing moving average over ``window`` rollouts ``(n_rollouts,)``."""
    mean = np.nanmean(cost, axis=0)
    kernel = np.ones(window)
    csum = np.convolve(mean, kernel)[: mean.size]
    counts = np.convolve(np.ones_like(mean), kernel)[: mean.size]
    return csum / counts


def rollouts_to_reach(cost: FloatArray, threshold: float) -> int | None:
    """First rollout (1-based count) at which the smoothed mean curve is <= threshold, or None."""
    curve = smoothed_mean(cost)
    hits = np.flatnonzero(curve <= threshold)
    return int(hits[0]) + 1 if hits.size else None


def final_stats(cost: FloatArray) -> tuple[float, float]:
    """Mean and std across runs of each run's mean cost over the last FINAL_WINDOW rollouts."""
    per_run = np.nanmean(cost[:, -FINAL_WINDOW:], axis=1)
    return float(np.mean(per_run)), float(np.std(per_run))


#: Fixed cost thresholds for "rollouts to threshold" per task (issue 10: a yardstick that does
#: not move with the budget, unlike the PS agent's own final cost). Cart-pole and pendulum: half
#: the perfect cost (-5000 / -500: e.g. balanced at the centre for half the horizon); the arm:
#: a mean error of 10 cm (a third of the zero-effort error, about 30 cm); the wedge: a mean tilt
#: of 0.1 rad (a fifth of the 0.52 rad failure angle).
THRESHOLDS: dict[str, float] = {"cartpole": -2500.0, "pendulum": -250.0, "arm": 10.0, "wedge": 0.1}

#: Bootstrap resamples and seed for every confidence interval (95 %, percentile bootstrap over
#: runs).
N_BOOT = 2000
BOOT_SEED = 0


def reference_agent(agents: tuple[str, ...]) -> str | None:
    """The pure-PS agent speed-ups are measured against (PI^BB-CMA preferred)."""
    for name in ("pibb-cma", "pibb", "cem"):
        if name in agents:
            return name
    return None


def per_run_final(cost: FloatArray) -> FloatArray:
    """Each run's mean cost over its last FINAL_WINDOW rollouts ``(n_runs,)``."""
    out: FloatArray = np.nanmean(cost[:, -FINAL_WINDOW:], axis=1)
    return out


def bootstrap_ci(values: FloatArray, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> list[float]:
    """95 % percentile-bootstrap interval of the mean of ``values`` ``(n,)``."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, values.size, size=(n_boot, values.size))
    means = values[idx].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return [float(lo), float(hi)]


def diff_ci(
    a: FloatArray, b: FloatArray, n_boot: int = N_BOOT, seed: int = BOOT_SEED
) -> list[float]:
    """95 % bootstrap interval of mean(a) - mean(b) (runs resampled independently)."""
    rng = np.random.default_rng(seed)
    ia = rng.integers(0, a.size, size=(n_boot, a.size))
    ib = rng.integers(0, b.size, size=(n_boot, b.size))
    diffs = a[ia].mean(axis=1) - b[ib].mean(axis=1)
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return [float(lo), float(hi)]


def reach_ci(
    cost: FloatArray, ref: FloatArray | None, threshold: float, n_boot: int = 500
) -> dict[str, Any]:
    """Rollouts to ``threshold`` of the mean curve, and its speed-up over ``ref``, with 95 % CIs.

    Runs are resampled with replacement (each agent's independently); a resample whose curve
    never reaches the threshold counts as the budget (so the interval is then a lower bound on
    the rollouts, flagged by ``censored``).

    Args:
        cost: ``(n_runs, n_rollouts)`` executed costs of the agent.
        ref: The same for the pure-PS reference agent, or None.
        threshold: The task's fixed threshold.
        n_boot: Resamples.
    """
    budget = cost.shape[1]
    reach = rollouts_to_reach(cost, threshold)
    rng = np.random.default_rng(BOOT_SEED)
    boots, ratios = [], []
    censored = 0
    for _ in range(n_boot):
        r = rollouts_to_reach(cost[rng.integers(0, cost.shape[0], cost.shape[0])], threshold)
        censored += r is None
        boots.append(budget if r is None else r)
        if ref is not None:
            rr = rollouts_to_reach(ref[rng.integers(0, ref.shape[0], ref.shape[0])], threshold)
            ratios.append((ref.shape[1] if rr is None else rr) / boots[-1])
    out: dict[str, Any] = {
        "rollouts": reach,
        "rollouts_ci": [float(v) for v in np.percentile(boots, [2.5, 97.5])],
        "censored_fraction": censored / n_boot,
    }
    if ref is not None:
        ref_reach = rollouts_to_reach(ref, threshold)
        out["reference_rollouts"] = ref_reach
        if reach is not None:
            out["speedup"] = (ref.shape[1] if ref_reach is None else ref_reach) / reach
            out["speedup_is_lower_bound"] = ref_reach is None
            out["speedup_ci"] = [float(v) for v in np.percentile(ratios, [2.5, 97.5])]
    return out


def _sig(values: FloatArray) -> list[float]:
    return [float(f"{v:.6g}") for v in values]


def summarise(
    results: Results, curves: dict[tuple[str, float], Curves] | None = None
) -> dict[str, Any]:
    """The content of summary.json."""
    spec = results.spec
    curves = curves if curves is not None else results.curves
    return {
        "coachlab_version": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "spec": asdict(spec),
        "teacher_cost": results.teacher_cost,
        "wall_time_s": results.wall_time,
        "results": summarise_curves(spec.task, spec.eta, spec.learning_agents, curves),
    }


def summarise_curves(
    task: str,
    etas: tuple[float, ...],
    agents: tuple[str, ...],
    curves: dict[tuple[str, float], Curves],
) -> dict[str, Any]:
    """The ``results`` part of summary.json: per eta and agent, costs, reach and speed-ups."""
    ref = reference_agent(agents)
    fixed = THRESHOLDS.get(task)
    per_eta: dict[str, Any] = {}
    for eta in etas:
        entry: dict[str, Any] = {"agents": {}}
        threshold = None
        ref_reach = None
        ref_cost = curves[(ref, etas[0])].cost if ref is not None else None
        if ref_cost is not None:
            threshold, _ = final_stats(ref_cost)
            ref_reach = rollouts_to_reach(ref_cost, threshold)
            entry["threshold"] = {
                "value": threshold,
                "definition": f"{ref}'s final mean cost (last {FINAL_WINDOW} rollouts, "
                "mean over runs)",
                "reference_agent": ref,
                "reference_rollouts": ref_reach,
            }
        if fixed is not None:
            entry["fixed_threshold"] = {
                "value": fixed,
                "definition": "THRESHOLDS[task] in coachlab.teaching.experiments.report",
                "reference_agent": ref,
            }
        for agent in agents:
            c = curves[(agent, etas[0] if agent in PS_AGENTS else eta)]
            mean, std = final_stats(c.cost)
            runs = per_run_final(c.cost)
            info: dict[str, Any] = {
                "final_cost_mean": mean,
                "final_cost_std": std,
                "final_cost_ci": bootstrap_ci(runs),
                "final_cost_runs": _sig(runs),
                "n_runs": int(c.cost.shape[0]),
                "curve_mean": _sig(np.nanmean(c.cost, axis=0)),
            }
            finite = c.policy_cost[:, ~np.all(np.isnan(c.policy_cost), axis=0)]
            if finite.size:
                info["final_policy_cost_mean"] = float(np.mean(finite[:, -1]))
                info["final_policy_cost_ci"] = bootstrap_ci(finite[:, -1])
            if threshold is not None:
                reach = rollouts_to_reach(c.cost, threshold)
                info["rollouts_to_threshold"] = reach
                if reach and ref_reach and ref is not None:
                    info["speedup_vs_" + ref] = ref_reach / reach
            if fixed is not None:
                other = None if agent == ref else ref_cost
                info["fixed_threshold"] = reach_ci(c.cost, other, fixed)
            info["feedback_steps_total_mean"] = float(np.mean(c.n_feedback.sum(axis=1)))
            entry["agents"][agent] = info
        per_eta[f"{eta:g}"] = entry
    return per_eta


def speedup_table(summary: dict[str, Any]) -> str:
    """A plain-text table: agent, eta, final cost, rollouts to threshold, speed-up."""
    lines = [f"{'eta':>5} {'agent':<13} {'final cost':>18} {'to threshold':>13} {'speed-up':>9}"]
    for eta, entry in summary["results"].items():
        ref = entry.get("threshold", {}).get("reference_agent")
        for agent, info in entry["agents"].items():
            reach = info.get("rollouts_to_threshold")
            speed = info.get(f"speedup_vs_{ref}") if ref else None
            final = f"{info['final_cost_mean']:>10.1f} ± {info['final_cost_std']:<6.1f}"
            reach_text = "-" if reach is None else str(reach)
            speed_text = "-" if speed is None else f"{speed:.1f}x"
            lines.append(f"{eta:>5} {agent:<13} {final} {reach_text:>13} {speed_text:>9}")
    return "\n".join(lines)


def markdown_summary(summary: dict[str, Any]) -> str:
    """A Markdown table per eta: final executed and mean-policy costs, reach, speed-up."""
    spec = summary["spec"]
    lines = [
        f"**{spec['task']}**, {spec['runs']} runs x {spec['rollouts']} rollouts, "
        f"seed {spec['seed']}; teacher cost: "
        + ("-" if summary.get("teacher_cost") is None else f"{summary['teacher_cost']:.4g}")
        + f"; wall time {summary['wall_time_s']:.0f} s",
        "",
    ]
    for eta, entry in summary["results"].items():
        threshold = entry.get("threshold", {})
        ref = threshold.get("reference_agent")
        value = threshold.get("value")
        lines.append(
            f"eta = {eta}; threshold = {ref}'s final cost "
            + ("-" if value is None else f"{value:.4g}")
        )
        lines.append("")
        lines.append(
            "| agent | final cost (mean ± std) | final mean-policy cost | rollouts to threshold "
            "| speed-up |"
        )
        lines.append("|---|---|---|---|---|")
        for agent, info in entry["agents"].items():
            reach = info.get("rollouts_to_threshold")
            speed = info.get(f"speedup_vs_{ref}") if ref else None
            policy = info.get("final_policy_cost_mean")
            lines.append(
                f"| {agent} | {info['final_cost_mean']:.4g} ± {info['final_cost_std']:.3g} | "
                + ("-" if policy is None else f"{policy:.4g}")
                + f" | {'-' if reach is None else reach} | "
                + ("-" if speed is None else f"{speed:.1f}x")
                + " |"
            )
        lines.append("")
    return "\n".join(lines)


@dataclass(frozen=True)
class Outputs:
    """Everything a finished experiment produces, in memory.

    Attributes:
        curves_csv: The text of curves.csv.
        curves_json: The same rows as JSON (see :func:`curves_json`).
        summary: The content of summary.json.
        plots: PNG bytes by plot name (``curves_eta0.2``, ``curves_eta0.2_policy``, ...).
    """

    curves_csv: str
    curves_json: str
    summary: dict[str, Any]
    plots: dict[str, bytes]


def outputs(results: Results) -> Outputs:
    """Make every output of an experiment (CPU-bound: the server runs it in a worker)."""
    from coachlab.teaching.experiments.plots import render_plots

    summary = summarise(results)
    return Outputs(
        curves_csv(results),
        curves_json(results),
        summary,
        render_plots([("", results.curves, summary)]),
    )


def write_outputs(out: Outputs, folder: Path) -> None:
    """Write curves.csv, summary.json, summary.md and the PNGs into ``folder``."""
    tmp = folder / "curves.csv.tmp"
    tmp.write_text(out.curves_csv, newline="")
    tmp.replace(folder / "curves.csv")
    (folder / "summary.json").write_text(json.dumps(out.summary, indent=1))
    (folder / "summary.md").write_text(markdown_summary(out.summary) + "\n")
    for name, png in out.plots.items():
        (folder / f"{name}.png").write_bytes(png)
