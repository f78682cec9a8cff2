"""The benchmark report machinery: sections, rendering, the docs block, a quick run end to end."""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
import pytest

from coachlab.bench import report
from coachlab.bench.__main__ import main as bench_main
from coachlab.bench.__main__ import run_isolated
from coachlab.bench.learning import bootstrap_ci, per_run_reach

COLUMNS = [("name", "name"), ("value", "steps/s"), ("ratio", "ratio")]


def make_report(sections: dict) -> dict:
    return {
        "command": "make bench",
        "mode": "full",
        "started_at": "2026-01-01 00:00",
        "seconds": 12.0,
        "machine": {
            "cpus": 2,
            "load_start": 0.5,
            "load_end": 0.25,
            "python": "3.11.7",
            "platform": "Linux",
        },  # fmt: skip
        "order": list(sections),
        "sections": sections,
    }


def test_the_stored_report_is_quoted_by_the_docs_block():
    stored = report.load()
    doc = report.DOC.read_text()
    assert doc == report.render_docs(stored, doc), (
        "docs/performance.md is stale: run python -m coachlab.bench.report --render-docs"
    )
    assert report.REPORT_MD.read_text() == "# Benchmark report\n\n" + report.render(stored)
    readme = report.README.read_text()
    assert readme == report.render_readme(stored, readme), (
        "the README's speed sentence is stale: run python -m coachlab.bench.report --render-docs"
    )
    assert stored["mode"] == "full" and stored["command"] == "make bench"
    assert set(stored["order"]) == set(report.SECTIONS)


def test_every_stored_row_has_a_ratio_and_every_section_its_command():
    stored = report.load()
    for name, sec in stored["sections"].items():
        assert "error" not in sec, f"section {name} failed in the stored run: {sec['error']}"
        assert sec["command"].startswith("python -m coachlab.bench --only " + name)
        assert sec["rows"] and all("ratio" in row for row in sec["rows"])
        for sub in sec.get("tables", []):
            assert sub["rows"] and all("ratio" in row for row in sub["rows"]), sub["title"]


def test_a_section_needs_a_ratio_column_and_rows_with_every_column():
    with pytest.raises(ValueError, match="ratio"):
        report.section("t", "cmd", "ref", [("name", "name")], [{"name": "a"}])
    with pytest.raises(ValueError, match="lacks"):
        report.section("t", "cmd", "ref", COLUMNS, [{"name": "a", "value": 1.0}])


def test_further_tables_are_checked_and_rendered_after_the_first():
    with pytest.raises(ValueError, match="lacks"):
        report.section("t", "cmd", "ref", COLUMNS, [], tables=[
            {"title": "sub", "reference": "r", "columns": COLUMNS, "rows": [{"name": "a"}],
             "notes": []}])  # fmt: skip
    sub = {
        "title": "Physics",
        "reference": "env.step",
        "columns": COLUMNS,
        "rows": [{"name": "x", "value": 2.0, "ratio": 0.5}],
        "notes": ["sub note"],
    }
    sec = report.section(
        "Speed",
        "c",
        "loop",
        COLUMNS,
        [{"name": "a", "value": 1.0, "ratio": 1.0}],
        ["main note"],
        [sub],
    )
    text = report.render_section("speed", sec)
    main_at, sub_at = text.index("| a | 1.00 | 1.00 |"), text.index("**Physics**")
    assert main_at < text.index("- main note") < sub_at
    assert "**Physics**\n\nReference: env.step\n\n| name | steps/s | ratio |" in text
    assert text.index("| x | 2.00 | 0.5 |") > sub_at and "- sub note" in text


def _sec(title: str) -> dict:
    return report.section(title, f"python -m coachlab.bench --only {title}", "r", COLUMNS,
                          [{"name": title, "value": 1.0, "ratio": 1.0}])  # fmt: skip


