"""Run every benchmark section and write the report: ``python -m coachlab.bench`` (``make bench``).

Each section runs in its own Python process (``--section NAME``), so one section's threads,
frozen garbage and compiled kernels do not colour the next, and a section that fails is
reported as failed (with why) instead of ending the run. ``--quick`` runs every section in
seconds (for a test of the machinery; its figures are not meant to be quoted).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from coachlab.bench.report import REPORT_JSON, SECTIONS, load, machine_info, save


def command_for(name: str, quick: bool) -> str:
    """The command that reproduces one section on its own."""
    return f"python -m coachlab.bench --only {name}" + (" --quick" if quick else "")


def run_section(name: str, quick: bool) -> dict[str, Any]:
    """Run one section in this process; its dict, with the wall time it took."""
    module = importlib.import_module(f"coachlab.bench.{name}")
    start = time.perf_counter()
    result: dict[str, Any] = module.run(quick)
    result["seconds"] = time.perf_counter() - start
    return result


def run_isolated(name: str, quick: bool, timeout: float) -> dict[str, Any]:
    """Run one section in a child process; an error section when it fails or times out."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / f"{name}.json"
        cmd = [sys.executable, "-m", "coachlab.bench", "--section", name, "--section-out", str(out)]
        if quick:
            cmd.append("--quick")
        try:
            proc = subprocess.run(cmd, timeout=timeout, check=False, capture_output=True, text=True)
        except subprocess.TimeoutExpired:
            return {"title": name, "command": command_for(name, quick),
                    "error": f"timed out after {timeout:.0f} s"}  # fmt: skip
        sys.stderr.write(proc.stderr[-4000:])
        if proc.returncode != 0 or not out.exists():
            tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
            return {"title": name, "command": command_for(name, quick),
                    "error": f"exit code {proc.returncode}: {tail}"}  # fmt: skip
        result: dict[str, Any] = json.loads(out.read_text())
        return result


def main(argv: list[str] | None = None) -> int:
    """Run the sections (all by default) and write report.json and report.md."""
    parser = argparse.ArgumentParser(prog="python -m coachlab.bench", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="seconds per section, not minutes")
    parser.add_argument("--only", default="", help="comma-separated sections (default: all)")
    parser.add_argument("--out", type=Path, default=REPORT_JSON.parent, help="output folder")
    parser.add_argument("--timeout", type=float, default=1200.0, help="per section [s]")
    parser.add_argument("--section", help=argparse.SUPPRESS)  # child process: one section
    parser.add_argument("--section-out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.section:
        result = run_section(args.section, args.quick)
        args.section_out.write_text(json.dumps(result))
        return 0
    names = [n for n in args.only.split(",") if n] or list(SECTIONS)
    unknown = sorted(set(names) - set(SECTIONS))
    if unknown:
        parser.error(f"unknown section(s) {', '.join(unknown)}; known: {', '.join(SECTIONS)}")
    command = "make bench" if not (args.quick or args.only) else _this_command(args)
    report: dict[str, Any] = {
        "command": command,
        "mode": "quick" if args.quick else "full",
        "started_at": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "machine": machine_info(),
        "order": names,
        "sections": {},
    }
    start = time.perf_counter()
    for name in names:
        print(f"== {name}", flush=True)
        run = {
            "command": command_for(name, args.quick),
            "started_at": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
            "load_start": os.getloadavg()[0],
        }
        result = run_isolated(name, args.quick, args.timeout)
        result["run"] = {**run, "load_end": os.getloadavg()[0]}
        report["sections"][name] = result
        print(f"   {result.get('error') or 'done'} ({result.get('seconds', 0):.0f} s)", flush=True)
    report["seconds"] = time.perf_counter() - start
    report["machine"]["load_end"] = os.getloadavg()[0]
    if args.only:
        report = merged(args.out / "report.json", report)
    save(report, args.out / "report.json", args.out / "report.md")
    print(f"wrote {args.out / 'report.json'} and {args.out / 'report.md'}")
    return 0


def merged(stored_path: Path, partial: dict[str, Any]) -> dict[str, Any]:
    """The stored report with ``partial``'s sections replaced (``partial`` if none fits).

    A stored report of another mode (a quick run's sections never enter a full report) or none
    at all leaves ``partial`` as the whole report. Sections keep :data:`SECTIONS`' order.
    """
    if not stored_path.exists():
        return partial
    stored = load(stored_path)
    if stored.get("mode") != partial["mode"]:
        return partial
    sections = {**stored["sections"], **partial["sections"]}
    stored["sections"] = sections
    stored["order"] = [n for n in SECTIONS if n in sections]
    return stored


def _this_command(args: argparse.Namespace) -> str:
    parts = ["python -m coachlab.bench"]
    if args.only:
        parts.append(f"--only {args.only}")
    if args.quick:
        parts.append("--quick")
    return " ".join(parts)


if __name__ == "__main__":
    raise SystemExit(main())
