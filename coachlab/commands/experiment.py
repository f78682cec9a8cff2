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
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from coachlab.cli import UsageError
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

    def __init__(self, desc: str, enabled: bool) -> None:
        self.desc, self.enabled = desc, enabled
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
        )

    def __call__(self, n: int) -> None:
        self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run(args: argparse.Namespace) -> int:
    """Run the experiment(s) and write the outputs."""
    from coachlab.teaching.experiments.report import outputs, speedup_table, write_outputs
    from coachlab.teaching.experiments.runner import FolderCheckpoints, run_experiment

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
    timings = {}
    with contextlib.ExitStack() as stack:
        executor = _executor(placement, args.jobs, stack)
        for name, spec in specs:
            out = args.out / name if name and len(specs) > 1 else args.out
            out.mkdir(parents=True, exist_ok=True)
            bar = _Bar(spec.task, not args.no_progress)
            try:
                results = run_experiment(
                    spec, executor, checkpoints=FolderCheckpoints(out), progress=bar
                )
            except ValueError as exc:  # e.g. --teacher rbf for a task without a teacher file
                raise UsageError(str(exc)) from exc
            finally:
                bar.close()
            made = outputs(results)
            write_outputs(made, out)
            timings[name or spec.task] = results.wall_time
            print(f"\n{name or spec.task}: {results.wall_time:.1f} s -> {out}", file=sys.stderr)
            print(speedup_table(made.summary))
    if len(specs) > 1:
        (args.out / "timings.json").write_text(json.dumps(timings, indent=1))
    return 0