def test_merge_replaces_the_rerun_sections_and_keeps_the_others():
    base = make_report({"simulation": _sec("old sim"), "storage": _sec("old storage")})
    update = make_report({"simulation": _sec("new sim")})
    update.update(
        command="python -m coachlab.bench --only simulation", started_at="2026-01-02 03:04"
    )
    merged = report.merge(base, update)
    assert merged["sections"]["simulation"]["title"] == "new sim"
    assert merged["sections"]["storage"]["title"] == "old storage"
    assert merged["order"] == ["simulation", "storage"]  # report order, not run order
    assert merged["command"] == "make bench" and merged["started_at"] == "2026-01-01 00:00"
    assert merged["reruns"] == [{"command": "python -m coachlab.bench --only simulation",
                                 "started_at": "2026-01-02 03:04", "seconds": 12.0,
                                 "sections": ["simulation"], "load_start": 0.5,
                                 "load_end": 0.25}]  # fmt: skip
    text = report.render(merged)
    assert (
        "simulation by `python -m coachlab.bench --only simulation` (2026-01-02 03:04 UTC" in text
    )
    # A later re-run of the same section replaces the first one in the list.
    again = report.merge(merged, {**update, "started_at": "2026-01-03 00:00"})
    assert [r["started_at"] for r in again["reruns"]] == ["2026-01-03 00:00"]
    with pytest.raises(ValueError, match="quick"):
        report.merge(base, {**update, "mode": "quick"})


def test_take_sections_copies_a_section_with_its_own_time_from_another_report():
    base = make_report({"simulation": _sec("old sim"), "realtime": _sec("old rt")})
    rt = {
        **_sec("new rt"),
        "seconds": 7.0,
        "measured": {"started_at": "2026-02-02 02:02", "load_start": 1.5, "load_end": 2.5},
    }
    other = make_report({"simulation": _sec("other sim"), "realtime": rt})
    out = report.take_sections(base, other, ["realtime"])
    assert out["sections"]["realtime"]["title"] == "new rt"
    assert out["sections"]["simulation"]["title"] == "old sim"  # not asked for
    assert out["reruns"] == [
        {"command": "python -m coachlab.bench --only new rt", "started_at": "2026-02-02 02:02",
         "seconds": 7.0, "sections": ["realtime"], "load_start": 1.5, "load_end": 2.5}
    ]  # fmt: skip
    with pytest.raises(KeyError):
        report.take_sections(base, other, ["storage"])


def test_only_merges_into_the_stored_report_and_refuses_a_quick_run_into_a_full_one(
    tmp_path, monkeypatch
):
    import coachlab.bench.__main__ as bench_cli

    monkeypatch.setattr(bench_cli, "run_isolated", lambda name, quick, timeout: _sec(name))
    assert bench_cli.main(["--out", str(tmp_path)]) == 0  # a full run of every section
    first = json.loads((tmp_path / "report.json").read_text())
    assert first["command"] == "make bench" and "reruns" not in first
    assert bench_cli.main(["--only", "storage", "--out", str(tmp_path)]) == 0
    merged = json.loads((tmp_path / "report.json").read_text())
    assert merged["order"] == list(report.SECTIONS)
    assert merged["sections"]["simulation"] == first["sections"]["simulation"]
    assert [r["sections"] for r in merged["reruns"]] == [["storage"]]
    with pytest.raises(SystemExit):
        bench_cli.main(["--only", "storage", "--quick", "--out", str(tmp_path)])


