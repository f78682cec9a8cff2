"""The teaching benchmark: its speed scaling, success rule and summary, and a quick live run
(no timing assertions: the machine may be loaded)."""

from __future__ import annotations

import json

import pytest

from coachlab.bench.teaching import (
    HUMAN,
    main,
    merge,
    scaled,
    scaled_window,
    success,
    summarise,
)  # fmt: skip
from coachlab.teaching.events import Control
from coachlab.teaching.session import SessionConfig, TeachingSession


def test_teacher_timing_is_divided_by_the_speed():
    fast = scaled(HUMAN, 4.0)
    # 300 +- 50 ms and a 40 ms hold at 10 presses/s of simulated time = 75 +- 12.5 ms, 10 ms,
    # 40 presses/s of wall time at speed 4.
    assert (fast.delay_ms, fast.jitter_ms, fast.hold_ms, fast.max_rate) == pytest.approx(
        (75.0, 12.5, 10.0, 40.0)
    )
    assert fast.eta == HUMAN.eta and fast.epsilon0 == HUMAN.epsilon0


@pytest.mark.parametrize("speed", [1.0, 2.0, 4.0])
def test_the_scaled_teachers_window_spans_the_steps_of_the_stored_sessions(speed):
    # 0.2-0.6 s / S of wall time; the session multiplies it by S again: 0.2-0.6 s simulated,
    # steps 10 ... 30 back at dt = 0.02 s, the window the stored sessions had at any speed.
    window = scaled_window(speed)
    assert (window["credit_low"], window["credit_high"]) == pytest.approx(
        (0.2 / speed, 0.6 / speed)
    )
    session = TeachingSession(SessionConfig(seed=0, **window))
    session.handle(Control("speed", speed))
    weights = session._coach.config.credit.weights
    assert [k for k, w in enumerate(weights) if w > 0] == list(range(10, 31))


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


def test_merge_keeps_the_other_cases_and_replaces_a_re_measured_one():
    def session(agent, seed, minute):
        return {"task": "cartpole", "agent": agent, "eta": 0.0, "seed": seed, "m": minute}

    before = {"command": "a", "sessions": [session("coach", 0, 1.0), session("coach", 1, 2.0)]}
    commands, sessions = merge(before, [session("coach", 1, 3.0)], "b")
    assert commands == ["a", "b"]
    assert [(s["seed"], s["m"]) for s in sessions] == [(0, 1.0), (1, 3.0)]
    assert merge(None, [session("coach", 0, 1.0)], "c") == (["c"], [session("coach", 0, 1.0)])


def test_profile_drives_the_session_on_a_virtual_clock():
    from coachlab.bench.teaching_profile import run_virtual
    from coachlab.teaching.session import SessionConfig

    config = SessionConfig(task="cartpole", seed=0, max_steps=100)
    a = run_virtual(config, HUMAN, 0.2, seed=0)
    # 0.2 simulated minutes = 600 steps; every episode but the running one is logged.
    assert sum(e["steps"] for e in a["episodes"]) <= 600 and len(a["episodes"]) >= 5
    assert a["n_presses"] > 0 and a["median_action_change"] > 0
    # At most 10 presses per simulated second.
    assert a["presses_per_s"] <= HUMAN.max_rate
    assert run_virtual(config, HUMAN, 0.2, seed=0) == a  # a virtual clock: deterministic


