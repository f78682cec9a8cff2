"""``coachlab experiment``: reproduce the paper's simulated experiments headless.

The experiment's flags are generated from the fields of
:class:`~coachlab.teaching.experiments.spec.ExperimentSpec` and
:class:`~coachlab.teaching.experiments.spec.Placement` (``block_runs`` is ``--block-runs``),
exactly as the ``POST /api/experiments`` body is, so both take the same options with the same
defaults. Only what concerns this process is typed here: ``--preset``, ``--out``, ``--jobs``,
``--no-progress``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from coachlab.cli import UsageError
from coachlab.commands import commit, load_average, niceness
from coachlab.teaching.experiments.presets import PRESETS
from coachlab.teaching.experiments.spec import (
    ExperimentSpec,
    FieldInfo,
    Placement,
    spec_fields,
)


class _Given(argparse.Action):
    """Stores a value and notes that it was given (so a preset's value is only overridden then)."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, values)
        if values is not None:
            given = getattr(namespace, "given_fields", None) or set()
            given.add(self.dest)
            namespace.given_fields = given


def _shown(value: Any) -> str:
    """A default as typed on the command line."""
    if isinstance(value, tuple):
        return ",".join(_shown(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def add_field_arguments(parser: argparse.ArgumentParser, infos: Sequence[FieldInfo]) -> None:
    """Add one argument per field (values are checked by the spec, not by argparse).

    Required fields are positional (and may be omitted for a preset), the rest
    ``--name-with-dashes``; lists are comma-separated.
    """
    for info in infos:
        text = info.option.help
        if info.required:
            parser.add_argument(
                info.name, nargs="?", action=_Given, help=f"{text} (omit with --preset)"
            )
            continue
        if info.default is not None:
            text += f" (default: {_shown(info.default)})"
        metavar = info.name.upper() + ("[,...]" if info.is_list else "")
        if info.option.choices is not None and not info.is_list:
            metavar = "{" + ",".join(info.option.choices) + "}"
        parser.add_argument(
            "--" + info.name.replace("_", "-"),
            dest=info.name,
            action=_Given,
            type=str if info.is_list else info.kind,
            default=info.default,
            metavar=metavar,
            help=text,
        )


def options_table() -> str:
    """The Markdown table of the options in docs/api.md (a test keeps the doc current)."""
    lines = ["| JSON key | flag | default | meaning |", "|---|---|---|---|"]
    for cls in (ExperimentSpec, Placement):
        for info in spec_fields(cls):
            flag = "TASK (positional)" if info.required else "--" + info.name.replace("_", "-")
            default = "none" if info.required else json.dumps(info.default)
            meaning = info.option.help.replace("|", "/")
            lines.append(f"| `{info.name}` | `{flag}` | `{default}` | {meaning} |")
    return "\n".join(lines)


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the sub-command."""
    p = sub.add_parser(
        "experiment",
        help="run agents x eta x seeded runs headless and write curves, summary and plots",
        description="Run the paper's simulated-teacher experiments headless. Writes "
        "DIR/curves.csv (agent, eta, run, rollout, cost, policy_cost, n_feedback), "
        "DIR/summary.json (config, final costs, rollouts-to-threshold, speed-ups vs pure PS, "
        "wall time) and DIR/*.png. Interrupted runs resume from finished blocks when re-run "
        "with the same arguments and --out. The options are those of POST /api/experiments.",
        epilog="examples:\n  coachlab experiment --preset fig4 --out results/fig4\n"
        "  coachlab experiment cartpole --agents coach,pibb-cma --eta 0,0.2 --runs 10 "
        "--rollouts 100 --out results/quick\n  coachlab experiment --preset all --out results",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_field_arguments(p, spec_fields(ExperimentSpec))
    p.add_argument(
        "--preset",
        help=f"a paper figure: {', '.join(PRESETS)} or all; other options change it",
    )
    add_field_arguments(p, spec_fields(Placement))
    p.add_argument("--out", required=True, type=Path, help="output folder (created)")
    p.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="worker processes (default: all cores); results do not depend on it",
    )
    p.add_argument(
        "--task-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="option of a gym:ENV_ID task (feature_low=..., centres=7, env.g=9.81; docs/tasks.md)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def _given(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """The fields of ``cls`` given on the command line, lists parsed."""
    given = getattr(args, "given_fields", None) or set()
    out: dict[str, Any] = {}
    for info in spec_fields(cls):
        if info.name not in given:
            continue
        value = getattr(args, info.name)
        if info.is_list:
            try:
                value = tuple(info.kind(x.strip()) for x in value.split(",") if x.strip())
            except ValueError as exc:
                flag = "--" + info.name.replace("_", "-")
                raise UsageError(f"{flag}: expected a comma-separated list, got {value!r}") from exc
        out[info.name] = value
    return out


def _specs(args: argparse.Namespace) -> list[tuple[str, ExperimentSpec]]:
    from coachlab.teaching.experiments.presets import resolve

    given = _given(args, ExperimentSpec)
    if args.task_option:
        from coachlab.sims.registry import with_options

        if "task" not in given:
            raise UsageError("--task-option needs a TASK (gym:ENV_ID)")
        try:
            given["task"] = with_options(given["task"], args.task_option)
        except ValueError as exc:
            raise UsageError(f"--task-option: {exc}") from exc
    names: list[str | None] = list(PRESETS) if args.preset == "all" else [args.preset]
    try:
        return [(name or "", resolve(name, given)) for name in names]
    except ValueError as exc:
        raise UsageError(str(exc)) from exc


def _executor(placement: Placement, jobs: int, stack: contextlib.ExitStack) -> Any:
    """The executor chosen by --executor / --address / --jobs."""
    from coachlab.teaching.experiments.executors import InProcess, WorkerPool

    if placement.executor == "ray":
        from coachlab.teaching.experiments.ray_executor import RayExecutor, ray_available

        if not ray_available():
            raise UsageError("--executor ray needs Ray: pip install 'coachlab[ray]'")
        return RayExecutor(address=placement.address, num_cpus=None if placement.address else jobs)
    return stack.enter_context(WorkerPool(jobs)) if jobs > 1 else InProcess()


class _Bar:
    """A tqdm progress bar as the runner's progress sink."""

    def __init__(self, desc: str, enabled: bool, position: int = 0) -> None:
        self.desc, self.enabled, self.position = desc, enabled, position
        self.bar: Any = None

    def start(self, total: int, done: int) -> None:
        from tqdm import tqdm

        self.bar = tqdm(
            total=total,
            initial=done,
            unit="rollout",
            desc=self.desc,
            disable=not self.enabled,
            smoothing=0.05,
            position=self.position,
        )

    def __call__(self, n: int) -> None:
        self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run(args: argparse.Namespace) -> int:
    """Run the experiment(s) and write the outputs.

    Several experiments (``--preset all``) on worker processes run at once: every experiment
    hands its blocks to the one pool as it starts, so no worker waits for the last block of one
    figure before the next figure's blocks start, and one figure's plots are drawn while the
    workers run the others' blocks. Blocks carry their own seeds, so the results are those of
    running the experiments one after the other (``--jobs 1`` does).
    """
    if args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    try:
        placement = Placement(**_given(args, Placement))
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    specs = _specs(args)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        probe = args.out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"cannot write to --out {args.out}: {exc.strerror or exc}") from exc
    start, load_start = time.monotonic(), load_average()
    timings: dict[str, float] = {}
    with contextlib.ExitStack() as stack:
        executor = _executor(placement, args.jobs, stack)
        concurrent = len(specs) > 1 and args.jobs > 1 and placement.executor != "ray"
        jobs = [
            (name, spec, args.out / name if name and len(specs) > 1 else args.out, i)
            for i, (name, spec) in enumerate(specs)
        ]

        # Each experiment queues its blocks after the one before it has queued all of its own:
        # the pool runs blocks first come, first served, and the presets are listed largest
        # first (Fig. 4's long policy-search blocks), so small blocks fill the end.
        queued = [threading.Event() for _ in jobs]

        def one(name: str, spec: ExperimentSpec, out: Path, position: int) -> str:
            try:
                if concurrent and position > 0:
                    queued[position - 1].wait()
                text = _run_one(
                    name, spec, executor, out, not args.no_progress, position,
                    queued[position].set,
                )  # fmt: skip
            finally:
                queued[position].set()
            timings[name or spec.task] = time.monotonic() - start
            return text

        if concurrent:
            with ThreadPoolExecutor(len(jobs), thread_name_prefix="experiment") as threads:
                futures = [threads.submit(one, *job) for job in jobs]
                tables = [f.result() for f in futures]
        else:
            tables = [one(*job) for job in jobs]
    for table in tables:
        print(table)
    if len(specs) > 1:
        self_use = resource.getrusage(resource.RUSAGE_SELF)
        children = resource.getrusage(resource.RUSAGE_CHILDREN)  # the workers, once joined
        record = {
            "wall_s": round(time.monotonic() - start, 2),
            "cpu_s": round(
                self_use.ru_utime + self_use.ru_stime + children.ru_utime + children.ru_stime, 2
            ),
            "jobs": args.jobs,
            "concurrent": concurrent,
            "load_start": load_start,
            "load_end": load_average(),
            "commit": commit(),
            "nice": niceness(),
            "runs": sorted({spec.runs for _, spec in specs}),
            "preset_finished_s": {k: round(v, 2) for k, v in timings.items()},
        }
        (args.out / "timings.json").write_text(json.dumps(record, indent=1) + "\n")
    return 0


#: Held while an experiment's outputs (plots) are made: experiments may finish at once.
_OUTPUTS = threading.Lock()


def _run_one(
    name: str,
    spec: ExperimentSpec,
    executor: Any,
    out: Path,
    progress: bool,
    position: int,
    submitted: Callable[[], None] | None = None,
) -> str:
    """Run one experiment, write its outputs into ``out``; returns its speed-up table."""
    from coachlab.teaching.experiments.report import outputs, speedup_table, write_outputs
    from coachlab.teaching.experiments.runner import FolderCheckpoints, run_experiment

    out.mkdir(parents=True, exist_ok=True)
    bar = _Bar(name or spec.task, progress, position)
    try:
        results = run_experiment(
            spec, executor, checkpoints=FolderCheckpoints(out), progress=bar, submitted=submitted
        )
    except ValueError as exc:  # e.g. --teacher rbf for a task without a teacher file
        raise UsageError(str(exc)) from exc
    finally:
        bar.close()
    with _OUTPUTS:  # matplotlib is not thread-safe
        made = outputs(results)
        write_outputs(made, out)
    print(f"\n{name or spec.task}: {results.wall_time:.1f} s -> {out}", file=sys.stderr)
    return speedup_table(made.summary)
