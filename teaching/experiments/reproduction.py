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
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from coachlab.docblocks import around_block
from coachlab.learners.agent import PS_AGENTS, Plan, after, mean_policy, next_thetas, start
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


def sigma_trace(runs: int = 50, rollouts: int = 300, seed: int = 0) -> dict[str, Any]:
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


#: Fig. 5's advised agents, run under every shipped cart-pole teacher by :func:`teacher_spread`.
SPREAD_AGENTS = ("coach", "sequential", "simultaneous")


def teacher_spread(
    agents: tuple[str, ...] = SPREAD_AGENTS,
    runs: int = 25,
    rollouts: int = 300,
    seed: int = 0,
    jobs: int = 1,
) -> dict[str, Any]:
    """Fig. 5's advised agents under every shipped cart-pole teacher (the spread over teachers).

    Every teacher file (the shipped one and the ``_seedN`` ones, all made by the same recipe with
    other seeds, each picked by its own cost before any learning result was seen) teaches the
    same blocks of Fig. 5 (eta 0, the same seeds: under the shipped teacher the curves are the
    first ``runs`` x ``rollouts`` of Fig. 5's). PI^BB-CMA, which no teacher advises, runs once
    as the reference of the speed-up.

    Args:
        agents: Advised agents.
        runs: Runs per teacher and agent.
        rollouts: Rollouts per run.
        seed: Master seed (Fig. 5's is 0).
        jobs: Worker processes.

    Returns:
        Per teacher and agent: the final cost with a CI over runs, rollouts to the fixed threshold
        and the speed-up over PI^BB-CMA with CIs over runs; per agent over teachers: the mean with
        a CI over teachers and one over teachers and runs (:func:`_over_teachers`).
    """
    from coachlab.teaching import teachers as t
    from coachlab.teaching.experiments.presets import resolve
    from coachlab.teaching.experiments.report import (
        bootstrap_ci,
        final_stats,
        per_run_final,
        reach_ci,
    )

    spec = resolve("fig5", {"runs": runs, "rollouts": rollouts, "seed": seed})
    threshold = THRESHOLDS["cartpole"]
    files = t.teacher_files("cartpole")
    spread = spread_curves(spec, agents, jobs)
    merged = {(name, agent): c for (name, agent, _), (c, _) in spread.items()}
    ref = merged[("", "pibb-cma")]
    out: dict[str, Any] = {
        "task": "cartpole",
        "eta": 0.0,
        "runs": runs,
        "rollouts": rollouts,
        "seed": seed,
        "threshold": threshold,
        "selection": "each teacher: the best of its recipe's candidates by own mean cost from "
        "random starts (coachlab.teaching.teachers.Recipe, pick 'best')",
        "reference": {
            "agent": "pibb-cma",
            "final_cost_mean": final_stats(ref)[0],
            "fixed_threshold": reach_ci(ref, None, threshold),
        },
        "teachers": {},
    }
    for path in files:
        data = json.loads(path.read_text())
        entry: dict[str, Any] = {
            "seed": data["recipe"]["seed"],
            "own_cost": data["cost"],
            "agents": {},
        }
        for agent in agents:
            c = merged[(path.name, agent)]
            finals = per_run_final(c)
            entry["agents"][agent] = {
                "final_cost_mean": float(finals.mean()),
                "final_cost_ci": bootstrap_ci(finals),
                "fixed_threshold": reach_ci(c, ref, threshold),
            }
        out["teachers"][path.name] = entry
    out["over_teachers"] = {
        agent: _over_teachers([merged[(p.name, agent)] for p in files], ref, threshold)
        for agent in agents
    }
    return out


def spread_curves(spec: Any, agents: tuple[str, ...], jobs: int = 1) -> dict[Any, Any]:
    """Executed costs of ``agents`` under every shipped cart-pole teacher, and of PI^BB-CMA.

    Args:
        spec: The cart-pole experiment (its etas, runs, rollouts and seed); PI^BB-CMA runs once
            (no teacher) when ``spec`` lists it.
        agents: Advised agents of ``spec`` to run under each teacher file.
        jobs: Worker processes.

    Returns:
        ``(teacher file name, agent, eta)`` -> ``(runs, rollouts)`` executed costs and
        corrections per rollout; the teacher name is "" for PI^BB-CMA.
    """
    from coachlab.teaching import teachers as t
    from coachlab.teaching.experiments.blocks import blocks, run_block
    from coachlab.teaching.experiments.executors import WorkerPool

    task = make("cartpole")
    todo: list[tuple[str, Any, Any]] = []  # (teacher file or "", block, policy)
    for block in blocks(spec):
        if block.agent == "pibb-cma":
            todo.append(("", block, None))
    for path in t.teacher_files("cartpole"):
        policy = t.rbf_teacher(np.asarray(json.loads(path.read_text())["theta"]), task)
        todo += [(path.name, b, policy) for b in blocks(spec) if b.agent in agents]
    if jobs > 1:
        with WorkerPool(jobs) as pool:
            futures = [pool.submit(run_block, spec, b, None, p) for _, b, p in todo]
            parts = [f.result() for f in futures]
    else:
        parts = [run_block(spec, b, None, p) for _, b, p in todo]
    got: dict[tuple[str, str, float], list[Any]] = {}
    for (name, block, _), curves in zip(todo, parts, strict=True):
        got.setdefault((name, block.agent, block.eta), []).append((block.first_run, curves))
    out = {}
    for k, v in got.items():
        ordered = [c for _, c in sorted(v, key=lambda p: p[0])]
        out[k] = (
            np.concatenate([c.cost for c in ordered]),
            np.concatenate([c.n_feedback for c in ordered]),
        )
    return out