def test_frozen_pupil_is_the_taught_episode_when_nothing_is_pressed():
    from dataclasses import replace

    from coachlab.bench.teaching_profile import run_virtual
    from coachlab.teaching.session import SessionConfig

    # A teacher that never advises: every episode runs its starting weights untouched, so the
    # frozen pupil from the episode's start is the taught episode, to the bit.
    config = SessionConfig(task="pendulum", seed=3, max_steps=100)
    quiet = run_virtual(config, replace(HUMAN, epsilon0=0.0), 0.2, seed=3)
    # 600 steps of 100-step episodes: the sixth ends at the last step.
    assert quiet["n_presses"] == 0 and len(quiet["episodes"]) == 6
    assert quiet["frozen_costs"] == [e["cost"] for e in quiet["episodes"]]
    # The teacher's own swing-up from those starts: well below zero (the untaught pupil's
    # zero voltage never leaves the bottom, where -(theta / pi)^4 is about -1e-6 per step).
    assert all(c < -10.0 for c in quiet["teacher_costs"])
    assert all(-1e-3 < c <= 0.0 for c in quiet["frozen_costs"])
    # Taught, the presses move the weights: the later episodes start from other weights.
    taught = run_virtual(config, HUMAN, 0.2, seed=3)
    assert taught["n_presses"] > 0 and taught["frozen_costs"][1:] != quiet["frozen_costs"][1:]
    assert taught["frozen_costs"][0] == quiet["frozen_costs"][0]  # both start from zero


def test_profile_merge_keeps_the_other_tasks_rows_and_their_command(tmp_path, monkeypatch):
    import json

    from coachlab.bench import teaching_profile

    def fake(task, seeds, minutes, only=None):
        return [{"task": task, "variant": "new", "minutes": minutes, "runs": []}]

    monkeypatch.setattr(teaching_profile, "profile", fake)
    out = tmp_path / "teaching.json"
    old_rows = [{"task": t, "variant": "old", "minutes": 1.0, "runs": []} for t in ("a", "b")]
    out.write_text(json.dumps({"live": {}, "profile": {"command": "first", "rows": old_rows}}))
    teaching_profile.main(["--tasks", "b", "--seeds", "1", "--merge", "--out", str(out)])
    stored = json.loads(out.read_text())
    assert stored["live"] == {}
    prof = stored["profile"]
    assert [(r["task"], r["variant"]) for r in prof["rows"]] == [("a", "old"), ("b", "new")]
    again = "python -m coachlab.bench.teaching_profile --seeds 1 --tasks b --merge"
    assert prof["commands"] == ["first", again]
    # The same command again replaces its rows and is recorded once.
    teaching_profile.main(["--tasks", "b", "--seeds", "1", "--merge", "--out", str(out)])
    prof = json.loads(out.read_text())["profile"]
    assert [(r["task"], r["variant"]) for r in prof["rows"]] == [("a", "old"), ("b", "new")]
    assert prof["commands"] == ["first", again]
    assert prof["command"] == f"first and {again}"
    # Without --merge the profile is replaced whole.
    teaching_profile.main(["--tasks", "b", "--seeds", "1", "--out", str(out)])
    assert [r["task"] for r in json.loads(out.read_text())["profile"]["rows"]] == ["b"]


def test_profile_only_replaces_its_variants_rows_in_place_and_appends_new_ones(
    tmp_path, monkeypatch
):
    import json

    from coachlab.bench import teaching_profile

    def fake(task, seeds, minutes, only=None):
        names = [n for n in ("x1", "x2", "y") if n.startswith(only)]
        return [{"task": task, "variant": n, "minutes": minutes, "runs": [1]} for n in names]

    monkeypatch.setattr(teaching_profile, "profile", fake)
    out = tmp_path / "teaching.json"
    old_rows = [{"task": "b", "variant": v, "minutes": 1.0, "runs": []} for v in ("x1", "z")]
    out.write_text(json.dumps({"profile": {"command": "first", "rows": old_rows}}))
    teaching_profile.main(["--tasks", "b", "--only", "x", "--merge", "--out", str(out)])
    prof = json.loads(out.read_text())["profile"]
    # x1 replaced where it stood, z kept, x2 appended; y not profiled.
    assert [(r["variant"], r["runs"]) for r in prof["rows"]] == [
        ("x1", [1]), ("z", []), ("x2", [1])
    ]  # fmt: skip
    assert prof["commands"] == [
        "first", 'python -m coachlab.bench.teaching_profile --seeds 3 --tasks b --only "x" --merge'
    ]  # fmt: skip
    with pytest.raises(SystemExit):
        teaching_profile.main(["--tasks", "b", "--only", "x", "--out", str(out)])


