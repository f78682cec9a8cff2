"""``coachlab plot``: re-draw learning-curve plots from one or more results folders."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from coachlab.cli import UsageError


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the sub-command."""
    p = sub.add_parser(
        "plot",
        help="re-draw plots from results folders (several folders overlay)",
        description="Re-draw the learning-curve PNGs of `coachlab experiment` results. With "
        "several folders the curves are overlaid (one line style per folder).",
    )
    p.add_argument("dirs", nargs="+", type=Path, help="results folders (with curves.csv)")
    p.add_argument("--out", type=Path, help="where to write the PNGs (default: the first folder)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Load each folder and write the plots."""
    from coachlab.teaching.experiments.plots import write_plots
    from coachlab.teaching.experiments.report import read_curves

    sets = []
    for d in args.dirs:
        curves_path, summary_path = d / "curves.csv", d / "summary.json"
        if not curves_path.exists():
            raise UsageError(f"{d} has no curves.csv (is it a `coachlab experiment` folder?)")
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
        sets.append((d.name, read_curves(curves_path), summary))
    out = args.out or args.dirs[0]
    out.mkdir(parents=True, exist_ok=True)
    for path in write_plots(sets, out):
        print(path)
    return 0