def _over_teachers(
    costs: list[Any], ref: Any, threshold: float, n_boot: int = 500
) -> dict[str, Any]:
    """One agent's final cost, rollouts to ``threshold`` and speed-up over teachers.

    "Over teachers": each teacher's value counts once (the mean over teachers, a bootstrap CI
    resampling teachers). "Over teachers and runs": the runs of all teachers pooled into one mean
    curve; the two-level bootstrap resamples teachers, then runs within each resampled teacher
    (and the reference's runs), so the interval holds both sources of spread. A curve that never
    reaches the threshold counts as the budget (as in :func:`~coachlab.teaching.experiments.
    report.reach_ci`).

    Args:
        costs: Per teacher, the ``(n_runs, n_rollouts)`` executed costs.
        ref: ``(n_runs, n_rollouts)`` executed costs of the PS reference.
        threshold: The fixed threshold.
        n_boot: Resamples of the two-level bootstrap.
    """
    from coachlab.teaching.experiments.report import (
        BOOT_SEED,
        bootstrap_ci,
        per_run_final,
        rollouts_to_reach,
    )

    budget = costs[0].shape[1]

    def reach(c: Any) -> int:
        r = rollouts_to_reach(c, threshold)
        return budget if r is None else r

    ref_reach = reach(ref)
    finals = np.array([per_run_final(c).mean() for c in costs])
    reaches = np.array([float(reach(c)) for c in costs])
    speeds = ref_reach / reaches
    rng = np.random.default_rng(BOOT_SEED)
    boot_final, boot_reach, boot_speed = [], [], []
    n_t = len(costs)
    for _ in range(n_boot):
        picks = [costs[i] for i in rng.integers(0, n_t, n_t)]
        pooled = np.concatenate([c[rng.integers(0, c.shape[0], c.shape[0])] for c in picks])
        r = reach(pooled)
        rr = reach(ref[rng.integers(0, ref.shape[0], ref.shape[0])])
        boot_final.append(per_run_final(pooled).mean())
        boot_reach.append(r)
        boot_speed.append(rr / r)
    pooled_all = np.concatenate(costs)

    def pct(v: Sequence[float]) -> list[float]:
        return [float(x) for x in np.percentile(v, [2.5, 97.5])]

    return {
        "n_teachers": n_t,
        "final_cost_per_teacher": [float(v) for v in finals],
        "final_cost_mean": float(finals.mean()),
        "final_cost_ci_teachers": bootstrap_ci(finals),
        "final_cost_ci_teachers_runs": pct(boot_final),
        "rollouts_per_teacher": [int(v) for v in reaches],
        "rollouts_mean": float(reaches.mean()),
        "rollouts_ci_teachers": bootstrap_ci(reaches),
        "rollouts_pooled": reach(pooled_all),
        "rollouts_ci_teachers_runs": pct(boot_reach),
        "n_teachers_reaching": int(np.sum(reaches < budget)),
        "reference_rollouts": ref_reach,
        "speedup_is_lower_bound": ref_reach == budget,
        "speedup_per_teacher": [float(v) for v in speeds],
        "speedup_mean": float(speeds.mean()),
        "speedup_ci_teachers": bootstrap_ci(speeds),
        "speedup_pooled": ref_reach / reach(pooled_all),
        "speedup_ci_teachers_runs": pct(boot_speed),
    }


