"""Reliability figures: run the fault, load and attack tests and write ``docs/reliability.md``.

``python -m coachlab.bench.reliability`` runs every test marked ``reliability`` (a real server
process killed with SIGKILL, a load of 30 sessions, reconnect storms, a poison row, fuzzing ...)
with ``COACHLAB_FIGURES`` set, so each test records what it measured; the figures are stored in
``docs/results/reliability.json`` and the document is rendered from them. ``--render`` only
re-renders the document from the stored figures (a test checks the document is current), so
no number in it is typed by hand.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "docs" / "results" / "reliability.json"
DOC = ROOT / "docs" / "reliability.md"

INTRO = """\
# Reliability

What the server was put through, and what it lost: every figure below was recorded by the test
named beside it in its latest run, with `python -m coachlab.bench.reliability` (which runs
`pytest -m reliability` and renders this page from `docs/results/reliability.json`). A test
fails when anything it guards is lost, so a "passed" row means the figures held.

What "stored" means: a key press is acknowledged twice, `feedback_ack` when the server has it
and `stored` once the database committed it (SQLite with `synchronous=FULL`, or PostgreSQL).
The page shows keys that are not yet stored. The tests count a key as lost when it was
reported stored and is not in the database afterwards.
"""


def _value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def render(figures: dict[str, dict[str, Any]]) -> str:
    """The document for a figures file's content (deterministic: sorted by test id)."""
    lines = [INTRO]
    n_passed = sum(e["outcome"] == "passed" for e in figures.values())
    lines.append(f"Latest run: {n_passed} of {len(figures)} tests passed.\n")
    lines.append("| test | what it does | figures | outcome |")
    lines.append("|---|---|---|---|")
    for nodeid in sorted(figures):
        entry = figures[nodeid]
        doc = " ".join(entry["doc"].split()).replace("|", "\\|")
        figs = "<br>".join(f"{k} = {_value(v)}" for k, v in sorted(entry["figures"].items()))
        name = nodeid.split("::", 1)[-1]
        path = nodeid.split("::", 1)[0]
        lines.append(f"| `{name}` ({path}) | {doc} | {figs or '–'} | {entry['outcome']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Run the reliability tests (or only re-render) and write the document."""
    parser = argparse.ArgumentParser(
        prog="python -m coachlab.bench.reliability",
        description="Run the tests marked 'reliability' (real server processes on loopback, "
        "bounded in time) and regenerate docs/reliability.md from the figures they record.",
    )
    parser.add_argument(
        "--render", action="store_true", help="only re-render the document from stored figures"
    )
    args = parser.parse_args(argv)
    if not args.render:
        FIGURES.parent.mkdir(parents=True, exist_ok=True)
        env = os.environ | {"COACHLAB_FIGURES": str(FIGURES)}
        cmd = [sys.executable, "-m", "pytest", "-m", "reliability", "-q", "-p", "no:cacheprovider"]
        rc = subprocess.run(cmd, cwd=ROOT, env=env, check=False).returncode
        if rc not in (0, 1):
            print(f"pytest exited with {rc}; the document was not updated", file=sys.stderr)
            return rc
    DOC.write_text(render(json.loads(FIGURES.read_text())))
    print(f"wrote {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
