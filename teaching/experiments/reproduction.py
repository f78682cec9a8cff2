"""docs/reproduction.md and the README's numbers, generated from docs/results/ (issue 10).

``coachlab report collect RESULTS`` turns finished ``coachlab experiment --preset all`` outputs
into the small committed ``docs/results/<preset>/summary.json`` (recomputed from curves.csv with
:func:`coachlab.teaching.experiments.report.summarise_curves`) plus the plots;
``coachlab report sigma`` records the search covariance over rollouts;
``coachlab report render`` rewrites every generated block of the docs from those files, and
``--check`` (and tests/test_reproduction_doc.py) fails when a doc disagrees with the generator.

A generated block sits between ``<!-- report:NAME -->`` and ``<!-- /report:NAME -->``.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from coachlab.learners.agent import Plan, after, mean_policy, next_thetas, start
from coachlab.learners.features import RBFGrid
from coachlab.learners.search import SearchConfig
from coachlab.sims.registry import make
from coachlab.teaching.defaults import PS_SIGMA0
from coachlab.teaching.episodes import run_batch
from coachlab.teaching.experiments.report import THRESHOLDS, read_curves, summarise_curves

ROOT = Path(__file__).resolve().parents[2]
DOCS_RESULTS = ROOT / "docs" / "results"
DOCS = (ROOT / "docs" / "reproduction.md", ROOT / "README.md")
PRESET_ORDER = ("fig4", "fig5", "fig6", "fig7", "fig10", "fig12")
_BLOCK = re.compile(r"(<!-- report:([\w-]+) -->\n)(.*?)(<!-- /report:\2 -->)", re.S)

#: What each preset stands for: the paper's figure, its setup, and its claim (paper text).
PAPER: dict[str, tuple[str, str, str]] = {
    "fig4": (
        "Fig. 4",
        "simulated cart-pole, pure policy search, 50 runs",
        "PI^BB-CMA ends best; both PI^BB variants beat CEM; covariance adaptation improves "
        "PI^BB by 10 %",
    ),
    "fig5": (
        "Fig. 5",
        "simulated cart-pole, simulated teacher (a pre-trained policy), eta = 0",
        "advised agents converge far faster than PS; hybrids end best",
    ),
    "fig6": ("Fig. 6", "as Fig. 5, eta = 0.2", "the same with 20 % wrong advice"),
    "fig7": (
        "Fig. 7",
        "as Fig. 5, eta = 0.4",
        "COACH suffers from 40 % wrong advice; the hybrids much less",
    ),
    "fig10": (
        "Fig. 10",
        "pendulum swing-up, FIVE PEOPLE teaching (real and simulated pendulum)",
        "advised agents beat PS; hybrids end best; Simultaneous slower than COACH at first",
    ),
    "fig12": (
        "Fig. 12",
        "real 3-DoF arm, PEOPLE teaching (COACH and Sequential advised in the first 5 "
        "rollouts, Simultaneous whenever the user wanted)",
        "hybrids far below PS; Simultaneous slowest at first, beats COACH after 40 rollouts",
    ),
}


def collect(results: Path, out: Path = DOCS_RESULTS, timing: dict[str, Any] | None = None) -> None:
    """Write ``out/<preset>/summary.json`` (and the plots) from experiment folders.

    Args:
        results: A ``--preset all`` output folder (one sub-folder per preset).
        out: Where the committed summaries go.
        timing: Wall and CPU time of the whole run, the load average, the commit (written to
            ``out/timing.json``).
    """
    for preset in PRESET_ORDER:
        folder = results / preset
        if not (folder / "curves.csv").exists():
            continue
        old = json.loads((folder / "summary.json").read_text())
        spec = old["spec"]
        curves = read_curves(folder / "curves.csv")
        etas = tuple(float(e) for e in spec["eta"])
        agents = tuple(a for a in spec["agents"] if a != "teacher")
        summary = {
            **{k: v for k, v in old.items() if k != "results"},
            "preset": preset,
            "results": summarise_curves(spec["task"], etas, agents, curves),
        }
        dest = out / preset
        dest.mkdir(parents=True, exist_ok=True)
        (dest / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
        for png in folder.glob("curves_eta*.png"):
            shutil.copyfile(png, dest / png.name)
    if timing is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "timing.json").write_text(json.dumps(timing, indent=1) + "\n")


def sigma_trace(runs: int = 20, rollouts: int = 300, seed: int = 0) -> dict[str, Any]:
    """Mean search variance (trace(Sigma) / n_params) after every update, cart-pole, per method.

    Runs the agent protocol (the same functions as every experiment) for CEM, PI^BB and PI^BB-CMA
    with their default search configs; returns per method the mean over runs of the variance
    after each update, in units of sigma0^2.
    """
    task = make("cartpole")
    grid = RBFGrid.for_task(task.spec)
    n_params = grid.n_features * task.spec.n_action
    sigma0 = PS_SIGMA0["cartpole"]
    out: dict[str, Any] = {"task": "cartpole", "runs": runs, "rollouts": rollouts, "seed": seed}
    for method in ("cem", "pibb", "pibb-cma"):
        config = SearchConfig.for_method(method, sigma0=sigma0)  # type: ignore[arg-type]
        plan = Plan(method, config)
        rng = np.random.default_rng(seed)
        state = start(plan, np.zeros((runs, n_params)), rng)
        trace, costs = [], []
        while state.n_rollouts < rollouts:
            thetas = next_thetas(state)
            k = thetas.shape[1]
            batch = run_batch(task, grid, thetas.reshape(runs * k, grid.n_features, 1), rng=rng)
            state = after(plan, state, thetas, thetas, batch.costs.reshape(runs, k), rng=rng)
            assert state.dist is not None
            trace.append(float(np.mean(state.dist.cov) / sigma0**2))
            policy = mean_policy(state).reshape(runs, grid.n_features, 1)
            costs.append(float(np.mean(run_batch(task, grid, policy, rng=rng).costs)))
        floor = (config.floor * config.sigma0) ** 2 / sigma0**2
        out[method] = {"variance_over_sigma0_sq": trace, "policy_cost": costs, "floor": floor}
    return out


def teacher_spread(
    agents: tuple[str, ...] = ("coach", "simultaneous"),
    runs: int = 10,
    rollouts: int = 60,
    seed: int = 0,
) -> dict[str, Any]:
    """Fig. 5's advised agents under every shipped cart-pole teacher (the spread over teachers).

    Each teacher file (the shipped one and the ``_seedN`` ones, all made from the same recipe with
    different seeds) teaches ``runs`` runs of each agent at eta 0 with Fig. 5's settings; per
    teacher: its own cost, each agent's final cost and rollouts to the fixed threshold.
    """
    from coachlab.teaching import teachers as t
    from coachlab.teaching.agents import run_agent
    from coachlab.teaching.experiments.presets import resolve
    from coachlab.teaching.experiments.report import per_run_final, rollouts_to_reach

    spec = resolve("fig5", {"runs": runs, "rollouts": rollouts, "seed": seed})
    config = spec.agent_config()
    task = make("cartpole")
    threshold = THRESHOLDS["cartpole"]
    out: dict[str, Any] = {"runs": runs, "rollouts": rollouts, "seed": seed, "teachers": {}}
    for path in t.teacher_files("cartpole"):
        data = json.loads(path.read_text())
        policy = t.rbf_teacher(np.asarray(data["theta"], dtype=np.float64), task)
        entry: dict[str, Any] = {"seed": data["recipe"]["seed"], "own_cost": data["cost"]}
        for agent in agents:
            curves = run_agent(
                task,
                agent,
                0.0,
                runs,
                rollouts,
                config=config,
                teacher=policy,
                rng=np.random.default_rng(seed),
            )
            entry[agent] = {
                "final_cost_mean": float(np.mean(per_run_final(curves.cost))),
                "rollouts_to_threshold": rollouts_to_reach(curves.cost, threshold),
            }
        out["teachers"][path.name] = entry
    return out


def table_spread(data: dict[str, Any]) -> str:
    """One row per teacher, then the range and a bootstrap CI over teachers."""
    from coachlab.teaching.experiments.report import bootstrap_ci

    sp = data["spread"]
    teachers = sp["teachers"]
    agents = [k for k in next(iter(teachers.values())) if k not in ("seed", "own_cost")]
    head = " | ".join(f"{a} final | {a} rollouts to threshold" for a in agents)
    lines = [
        f"eta 0, Fig. 5's settings, {sp['runs']} runs x {sp['rollouts']} rollouts per teacher "
        f"and agent, seed {sp['seed']}",
        "",
        f"| teacher (recipe seed) | own cost | {head} |",
        "|---|---|" + "---|---|" * len(agents),
    ]
    for entry in teachers.values():
        row = " | ".join(
            f"{_f(entry[a]['final_cost_mean'])} | {entry[a]['rollouts_to_threshold'] or 'never'}"
            for a in agents
        )
        lines.append(f"| {entry['seed']} | {_f(entry['own_cost'])} | {row} |")
    cells: list[str] = []
    for a in agents:
        finals = np.array([e[a]["final_cost_mean"] for e in teachers.values()])
        cells.append(f"{_f(float(finals.mean()))} {_ci(bootstrap_ci(finals))}")
        reach = [e[a]["rollouts_to_threshold"] for e in teachers.values()]
        hit = [r for r in reach if r is not None]
        cells.append(f"{len(hit)} of {len(reach)} reach it")
    lines.append("| mean over teachers [95 % CI] | | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_sigma(data: dict[str, Any], path: Path) -> None:
    """Plot the variance traces of :func:`sigma_trace` (log scale) to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for method in ("cem", "pibb", "pibb-cma"):
        trace = data[method]["variance_over_sigma0_sq"]
        x = 10 * (np.arange(len(trace)) + 1)
        ax.semilogy(x, trace, label=method)
    ax.axhline(data["pibb-cma"]["floor"], color="grey", ls=":", label="pibb-cma floor")
    ax.set_xlabel("rollout")
    ax.set_ylabel("mean variance / sigma0^2")
    ax.set_title(f"cart-pole, {data['runs']} runs: trace(Sigma)/n over rollouts")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# Rendering