def table_spread(data: dict[str, Any]) -> str:
    """Per teacher and agent: final cost, rollouts to threshold, speed-up; then over teachers."""
    sp = data["spread"]
    teachers = sp["teachers"]
    agents = list(sp["over_teachers"])
    ref = sp["reference"]
    bound = ">= " if ref["fixed_threshold"]["rollouts"] is None else ""
    lines = [
        f"cart-pole, eta 0, Fig. 5's settings and seeds, {sp['runs']} runs x {sp['rollouts']} "
        f"rollouts per teacher and agent, seed {sp['seed']}; fixed threshold "
        f"{_f(sp['threshold'])}; reference PI^BB-CMA (no teacher): final cost "
        f"{_f(ref['final_cost_mean'])}, reaches the threshold: "
        f"{ref['fixed_threshold']['rollouts'] or 'never (counted as the budget)'}",
        "",
        "Final cost (mean of each run's last 10 rollouts) [95 % CI over runs]:",
        "",
        "| teacher (recipe seed) | own cost | " + " | ".join(agents) + " |",
        "|---|---|" + "---|" * len(agents),
    ]
    for entry in teachers.values():
        cells = [
            f"{_f(entry['agents'][a]['final_cost_mean'])} "
            f"{_ci(entry['agents'][a]['final_cost_ci'])}"
            for a in agents
        ]
        lines.append(f"| {entry['seed']} | {_f(entry['own_cost'])} | " + " | ".join(cells) + " |")
    over = sp["over_teachers"]
    lines += [
        "| mean over teachers [CI over teachers] | | "
        + " | ".join(
            f"{_f(over[a]['final_cost_mean'])} {_ci(over[a]['final_cost_ci_teachers'])}"
            for a in agents
        )
        + " |",
        "| pooled [CI over teachers and runs] | | "
        + " | ".join(
            f"{_f(over[a]['final_cost_mean'])} {_ci(over[a]['final_cost_ci_teachers_runs'])}"
            for a in agents
        )
        + " |",
        "",
        "Rollouts to the fixed threshold [95 % CI over runs] (over teachers, a teacher under "
        "which it never reaches it counts as the budget); speed-up over PI^BB-CMA [CI]:",
        "",
        "| teacher (recipe seed) | "
        + " | ".join(f"{a} rollouts | {a} speed-up" for a in agents)
        + " |",
        "|---|" + "---|---|" * len(agents),
    ]
    for entry in teachers.values():
        cells = [f"{_reach(entry['agents'][a])} | {_speed(entry['agents'][a])}" for a in agents]
        lines.append(f"| {entry['seed']} | " + " | ".join(cells) + " |")
    lines += [
        "| mean over teachers [CI over teachers] | "
        + " | ".join(
            f"{over[a]['rollouts_mean']:.3g} {_ci(over[a]['rollouts_ci_teachers'], 3)} | "
            f"{bound}{over[a]['speedup_mean']:.3g}x {_ci(over[a]['speedup_ci_teachers'], 3)}"
            for a in agents
        )
        + " |",
        "| pooled [CI over teachers and runs] | "
        + " | ".join(
            f"{over[a]['rollouts_pooled']} {_ci(over[a]['rollouts_ci_teachers_runs'], 3)} | "
            f"{bound}{over[a]['speedup_pooled']:.3g}x "
            f"{_ci(over[a]['speedup_ci_teachers_runs'], 3)}"
            for a in agents
        )
        + " |",
        "",
        _spread_verdict(sp),
    ]
    return "\n".join(lines)


def _spread_verdict(sp: dict[str, Any]) -> str:
    """What the spread says about Fig. 5's claims, from the numbers."""
    over = sp["over_teachers"]
    n = next(iter(over.values()))["n_teachers"]
    agents = list(over)
    faster = [a for a in agents if over[a]["speedup_ci_teachers_runs"][0] > 1.0]
    best = {
        name: min(e["agents"], key=lambda a: e["agents"][a]["final_cost_mean"])
        for name, e in sp["teachers"].items()
    }
    hybrid_best = sum(b != "coach" for b in best.values())
    reaching = ", ".join(f"{a} {over[a]['n_teachers_reaching']} of {n}" for a in agents)
    return (
        f"Over the {n} teachers: teachers under which the agent reaches the threshold: "
        f"{reaching}; faster than PI^BB-CMA with the CI over teachers and runs above 1x: "
        f"{', '.join(faster) or 'none'}; a hybrid ends best under {hybrid_best} of {n} teachers "
        "(COACH under the others)."
    )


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
    for name in ("timing", "sigma", "spread", "teachers"):
        flat = name in ("timing", "teachers")
        path = folder / (f"{name}.json" if flat else f"{name}/summary.json")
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
        f"{_f(fixed.get('value'))} (time: see the timing table)"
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
    t = data.get("timing") or {}
    finished = t.get("preset_finished_s", {})
    if finished:  # the presets ran at once on one pool
        lines = [
            "| preset | runs x rollouts | done after (all presets run at once, from the start) |",
            "|---|---|---|",
        ]
    else:
        lines = ["| preset | runs x rollouts | wall time |", "|---|---|---|"]
    for preset in PRESET_ORDER:
        if preset in data:
            s = data[preset]
            spec = s["spec"]
            wall = finished.get(preset, s["wall_time_s"])
            lines.append(f"| {preset} | {spec['runs']} x {spec['rollouts']} | {wall:.0f} s |")
    if t:
        runs = t.get("runs", "-")
        runs = ", ".join(str(r) for r in runs) if isinstance(runs, list) else runs
        lines.append(
            f"| **all** | {runs} runs "
            f"| **{t['wall_s']:.0f} s** wall, {t['cpu_s']:.0f} s CPU "
            f"(jobs: {t['jobs']}; {_nice(t)}; load average {t['load_start']} "
            "at the start, "
            f"{t['load_end']} at the end; commit {t['commit']}) |"
        )
    return "\n".join(lines)


