"""Documents generated from stored results are current (no number in them typed by hand)."""

from __future__ import annotations

import json

from coachlab.bench import reliability


def test_reliability_doc_is_rendered_from_the_stored_figures():
    figures = json.loads(reliability.FIGURES.read_text())
    assert reliability.DOC.read_text() == reliability.render(figures), (
        "docs/reliability.md is stale: run python -m coachlab.bench.reliability --render"
    )
    assert figures and all(e["outcome"] == "passed" for e in figures.values())


def test_render_shows_each_figure_and_outcome():
    text = reliability.render(
        {"tests/x.py::test_a": {"doc": "Does a.", "figures": {"lost": 0}, "outcome": "passed"}}
    )
    assert "| `test_a` (tests/x.py) | Does a. | lost = 0 | passed |" in text
    assert "1 of 1 tests passed" in text