def load(folder: Path = DOCS_RESULTS) -> dict[str, Any]:
    """Every committed summary (by preset), plus ``timing`` and ``sigma`` when present."""
    out: dict[str, Any] = {}
    for preset in PRESET_ORDER:
        path = folder / preset / "summary.json"
        if path.exists():
            out[preset] = json.loads(path.read_text())
    for name in ("timing", "sigma", "spread"):
        path = folder / (f"{name}.json" if name == "timing" else f"{name}/summary.json")
        if path.exists():
            out[name] = json.loads(path.read_text())
    return out


def _f(v: float | None, digits: int = 4) -> str:
    if v is None:
        return "-"
    return f"{v:.{digits}g}"


def _ci(ci: list[float] | None, digits: int = 4) -> str:
    return "-" if not ci else f"[{_f(ci[0], digits)}, {_f(ci[1], digits)}]"


def _agents(summary: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    eta, entry = next(iter(summary["results"].items()))
    return eta, entry


def _reach(info: dict[str, Any]) -> str:
    fx = info.get("fixed_threshold", {})
    r = fx.get("rollouts")
    return "never" if r is None else f"{r} {_ci(fx.get('rollouts_ci'), 3)}"


def _speed(info: dict[str, Any]) -> str:
    fx = info.get("fixed_threshold", {})
    s = fx.get("speedup")
    if s is None:
        return "-"
    bound = ">= " if fx.get("speedup_is_lower_bound") else ""
    return f"{bound}{s:.3g}x {_ci(fx.get('speedup_ci'), 3)}"


def _at(info: dict[str, Any], rollout: int) -> str:
    curve = info["curve_mean"]
    return _f(curve[rollout - 1]) if rollout <= len(curve) else "-"


def table_preset(summary: dict[str, Any]) -> str:
    """One preset: executed cost at fixed rollouts, final cost and CI, reach, speed-up."""
    spec = summary["spec"]
    eta, entry = _agents(summary)
    n = spec["rollouts"]
    marks = [r for r in (1, 10, 20, 50, 100, 300, 1000) if r <= n]
    fixed = entry.get("fixed_threshold", {})
    head = (
        f"{spec['task']}, eta {eta}, {spec['runs']} runs x {n} rollouts, seed {spec['seed']}; "
        f"teacher's own cost {_f(summary.get('teacher_cost'))}; fixed threshold "
        f"{_f(fixed.get('value'))}; wall time {summary['wall_time_s']:.0f} s"
    )
    cols = " | ".join(f"r{r}" for r in marks)
    lines = [
        head,
        "",
        f"| agent | {cols} | final (last 10) [95 % CI] | mean policy at end [95 % CI] "
        "| rollouts to threshold [CI] | speed-up vs PI^BB-CMA [CI] |",
        "|---|" + "---|" * len(marks) + "---|---|---|---|",
    ]
    for agent, info in entry["agents"].items():
        at = " | ".join(_at(info, r) for r in marks)
        lines.append(
            f"| {agent} | {at} | {_f(info['final_cost_mean'])} {_ci(info['final_cost_ci'])} | "
            f"{_f(info.get('final_policy_cost_mean'))} {_ci(info.get('final_policy_cost_ci'))} | "
            f"{_reach(info)} | {_speed(info)} |"
        )
    return "\n".join(lines)


def _final(summary: dict[str, Any], agent: str) -> np.ndarray:
    return np.asarray(_agents(summary)[1]["agents"][agent]["final_cost_runs"], float)


def table_fig4(summary: dict[str, Any]) -> str:
    """Fig. 4 pairwise differences of the final cost with bootstrap 95 % CIs."""
    from coachlab.teaching.experiments.report import diff_ci

    lines = [
        "| comparison | mean difference of final cost | 95 % CI | verdict |",
        "|---|---|---|---|",
    ]
    for a, b in (("pibb-cma", "pibb"), ("pibb-cma", "cem"), ("pibb", "cem")):
        x, y = _final(summary, a), _final(summary, b)
        ci = diff_ci(x, y)
        verdict = f"{a} better" if ci[1] < 0 else (f"{b} better" if ci[0] > 0 else "no difference")
        lines.append(f"| {a} - {b} | {_f(float(x.mean() - y.mean()))} | {_ci(ci)} | {verdict} |")
    return "\n".join(lines)


def table_timing(data: dict[str, Any]) -> str:
    """Wall time per preset and of the whole run, CPU time, load average, commit."""
    t = data.get("timing")
    own = (t or {}).get("preset_wall_s", {})
    lines = ["| preset | runs x rollouts | wall time |", "|---|---|---|"]
    for preset in PRESET_ORDER:
        if preset in data:
            s = data[preset]
            spec = s["spec"]
            wall = own.get(preset, s["wall_time_s"])
            mark = " (own run)" if preset in own else ""
            lines.append(f"| {preset} | {spec['runs']} x {spec['rollouts']} | {wall:.0f} s{mark} |")
    if t:
        lines.append(
            f"| **all** | {t.get('runs', '-')} runs "
            f"| **{t['wall_s']:.0f} s** wall, {t['cpu_s']:.0f} s CPU "
            f"(jobs: {t['jobs']}; load average {t['load_start']} at the start, "
            f"{t['load_end']} at the end; commit {t['commit']}) |"
        )
        for name, wall in t.get("teacher_build_s", {}).items():
            lines.append(f"| teacher {name} | full recipe | {wall:.0f} s |")
    return "\n".join(lines)


def table_sigma(data: dict[str, Any]) -> str:
    """The variance trace at a few rollouts."""
    sig = data["sigma"]
    marks = [10, 50, 100, 200, sig["rollouts"]]
    lines = [
        f"cart-pole, {sig['runs']} runs, seed {sig['seed']}: mean variance / sigma0^2 after "
        "the update at rollout r (and the mean policy's cost there)",
        "",
        "| method | " + " | ".join(f"r{r}" for r in marks) + " | floor |",
        "|---|" + "---|" * (len(marks) + 1),
    ]
    for method in ("cem", "pibb", "pibb-cma"):
        m = sig[method]
        cells = [
            f"{m['variance_over_sigma0_sq'][r // 10 - 1]:.3g} ({m['policy_cost'][r // 10 - 1]:.4g})"
            for r in marks
        ]
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {m['floor']:.3g} |")
    return "\n".join(lines)


def table_thresholds() -> str:
    """The fixed thresholds per task."""
    lines = ["| task | threshold |", "|---|---|"]
    lines += [f"| {task} | {value:g} |" for task, value in THRESHOLDS.items()]
    return "\n".join(lines)


def table_claims(data: dict[str, Any]) -> str:
    """Per figure: paper claim, paper setup, ours (measured), verdict (from the numbers)."""
    lines = ["| figure | paper's setup | paper's claim | ours | verdict |", "|---|---|---|---|---|"]
    for preset in PRESET_ORDER:
        if preset not in data:
            continue
        fig, setup, claim = PAPER[preset]
        ours, verdict = _verdict(preset, data[preset])
        lines.append(f"| {fig} | {setup} | {claim} | {ours} | {verdict} |")
    return "\n".join(lines)


def _verdict(preset: str, summary: dict[str, Any]) -> tuple[str, str]:
    agents = _agents(summary)[1]["agents"]
    lower_better = {a: info["final_cost_mean"] for a, info in agents.items()}
    order = sorted(lower_better, key=lower_better.__getitem__)
    ours = "final cost: " + ", ".join(f"{a} {_f(lower_better[a])}" for a in order)
    if preset == "fig4":
        from coachlab.teaching.experiments.report import diff_ci

        cma_pibb = diff_ci(_final(summary, "pibb-cma"), _final(summary, "pibb"))
        both_beat_cem = all(
            diff_ci(_final(summary, a), _final(summary, "cem"))[1] < 0 for a in ("pibb", "pibb-cma")
        )
        parts = [
            "PI^BB variants beat CEM: " + ("yes" if both_beat_cem else "no"),
            "PI^BB-CMA beats PI^BB: "
            + (
                "yes"
                if cma_pibb[1] < 0
                else "no (PI^BB better)"
                if cma_pibb[0] > 0
                else "no significant difference"
            ),
        ]
        return ours, "; ".join(parts)
    ps = agents.get("pibb-cma")
    advised = [a for a in ("coach", "sequential", "simultaneous") if a in agents]
    faster = [
        a for a in advised if agents[a].get("fixed_threshold", {}).get("speedup_ci", [0.0])[0] > 1.0
    ]
    best_hybrid = min(("sequential", "simultaneous"), key=lambda a: lower_better[a])
    hybrids_best = lower_better[best_hybrid] <= min(lower_better[a] for a in agents)
    parts = [
        f"advised faster than PS to the threshold (CI above 1x): {', '.join(faster) or 'none'}",
        "a hybrid ends best: " + ("yes" if hybrids_best else f"no ({order[0]} does)"),
    ]
    if ps is not None:
        parts.append(f"PS ends at {_f(ps['final_cost_mean'])}")
    return ours, "; ".join(parts)


def table_readme(data: dict[str, Any]) -> str:
    """The README's short version: verdict per figure and the run's wall time."""
    lines = ["| figure | verdict (simulated teachers; see docs/reproduction.md) |", "|---|---|"]
    for preset in PRESET_ORDER:
        if preset in data:
            lines.append(f"| {PAPER[preset][0]} | {_verdict(preset, data[preset])[1]} |")
    t = data.get("timing")
    if t:
        runs = {data[p]["spec"]["runs"] for p in PRESET_ORDER if p in data}
        lines += [
            "",
            f"`--preset all` ({', '.join(str(r) for r in sorted(runs))} runs): "
            f"{t['wall_s']:.0f} s wall, {t['cpu_s']:.0f} s CPU on this 2-core machine "
            f"(load average {t['load_start']} at the start).",
        ]
    return "\n".join(lines)


#: Block name -> how it is made from the loaded results.
RENDERERS: dict[str, Callable[[dict[str, Any]], str]] = {
    "timing": table_timing,
    "readme": table_readme,
    "claims": table_claims,
    "thresholds": lambda d: table_thresholds(),
    "sigma": table_sigma,
    "spread": table_spread,
    "fig4-diff": lambda d: table_fig4(d["fig4"]),
    **{p: (lambda d, p=p: table_preset(d[p])) for p in PRESET_ORDER},  # type: ignore[misc]
}


def render_text(text: str, data: dict[str, Any]) -> str:
    """``text`` with every generated block replaced by what the generator makes now.

    Raises:
        KeyError: For a block name without a renderer, or whose results are missing.
    """

    def sub(m: re.Match[str]) -> str:
        name = m.group(2)
        if name not in RENDERERS:
            raise KeyError(f"no renderer for block {name!r}")
        return m.group(1) + RENDERERS[name](data).rstrip("\n") + "\n" + m.group(4)

    return _BLOCK.sub(sub, text)


def blocks_in(text: str) -> list[str]:
    """Names of the generated blocks in ``text``."""
    return [m.group(2) for m in _BLOCK.finditer(text)]


def stale(docs: tuple[Path, ...] = DOCS, folder: Path = DOCS_RESULTS) -> list[Path]:
    """The docs whose generated blocks differ from the generator's output."""
    data = load(folder)
    return [p for p in docs if render_text(p.read_text(), data) != p.read_text()]


def render(docs: tuple[Path, ...] = DOCS, folder: Path = DOCS_RESULTS) -> list[Path]:
    """Rewrite the generated blocks of ``docs``; returns the files that changed."""
    data = load(folder)
    changed = []
    for path in docs:
        old = path.read_text()
        new = render_text(old, data)
        if new != old:
            path.write_text(new)
            changed.append(path)
    return changed
