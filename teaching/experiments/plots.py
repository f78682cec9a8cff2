"""Learning-curve plots in the style of the paper's figures (mean ± std band per agent)."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from coachlab.teaching.agents import Curves
from coachlab.teaching.experiments.spec import LEGACY_NAMES

CurveSet = tuple[str, dict[tuple[str, float], Curves], dict[str, Any]]
"""``(label, curves, summary)`` of one results folder."""

COLORS = {
    "cem": "tab:gray",
    "pibb": "tab:olive",
    "pibb-cma": "tab:blue",
    "coach": "tab:orange",
    "sequential": "tab:green",
    "simultaneous": "tab:red",
    "robust": "tab:purple",
}
LABELS = {
    "cem": "CEM",
    "pibb": "PI$^{BB}$",
    "pibb-cma": "PI$^{BB}$-CMA",
    "coach": "COACH",
    "sequential": "Sequential COACH+PS",
    "simultaneous": "Simultaneous COACH+PS",
    "robust": "Robust COACH+PS (race with PS)",
}


def _perfect_cost(task: str) -> float | None:
    """The task's best possible episode cost (None for an unknown task)."""
    from coachlab.sims.registry import make, task_names

    return make(task).spec.perfect_cost if task in task_names() else None


def plot_curves(
    sets: Sequence[CurveSet],
    eta: float,
    path: Path | IO[bytes],
    *,
    which: str = "cost",
) -> None:
    """Plot mean ± std of cost per rollout for every agent at one eta.

    Args:
        sets: ``(label, curves, summary)`` per results folder (several overlay; label prefixes).
        eta: Mistake probability to plot (PS agents are taken at whatever eta they have).
        path: PNG file (or binary stream) to write.
        which: "cost" (executed rollouts, as the paper plots) or "policy_cost" (mean policy).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=110)
    styles = ["-", "--", ":", "-."]
    task = ""
    for i_set, (label, curves, summary) in enumerate(sets):
        # summary.json files written before the field names were shared use the old ones.
        spec = {LEGACY_NAMES.get(k, k): v for k, v in summary.get("spec", {}).items()}
        task = spec.get("task", task)
        best = _perfect_cost(task)
        prefix = f"{label}: " if len(sets) > 1 else ""
        for (agent, e), c in sorted(curves.items()):
            if e != eta and not (
                agent in ("cem", "pibb", "pibb-cma") and (agent, eta) not in curves
            ):
                continue
            data = getattr(c, which)
            x = np.arange(1, data.shape[1] + 1)
            if which == "policy_cost":
                keep = ~np.all(np.isnan(data), axis=0)
                x, data = x[keep], data[:, keep]
            if data.size == 0:
                continue
            mean = np.nanmean(data, axis=0)
            std = np.nanstd(data, axis=0)
            color = COLORS.get(agent)
            ax.plot(
                x,
                mean,
                styles[i_set % 4],
                color=color,
                lw=1.4,
                label=prefix + LABELS.get(agent, agent),
            )
            # Costs are bounded below by the task's perfect cost: do not draw the band past it.
            lower = mean - std if best is None else np.maximum(mean - std, best)
            ax.fill_between(x, lower, mean + std, color=color, alpha=0.15, lw=0)
        if "sequential" in {a for a, _ in curves} and spec.get("coach_episodes"):
            ax.axvline(spec["coach_episodes"], color=COLORS["sequential"], ls=":", lw=1)
        tcost = summary.get("teacher_cost")
        if tcost is not None:
            ax.axhline(tcost, color="k", ls="--", lw=1, label=prefix + "teacher policy")
    ax.set_xlabel("rollout")
    ax.set_ylabel("cost" if which == "cost" else "cost of the mean policy")
    ax.set_title(f"{task}, η = {eta:g}" + ("" if which == "cost" else " (mean policy)"))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


def render_plots(sets: Sequence[CurveSet]) -> dict[str, bytes]:
    """One PNG per eta and kind, by name (``curves_eta0.2``, ``curves_eta0.2_policy``, ...)."""
    etas = sorted({e for _, curves, _ in sets for (_, e) in curves})
    out = {}
    for eta in etas:
        for which, suffix in (("cost", ""), ("policy_cost", "_policy")):
            buf = io.BytesIO()
            plot_curves(sets, eta, buf, which=which)
            out[f"curves_eta{eta:g}{suffix}"] = buf.getvalue()
    return out


def write_plots(sets: Sequence[CurveSet], out_dir: Path) -> list[Path]:
    """Write :func:`render_plots` into ``out_dir``; returns the files written."""
    written = []
    for name, png in render_plots(sets).items():
        path = out_dir / f"{name}.png"
        path.write_bytes(png)
        written.append(path)
    return written
