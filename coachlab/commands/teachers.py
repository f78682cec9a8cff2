"""``coachlab teachers build [TASK]``: rebuild every shipped RBF teacher from its recipe."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from coachlab.cli import UsageError
from coachlab.commands import commit, load_average, niceness


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the sub-command."""
    p = sub.add_parser(
        "teachers",
        help="rebuild the shipped simulated-teacher policies from their recorded recipes",
        description="Re-make every teacher file (teaching/data/TASK_teacher*.json) from the "
        "recipe recorded in it, bit-identically. --check compares instead of writing (exit 1 "
        "when a rebuilt teacher differs); --seeds makes new teachers from the shipped recipe "
        "with other seeds (the spread teachers).",
        epilog="example:\n  coachlab teachers build cartpole --check",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("action", choices=("build",), help="build")
    p.set_defaults(func=run)
    p.add_argument("task", nargs="?", default=None, help="task (default: every task with files)")
    p.add_argument("--check", action="store_true", help="compare with the files, write nothing")
    p.add_argument("--seeds", default=None, help="make spread teachers with these seeds: 1-4")
    p.add_argument("--dir", type=Path, default=None, help="teacher folder (default: shipped)")
    p.add_argument(
        "--timing",
        type=Path,
        default=None,
        help="write each teacher's result, wall and CPU time of the build, the load average and "
        "the commit to this JSON file (docs/results/teachers.json is what the doc shows)",
    )


def _seeds(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-", 1)
        return list(range(int(lo), int(hi) + 1))
    return [int(v) for v in text.split(",")]


def run(args: argparse.Namespace) -> int:
    """Build (or check) the teachers; 0 when all match or were written, 1 on a mismatch."""
    from coachlab.teaching import teachers as t

    folder = args.dir or t.DATA_DIR
    paths = sorted(folder.glob(f"{args.task or '*'}_teacher*.json"))
    if not paths:
        raise UsageError(f"no teacher files for {args.task or 'any task'} in {folder}")
    jobs: list[tuple[Path, t.Recipe]] = []
    if args.seeds:
        base = t.recipe_of(folder / f"{args.task}_teacher.json")
        for seed in _seeds(args.seeds):
            jobs.append((folder / f"{args.task}_teacher_seed{seed}.json", replace(base, seed=seed)))
    else:
        jobs = [(path, t.recipe_of(path)) for path in paths]
    status = 0
    record: dict[str, Any] = {
        "check": bool(args.check),
        "load_start": load_average(),
        "nice": niceness(),
        "teachers": {},
    }
    for path, recipe in jobs:
        start, cpu = time.perf_counter(), time.process_time()
        data = t.build_teacher(recipe, progress=False)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
        if args.check:
            same = t.same_bits(json.loads(path.read_text()), data)
            result = "bit-identical" if same else "DIFFERS"
            print(f"{path.name}: {result} ({wall:.1f} s)")
            status = status if same else 1
        else:
            t.write_teacher(data, path)
            result = "written"
            print(f"{path.name}: cost {data['cost']:.1f}, written ({wall:.1f} s)")
        record["teachers"][path.name] = {
            "recipe": dataclasses.asdict(recipe),
            "result": result,
            "own_cost": data["cost"],
            "chosen": data["chosen"],
            "wall_s": round(wall, 2),
            "cpu_s": round(cpu, 2),
        }
    if args.timing is not None:
        record["load_end"] = load_average()
        record["commit"] = commit()
        args.timing.write_text(json.dumps(record, indent=1) + "\n")
    return status