def test_summary_per_credit_with_the_range_of_the_seeds_that_reached():
    rows = [
        {"task": "pendulum", "agent": "coach", "eta": 0.0, "credit": c, "minutes_to_full": m}
        for c, m in [("calibrated", 1.5), ("calibrated", 0.9), ("calibrated", None),
                     ("default", None)]
    ]  # fmt: skip
    cal, default = summarise(rows)
    # Sorted 0.9, 1.5, inf: median 1.5, range over the two that reached.
    assert (cal["credit"], cal["reached"], cal["median_minutes"]) == ("calibrated", 2, 1.5)
    assert cal["range_minutes"] == [0.9, 1.5]
    assert default["credit"] == "default" and default["range_minutes"] is None
    # Stored sessions from before the credit field count as the default window.
    (old,) = summarise([{"task": "cartpole", "agent": "coach", "eta": 0.0, "minutes_to_full": 1}])
    assert old["credit"] == "default"


def test_practice_calibration_draws_the_teachers_own_delays():
    from coachlab.bench.teaching import calibration_delays
    from coachlab.storage.calibrations import DEFAULT_TRIALS

    delays = calibration_delays(HUMAN, seed=3)
    # 300 +- 50 ms uniform: every trial in [0.25, 0.35] s, one per trial of the practice.
    assert len(delays) == DEFAULT_TRIALS == 12
    assert all(0.25 <= d <= 0.35 for d in delays)
    assert calibration_delays(HUMAN, seed=3) == delays != calibration_delays(HUMAN, seed=4)
    fast = calibration_delays(scaled(HUMAN, 4.0), seed=3)
    assert fast == pytest.approx([d / 4 for d in delays])  # the same draws at the scaled law


def test_calibrated_case_teaches_with_the_servers_estimate(tmp_path):
    out = main(
        ["--speed", "1", "--minutes", "0.05", "--seeds", "1", "--tasks", "pendulum",
         "--agents", "coach", "--etas", "0", "--credits", "calibrated",
         "--out", str(tmp_path / "t.json")]
    )  # fmt: skip
    (session,) = out["sessions"]
    cal = session["calibration"]
    # The server's robust estimate of 12 delays in [0.25, 0.35] s, and the session uses it.
    assert cal["n_used"] == 12 and 0.25 <= cal["median_s"] <= 0.35
    assert session["session_delay"] == [cal["median_s"], cal["spread_s"]]
    assert "pendulum@speed 1" in json.loads((tmp_path / "t.json").read_text())["live"]


@pytest.mark.parametrize(("speed", "refused"), [(1, False), (2.5, False), (3, True), (4, True)])
def test_calibrated_credit_is_refused_where_the_scaled_teacher_anticipates(
    speed, refused, tmp_path, capsys, monkeypatch
):
    # The teacher reacts after 300 +- 50 ms (uniform) of simulated time, i.e. 250 / speed ms of
    # wall time at the fastest; the calibration discards reactions under 100 ms (Luce 1986), so
    # up to speed 2.5 it can be calibrated and beyond not.
    class ServerStarted(Exception):
        pass

    def no_server(*args, **kwargs):
        raise ServerStarted

    monkeypatch.setattr("coachlab.bench.teaching.ServerThread", no_server)
    argv = ["--speed", str(speed), "--credits", "calibrated", "--out", str(tmp_path / "t.json")]
    with pytest.raises((SystemExit, ServerStarted)) as exc:
        main(argv)
    if refused:
        assert exc.type is SystemExit and exc.value.code == 2
        assert "anticipations" in capsys.readouterr().err
    else:
        assert exc.type is ServerStarted  # got past the check, to the server
