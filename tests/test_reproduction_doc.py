"""docs/reproduction.md and the README agree with the generator over docs/results/ (issue 10).

Every table of results in those docs sits in a generated block; outside the blocks only the
configuration constants listed below may appear as numbers (a hand-typed result would fail).
"""

from __future__ import annotations

import re

import pytest

from coachlab.teaching.experiments import reproduction as rep

#: Numbers allowed outside generated blocks: configuration, not results (year of the paper, the
#: start distributions, eq. 6's rate and floor, the epsilon schedule, h, M, the bootstrap, figure
#: and equation numbers, the feature count, the thresholds' fractions, the 10-rollout window).
ALLOWED = {
    "2019", "0.05", "0.1", "0.02", "0.5", "0.01", "0.6", "0.95", "0.98", "10", "256", "2000",
    "95", "0", "1", "2", "3", "4", "5", "6", "7", "8", "9", "11", "12", "14", "1x",
}  # fmt: skip
_NUMBER = re.compile(r"(?<![\w.])-?\d+(?:\.\d+)?x?(?![\w.])")


@pytest.mark.parametrize("path", rep.DOCS, ids=lambda p: p.name)
def test_doc_matches_the_generator(path) -> None:
    text = path.read_text()
    assert rep.blocks_in(text), f"{path.name} has no generated block"
    assert rep.render_text(text, rep.load()) == text, "run `coachlab report render`"


def test_every_preset_has_a_committed_summary() -> None:
    data = rep.load()
    for preset in rep.PRESET_ORDER:
        assert preset in data, f"docs/results/{preset}/summary.json missing"
    for name in ("timing", "sigma", "spread", "teachers"):
        assert name in data, f"docs/results: {name} missing"


def test_the_spread_covers_at_least_five_teachers_and_every_advised_agent() -> None:
    spread = rep.load()["spread"]
    assert len(spread["teachers"]) >= 5
    assert set(spread["over_teachers"]) == set(rep.SPREAD_AGENTS)
    seeds = [entry["seed"] for entry in spread["teachers"].values()]
    assert len(set(seeds)) == len(seeds), "teachers must come from different recipe seeds"


def test_every_shipped_teacher_was_rebuilt_bit_identically() -> None:
    from coachlab.teaching.teachers import teacher_files

    record = rep.load()["teachers"]
    assert record["check"], "the stored rebuild must be a --check run"
    assert set(record["teachers"]) == {p.name for p in teacher_files("cartpole")}
    assert {e["result"] for e in record["teachers"].values()} == {"bit-identical"}


@pytest.mark.parametrize("path", rep.DOCS, ids=lambda p: p.name)
def test_no_hand_typed_number_outside_generated_blocks(path) -> None:
    text = re.sub(
        r"<!-- report:([\w-]+) -->.*?<!-- /report:\1 -->", "", path.read_text(), flags=re.S
    )
    # The "Beyond the paper" section is generated too (bench/teaching_doc.py, its own test).
    text = re.sub(
        r"<!-- beyond-the-paper:begin.*?<!-- beyond-the-paper:end -->", "", text, flags=re.S
    )
    if path.name == "README.md":  # only the reproduction section is generated
        start = text.index("## Reproduce the paper headless")
        text = text[start : text.index("\n## ", start + 5)]
        text = re.sub(r"(?m)^    .*$", "", text)  # command examples
    text = re.sub(r"`[^`]*`", "", text)  # code spans: names and commands
    text = re.sub(r"\]\([^)]*\)", "]", text)  # link targets
    found = {m.group(0).lstrip("-").replace("+-", "") for m in _NUMBER.finditer(text)}
    assert found <= ALLOWED, sorted(found - ALLOWED)


def test_a_changed_summary_makes_the_doc_stale(tmp_path) -> None:
    data = rep.load()
    text = rep.DOCS[0].read_text()
    fig5 = data["fig5"]
    agent = next(iter(fig5["results"]["0"]["agents"].values()))
    agent["final_cost_mean"] += 1.0
    assert rep.render_text(text, data) != text