def test_readme_summary_quotes_the_compiled_one_core_rows_of_the_largest_batch():
    rows = [
        {"task": "cartpole", "kernel": "compiled", "runs": 50, "cores": 1, "ratio": 150.0,
         "vs_numpy": 12.0},
        {"task": "cartpole", "kernel": "compiled", "runs": 1, "cores": 1, "ratio": 140.0,
         "vs_numpy": 200.0},
        {"task": "cartpole", "kernel": "compiled", "runs": 50, "cores": 2, "ratio": 99.0,
         "vs_numpy": 9.0},
        {"task": "cartpole", "kernel": "numpy", "runs": 50, "cores": 1, "ratio": 1.5,
         "vs_numpy": 1.0},
    ]  # fmt: skip
    sim = {"command": "python -m coachlab.bench --only simulation", "rows": rows,
           "measured": {"started_at": "2026-01-02 03:04"}}  # fmt: skip
    text = report.readme_summary(make_report({"simulation": sim}))
    assert "cartpole 150x / 12.0x" in text and "50 runs per batch" in text
    assert "140" not in text and "99" not in text and "2026-01-02 03:04 UTC" in text
    readme = f"# R\n\n{report.README_BEGIN}\nold\n{report.README_END}\n\nafter\n"
    out = report.render_readme(make_report({"simulation": sim}), readme)
    assert out == f"# R\n\n{report.README_BEGIN}\n{text}{report.README_END}\n\nafter\n"


def test_ratio_is_value_over_reference_and_nan_without_a_reference():
    assert report.ratio(6.0, 3.0) == 2.0
    assert report.ratio(1.0, 4.0) == 0.25
    assert math.isnan(report.ratio(1.0, 0.0))
    assert math.isnan(report.ratio(float("nan"), 1.0))


@pytest.mark.parametrize(
    ("value", "text"),
    [(1234567.8, "1,234,568"), (123.4, "123"), (12.34, "12.3"), (1.234, "1.23"),
     (0.01234, "0.0123"), (float("nan"), "–"), (True, "yes"), (12, "12"), (12345, "12,345"),
     ("a|b", "a\\|b"), (None, "–")],
)  # fmt: skip
def test_cells_are_formatted_to_three_significant_figures(value, text):
    assert report.fmt(value) == text


def test_render_gives_the_command_the_reference_and_one_row_per_figure():
    sec = report.section("Speed", "python -m x", "the loop", COLUMNS,
                         [{"name": "ours", "value": 3000.0, "ratio": 1.5}], ["a note"])  # fmt: skip
    text = report.render(make_report({"speed": sec, "broken": {"title": "B", "error": "boom"}}))
    assert "## Speed\n\nCommand: `python -m x`\n\nReference: the loop\n" in text
    assert "| name | steps/s | ratio |\n|---|---|---|\n| ours | 3,000 | 1.50 |\n" in text
    assert "- a note\n" in text
    assert "## B\n\nNot measured: boom\n" in text
    assert "load average 0.50 at the start and 0.25 at the end" in text


def test_render_docs_replaces_only_the_marked_block():
    rep = make_report({"speed": report.section("Speed", "c", "r", COLUMNS, [])})
    doc = f"# Title\n\nintro\n\n{report.BEGIN}\nold numbers\n{report.END}\n\n## After\n"
    out = report.render_docs(rep, doc)
    assert out.startswith("# Title\n\nintro\n\n" + report.BEGIN + "\n")
    assert out.endswith(report.END + "\n\n## After\n")
    assert "old numbers" not in out and "### Speed" in out
    assert report.render_docs(rep, out) == out  # idempotent
    with pytest.raises(ValueError, match="block"):
        report.render_docs(rep, "# no markers\n")


def test_rollouts_to_threshold_per_run_by_hand():
    costs = np.zeros((3, 20))
    costs[0] = -2000.0  # below -1000 from the first rollout
    costs[2, 5:] = -3000.0  # trailing means: -3000/6 = -500, -6000/7 = -857, -9000/8 = -1125
    assert per_run_reach(costs, -1000.0).tolist() == [1.0, 21.0, 8.0]


def test_bootstrap_ci_of_constant_values_is_that_value_and_brackets_the_mean():
    assert bootstrap_ci(np.full(7, 3.0), np.mean) == (3.0, 3.0)
    values = np.arange(20.0)
    lo, hi = bootstrap_ci(values, np.mean)
    assert lo < values.mean() < hi and lo > values.min() and hi < values.max()