def _nice(record: dict[str, Any]) -> str:
    """At what priority a timed run ran (older records did not say)."""
    nice = record.get("nice")
    if nice is None:
        return "priority not recorded"
    return "normal priority" if nice == 0 else f"at nice {nice}"


def table_teachers(data: dict[str, Any]) -> str:
    """The full-recipe rebuild of every shipped teacher: result, own cost, wall and CPU time."""
    t = data["teachers"]
    what = "rebuilt and compared (--check)" if t["check"] else "built"
    lines = [
        f"`coachlab teachers build cartpole{' --check' if t['check'] else ''}`: every teacher "
        f"{what} from its full recipe at commit {t['commit']}, one after the other in one "
        f"process, {_nice(t)} (load average {t['load_start']} at the start, "
        f"{t['load_end']} at the end)",
        "",
        "| teacher file | recipe seed | candidates x rollouts | chosen candidate | own cost "
        "| result | wall time | CPU time |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, e in t["teachers"].items():
        r = e["recipe"]
        lines.append(
            f"| {name} | {r['seed']} | {r['n_candidates']} x {r['n_rollouts']} | {e['chosen']} "
            f"| {_f(e['own_cost'])} | {e['result']} | {e['wall_s']:.0f} s | {e['cpu_s']:.0f} s |"
        )
    wall = sum(e["wall_s"] for e in t["teachers"].values())
    cpu = sum(e["cpu_s"] for e in t["teachers"].values())
    lines.append(f"| **all** | | | | | | **{wall:.0f} s** | {cpu:.0f} s |")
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


def table_advice(summary: dict[str, Any]) -> str:
    """How much advice each advised agent of a preset got: the budget, corrected steps per run."""
    spec = summary["spec"]
    budget = spec.get("advice_rollouts")
    agents = _agents(summary)[1]["agents"]
    lines = [
        "advice in the first "
        + ("all" if budget is None else str(budget))
        + f" rollouts for every advised agent (advice_rollouts = {budget}); epsilon0 "
        f"{spec['epsilon0']:g} x {spec['epsilon_decay']:g} per rollout",
        "",
        "| agent | corrected steps per run (mean over runs, all rollouts) |",
        "|---|---|",
    ]
    for agent, info in agents.items():
        if agent not in PS_AGENTS:
            lines.append(f"| {agent} | {info['feedback_steps_total_mean']:.4g} |")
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
        if preset == "fig5" and "spread" in data:
            sp = data["spread"]
            over = sp["over_teachers"]
            n = len(sp["teachers"])
            ours = "final cost, mean over teachers: " + ", ".join(
                f"{a} {_f(over[a]['final_cost_mean'])} {_ci(over[a]['final_cost_ci_teachers'])}"
                for a in over
            )
            lines.append(
                f"| Fig. 5 under {n} teachers | as Fig. 5, {n} teachers from one recipe "
                f"({sp['runs']} runs each) | {claim} | {ours} | {_spread_verdict(sp)} |"
            )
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
    "teachers": table_teachers,
    "fig4-diff": lambda d: table_fig4(d["fig4"]),
    "fig12-advice": lambda d: table_advice(d["fig12"]),
    **{p: (lambda d, p=p: table_preset(d[p])) for p in PRESET_ORDER},  # type: ignore[misc]
}


def render_text(text: str, data: dict[str, Any]) -> str:
    """``text`` with every generated block replaced by what the generator makes now.

    Raises:
        KeyError: For a block name without a renderer, or whose results are missing.
    """
    done, rest = [], text
    for name in blocks_in(text):  # in order, each block once
        if name not in RENDERERS:
            raise KeyError(f"no renderer for block {name!r}")
        begin, end = f"<!-- report:{name} -->\n", f"<!-- /report:{name} -->"
        head, rest = around_block(rest, begin, end)
        done.append(head + begin + RENDERERS[name](data).rstrip("\n") + "\n" + end)
    return "".join(done) + rest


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
