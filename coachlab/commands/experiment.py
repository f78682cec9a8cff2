"""``coachlab experiment``: reproduce the paper's simulated experiments headless."""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from coachlab.cli import UsageError

#: Presets, one per figure of the paper (Celemin et al. 2019) that uses simulated teachers.
PRESETS: dict[str, dict[str, Any]] = {
    "fig4": {
        "task": "cartpole",
        "agents": ("cem", "pibb", "pibb-cma"),
        "etas": (0.0,),
        "n_rollouts": 1000,
    },
    "fig5": {
        "task": "cartpole",
        "agents": ("coach", "sequential", "simultaneous", "pibb-cma", "teacher"),
        "etas": (0.0,),
        "n_rollouts": 300,
    },
    "fig6": {
        "task": "cartpole",
        "agents": ("coach", "sequential", "simultaneous", "pibb-cma", "teacher"),
        "etas": (0.2,),
        "n_rollouts": 300,
    },
    "fig7": {
        "task": "cartpole",
        "agents": ("coach", "sequential", "simultaneous", "pibb-cma", "teacher"),
        "etas": (0.4,),
        "n_rollouts": 300,
    },
    "fig10": {
        "task": "pendulum",
        "agents": ("coach", "sequential", "simultaneous", "pibb-cma", "teacher"),
        "etas": (0.0,),
        "n_rollouts": 300,
    },
    "fig12": {
        "task": "arm",
        "agents": ("coach", "sequential", "simultaneous", "pibb-cma", "teacher"),
        "etas": (0.0,),
        "n_rollouts": 100,
        "advice_rollouts": 5,
        "n_coach_episodes": 5,
    },
}


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the sub-command."""
    p = sub.add_parser(
        "experiment",
        help="run agents x eta x seeded runs headless and write curves, summary and plots",
        description="Run the paper's simulated-teacher experiments headless. Writes "
        "DIR/curves.csv (agent, eta, run, rollout, cost, policy_cost, n_feedback), "
        "DIR/summary.json (config, final costs, rollouts-to-threshold, speed-ups vs pure PS, "
        "wall time) and DIR/*.png. Interrupted runs resume from finished blocks when re-run "
        "with the same arguments and --out.",
        epilog="examples:\n  coachlab experiment --preset fig4 --out results/fig4\n"
        "  coachlab experiment cartpole --agents coach,pibb-cma --eta 0,0.2 --runs 10 "
        "--rollouts 100 --out results/quick\n  coachlab experiment --preset all --out results",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("task", nargs="?", help="cartpole, pendulum, wedge or arm (omit with --preset)")
    p.add_argument("--preset", help=f"a paper figure: {', '.join(PRESETS)} or all")
    p.add_argument(
        "--agents",
        help="comma-separated: cem, pibb, pibb-cma, coach, sequential, "
        "simultaneous, teacher (the teacher's own cost as a reference line)",
    )
    p.add_argument("--eta", help="comma-separated mistake probabilities in [0, 1] (default 0)")
    p.add_argument("--runs", type=int, help="independent runs per agent and eta (default 50)")
    p.add_argument("--rollouts", type=int, help="rollouts per run (default: preset's, else 500)")
    p.add_argument("--seed", type=int, default=0, help="master seed (default 0)")
    p.add_argument(
        "--task-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="option of a gym:ENV_ID task (feature_low=..., centres=7, env.g=9.81; docs/tasks.md)",
    )
    p.add_argument("--sigma0", type=float, help="PS exploration std [action units] (task default)")
    p.add_argument("--coach-episodes", type=int, help="Sequential: COACH rollouts before PS (50)")
    p.add_argument(
        "--epsilon0",
        type=float,
        default=0.6,
        help="teacher's initial advice probability per step (0.6)",
    )
    p.add_argument(
        "--epsilon-decay",
        type=float,
        default=0.95,
        help="factor on the advice probability after each rollout (paper: 0.95)",
    )
    p.add_argument(
        "--delay",
        type=int,
        default=0,
        help="simulated reaction delay [steps]; the credit window follows it (0)",
    )
    p.add_argument(
        "--teacher",
        choices=("auto", "rbf", "expert"),
        default="auto",
        help="teacher policy: shipped PS-trained RBF file or the task's expert",
    )
    p.add_argument(
        "--block-runs",
        type=int,
        default=25,
        help="runs batched per work unit (default 25); part of the experiment's "
        "identity: changing it changes the random streams",
    )
    p.add_argument("--out", required=True, type=Path, help="output folder (created)")
    p.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="worker processes (default: all cores); results do not depend on it",
    )
    p.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="where blocks run: local process pool (default) or a Ray cluster "
        "(pip install 'coachlab[ray]'); results do not depend on it",
    )
    p.add_argument(
        "--address",
        help="Ray cluster address (auto, host:6379, ray://host:10001); "
        "omit to start a local Ray instance (--executor ray only)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def _parse_list(text: str | None, kind: type, what: str) -> tuple[Any, ...] | None:
    if text is None:
        return None
    try:
        return tuple(kind(x.strip()) for x in text.split(",") if x.strip())
    except ValueError as exc:
        raise UsageError(f"--{what}: expected a comma-separated list, got {text!r}") from exc


def _specs(args: argparse.Namespace) -> list[tuple[str, Any]]:
    from coachlab.teaching.experiment import ExperimentSpec

    if args.preset and args.task:
        raise UsageError("give either TASK or --preset, not both")
    if args.preset:
        names = list(PRESETS) if args.preset == "all" else [args.preset]
        if any(n not in PRESETS for n in names):
            raise UsageError(f"unknown preset {args.preset!r}; known: {', '.join(PRESETS)}, all")
        bases = [(n, dict(PRESETS[n])) for n in names]
    elif args.task:
        from coachlab.sims.registry import with_options

        try:
            task = with_options(args.task, args.task_option)
        except ValueError as exc:
            raise UsageError(f"--task-option: {exc}") from exc
        bases = [("", {"task": task, "agents": ("pibb-cma", "coach")})]
    else:
        raise UsageError("give a TASK (cartpole, pendulum, wedge, arm) or --preset")
    out = []
    for name, base in bases:
        agents = _parse_list(args.agents, str, "agents")
        etas = _parse_list(args.eta, float, "eta")
        if agents:
            base["agents"] = agents
        if etas:
            base["etas"] = etas
        for field, value in (
            ("n_runs", args.runs),
            ("n_rollouts", args.rollouts),
            ("sigma0", args.sigma0),
            ("n_coach_episodes", args.coach_episodes),
        ):
            if value is not None:
                base[field] = value
        base.update(
            epsilon0=args.epsilon0,
            epsilon_decay=args.epsilon_decay,
            seed=args.seed,
            delay_steps=args.delay,
            teacher=args.teacher,
            runs_per_block=args.block_runs,
        )
        try:
            out.append((name, ExperimentSpec(**base)))
        except ValueError as exc:
            raise UsageError(str(exc)) from exc
    return out


def _executor(args: argparse.Namespace) -> Any:
    """The block executor chosen by --executor / --address (None = the local pool)."""
    if args.executor == "local":
        if args.address:
            raise UsageError("--address needs --executor ray")
        return None
    from coachlab.teaching.ray_executor import RayExecutor, ray_available

    if not ray_available():
        raise UsageError("--executor ray needs Ray: pip install 'coachlab[ray]'")
    return RayExecutor(address=args.address, num_cpus=None if args.address else args.jobs)


def run(args: argparse.Namespace) -> int:
    """Run the experiment(s) and write the outputs."""
    if args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    executor = _executor(args)
    specs = _specs(args)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        probe = args.out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"cannot write to --out {args.out}: {exc.strerror or exc}") from exc
    from coachlab.teaching.experiment import run_experiment
    from coachlab.teaching.plots import write_plots
    from coachlab.teaching.report import (
        markdown_summary,
        speedup_table,
        write_curves,
        write_summary,
    )

    timings = {}
    for name, spec in specs:
        out = args.out / name if name and len(specs) > 1 else args.out
        out.mkdir(parents=True, exist_ok=True)
        try:
            results = run_experiment(
                spec, out, jobs=args.jobs, progress=not args.no_progress, executor=executor
            )
        except ValueError as exc:
            raise UsageError(str(exc)) from exc
        write_curves(results, out / "curves.csv")
        summary = write_summary(results, out / "summary.json")
        (out / "summary.md").write_text(markdown_summary(summary) + "\n")
        write_plots([("", results.curves, summary)], out)
        timings[name or spec.task] = results.wall_time
        print(f"\n{name or spec.task}: {results.wall_time:.1f} s -> {out}", file=sys.stderr)
        print(speedup_table(summary))
    if len(specs) > 1:
        (args.out / "timings.json").write_text(json.dumps(timings, indent=1))
    return 0


__all__ = ["PRESETS", "add_parser", "run", "replace"]
