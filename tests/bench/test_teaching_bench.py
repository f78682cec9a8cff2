"""The teaching benchmark: its speed scaling, success rule and summary, and a quick live run
(no timing assertions: the machine may be loaded)."""

from __future__ import annotations

import json

import pytest

from coachlab.bench.teaching import HUMAN, main, scaled, success, summarise


def test_teacher_timing_is_divided_by_the_speed():
    fast = scaled(HUMAN, 4.0)
    # 300 +- 50 ms and a 40 ms hold at 10 presses/s of simulated time = 75 +- 12.5 ms, 10 ms,
    # 40 presses/s of wall time at speed 4.
    assert (fast.delay_ms, fast.jitter_ms, fast.hold_ms, fast.max_rate) == pytest.approx(
        (75.0, 12.5, 10.0, 40.0)
    )
    assert fast.eta == HUMAN.eta and fast.epsilon0 == HUMAN.epsilon0


def test_full_length_is_the_horizon_on_cartpole_and_teacher_cost_on_pendulum():
    assert success("cartpole", 5000, -5000.0, None)
    assert not success("cartpole", 4999, -4999.0, None)
    assert success("pendulum", 10, -3.0, -2.5)
    assert not success("pendulum", 10, -2.0, -2.5)


def test_summary_takes_the_median_and_counts_unreached_as_infinite():
    rows = [
        {"task": "cartpole", "agent": "coach", "eta": 0.0, "minutes_to_full": m}
        for m in (1.0, None, 2.0, None, None)
    ]
    (row,) = summarise(rows)
    # Sorted 1, 2, inf, inf, inf: the median is inf (not reached by most seeds).
    assert row["reached"] == 2 and row["median_minutes"] is None
    (row,) = summarise(rows[:3])
    assert row["median_minutes"] == 2.0


def test_quick_run_teaches_a_live_session(tmp_path):
    out = main(["--quick", "--out", str(tmp_path / "t.json")])
    stored = json.loads((tmp_path / "t.json").read_text())
    assert stored["live"]["cartpole"]["summary"] == out["summary"]
    (session,) = stored["live"]["cartpole"]["sessions"]
    assert session["n_presses"] > 0 and len(session["episodes"]) >= 2
    minutes = [e["minute"] for e in session["episodes"]]
    assert minutes == sorted(minutes) and minutes[0] > 0
    assert (tmp_path / "t_cartpole.png").stat().st_size > 0