def test_a_quick_run_writes_json_and_markdown(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["x"])
    assert bench_main(["--quick", "--only", "simulation", "--out", str(tmp_path)]) == 0
    stored = json.loads((tmp_path / "report.json").read_text())
    assert stored["mode"] == "quick" and stored["order"] == ["simulation"]
    sec = stored["sections"]["simulation"]
    assert sec["command"] == "python -m coachlab.bench --only simulation --quick"
    assert sec["rows"] and all(r["ratio"] > 0 for r in sec["rows"])
    gym = [r for r in sec["rows"] if r["kernel"] == "Gymnasium, envs one at a time"]
    for row in sec["rows"]:  # every ratio is the row over its same-cores reference row
        ref = next(g["cpu_value"] for g in gym if g["cores"] == row["cores"])
        assert row["ratio"] == pytest.approx(row["cpu_value"] / ref)
    assert {r["cores"] for r in gym} == {1, os.cpu_count()}  # the pool measured too
    assert [t["title"].split(":")[0] for t in sec["tables"]] == [
        "Physics only", "The split", "Periodic features", "The live tick"]  # fmt: skip
    assert all(t["rows"] for t in sec["tables"])
    md = (tmp_path / "report.md").read_text()
    assert md == "# Benchmark report\n\n" + report.render(stored)


def test_a_failing_section_is_reported_with_why():
    result = run_isolated("no_such_section", quick=True, timeout=60)
    assert "error" in result and "exit code 1" in result["error"]
    assert "no_such_section" in result["error"] or "ModuleNotFoundError" in result["error"]


def test_a_section_stamped_by_the_realtime_re_run_renders_its_time_and_load():
    """The realtime section taken from the re-run before the two merge paths were one carries
    its measurement stamp under ``run`` (the others under ``measured``): both render."""
    new_sec = report.section("realtime", "c", "r", COLUMNS, [{"name": "new", "value": 2.0,
                                                              "ratio": 2.0}])  # fmt: skip
    new_sec["run"] = {"command": "c", "started_at": "2026-02-02 02:02", "load_start": 0.125,
                      "load_end": 0.5}  # fmt: skip
    text = report.render(make_report({"realtime": new_sec}))
    assert "Measured 2026-02-02 02:02 UTC" in text
    assert "load average 0.12 at the start and 0.50 at the end" in text


def test_the_default_capacity_is_the_one_derived_from_the_stored_realtime_rows():
    from coachlab.bench.live import capacity, stored_rows
    from coachlab.server.settings import Settings

    n, how = capacity(stored_rows(report.load()))
    assert Settings.model_fields["max_sessions"].default == n, (
        f"max_sessions must be the measured capacity {n} ({how}): python -m coachlab.bench.live "
        "--capacity bench/report.json"
    )
    note = report.load()["sections"]["realtime"]["notes"][-1]
    assert f"{n} live sessions with a 3-D view" in note


def test_capacity_takes_the_cost_per_unit_of_work_of_the_largest_case_that_kept_its_ticks():
    from coachlab.bench.live import capacity

    def case(n: int, late: int, us_tick: float, us_frame: float) -> dict:
        return {"sessions": n, "viser": True, "missed_late": late, "n_ticks": 1000,
                "cpu_us_per_tick": us_tick, "view_cpu_us_per_frame": us_frame,
                "view_rate_hz": 20.0, "load_avg": 1.0}  # fmt: skip

    rows = [case(1, 0, 500.0, 100.0), case(10, 50, 150.0, 500.0), case(50, 51, 1.0, 1.0)]
    # By hand, from the 10-session case (50 of 1000 late is within 5 %; 51 is not):
    # app: 0.75 core / (150 us x 50 ticks/s) = 100; view: 0.75 / (500 us x 20 frames/s) = 75.
    n, how = capacity(rows)
    assert n == 75 and "10 sessions" in how
