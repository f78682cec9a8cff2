"""Suite-wide fixtures: ``figures`` records a test's measured numbers for the docs.

Tests marked ``reliability`` call ``figures(name=value, ...)`` with what they measured (rows
sent, stored, lost, inputs tried ...). When ``COACHLAB_FIGURES`` names a file, the run writes
every recorded figure there with the test's docstring and outcome; ``python -m
coachlab.bench.reliability`` runs those tests that way and renders ``docs/reliability.md`` from
the file, so no number in that document is typed by hand.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

_RECORDED: dict[str, dict[str, Any]] = {}


@pytest.fixture
def figures(request: pytest.FixtureRequest):
    """Record measured numbers of this test: ``figures(n_sent=..., n_lost=0)``."""
    entry = _RECORDED.setdefault(
        request.node.nodeid,
        {"doc": (request.node.function.__doc__ or "").strip(), "figures": {}, "outcome": None},
    )

    def record(**values: Any) -> None:
        entry["figures"].update(values)

    return record


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    entry = _RECORDED.get(report.nodeid)
    if entry is not None and (report.when == "call" or report.outcome != "passed"):
        entry["outcome"] = report.outcome


def pytest_sessionfinish(session: pytest.Session) -> None:
    out = os.environ.get("COACHLAB_FIGURES")
    if out and _RECORDED:
        Path(out).write_text(json.dumps(_RECORDED, indent=1, sort_keys=True) + "\n")
