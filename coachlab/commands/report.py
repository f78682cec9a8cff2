"""``coachlab report``: the reproduction's numbers, from docs/results/ into the docs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from coachlab.cli import UsageError


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the sub-command."""
    p = sub.add_parser(
        "report",
        help="generate docs/reproduction.md's and the README's numbers from docs/results/",
        description="render: rewrite every generated block (<!-- report:NAME --> ... <!-- "
        "/report:NAME -->) of docs/reproduction.md and README.md from docs/results/*; with "
        "--check, write nothing and exit 1 when a doc disagrees. collect RESULTS: make "
        "docs/results/<preset>/summary.json (and plots) from a --preset all output folder. "
        "sigma: record the search variance over rollouts (Fig. 4's eq. 6 check). spread: "
        "Fig. 5's advised agents under every shipped cart-pole teacher.",
        epilog="example:\n  coachlab experiment --preset all --out results/all\n"
        "  coachlab report collect results/all --timing results/timing.json\n"
        "  coachlab report sigma\n  coachlab report render",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("action", choices=("render", "collect", "sigma", "spread"))
    p.set_defaults(func=run)
    p.add_argument("results", nargs="?", type=Path, help="collect: the --preset all folder")
    p.add_argument("--check", action="store_true", help="render: compare only (exit 1 if stale)")
    p.add_argument("--timing", type=Path, help="collect: a JSON file with the run's timing")
    p.add_argument(
        "--runs", type=int, default=None, help="sigma: runs (50); spread: per teacher (25)"
    )
    p.add_argument("--rollouts", type=int, default=300, help="sigma, spread: rollouts (300)")
    p.add_argument("--jobs", type=int, default=1, help="spread: worker processes (1)")


def run(args: argparse.Namespace) -> int:
    """Run the action; 1 when --check finds a stale doc."""
    from coachlab.teaching.experiments import reproduction as rep

    if args.action == "collect":
        if args.results is None or not args.results.is_dir():
            raise UsageError("collect needs the folder of a --preset all run")
        timing = json.loads(args.timing.read_text()) if args.timing else None
        rep.collect(args.results, timing=timing)
        print(f"summaries written to {rep.DOCS_RESULTS}")
        return 0
    if args.action == "sigma":
        data = rep.sigma_trace(args.runs or 50, args.rollouts)
        folder = rep.DOCS_RESULTS / "sigma"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "summary.json").write_text(json.dumps(data, indent=1) + "\n")
        rep.plot_sigma(data, folder / "sigma_trace.png")
        print(f"variance trace written to {folder}")
        return 0
    if args.action == "spread":
        data = rep.teacher_spread(runs=args.runs or 25, rollouts=args.rollouts, jobs=args.jobs)
        folder = rep.DOCS_RESULTS / "spread"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "summary.json").write_text(json.dumps(data, indent=1) + "\n")
        print(f"teacher spread written to {folder}")
        return 0
    if args.check:
        bad = rep.stale()
        for path in bad:
            print(f"{path}: generated numbers are stale; run `coachlab report render`")
        return 1 if bad else 0
    for path in rep.render():
        print(f"rewrote {path}")
    return 0
