"""The "Beyond the paper" generator: bands and comparisons by hand, and the docs match the JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from coachlab.bench.teaching_doc import (
    BEGIN,
    END,
    band,
    compare,
    familywise_critical,
    kept,
    max_t,
    null_summary,
    order_quantile,
    render,
    rewrite,
    spread_summary,
    target_lines,
)

ROOT = Path(__file__).resolve().parents[2]


def test_band_is_the_95_percent_normal_band_of_the_mean():
    cost = np.array([[1.0, 10.0], [3.0, 10.0]])
    mean, half = band(cost)
    # Column 0: mean 2, sample std sqrt(2), half width 1.96 sqrt(2) / sqrt(2) = 1.96.
    assert mean.tolist() == [2.0, 10.0]
    assert half.tolist() == pytest.approx([1.96, 0.0])


def test_compare_counts_worse_and_significantly_worse_rollouts():
    ps = np.array([[-10.0, -10.0, -10.0], [-10.0, -10.0, -10.0]])
    robust = np.array([[-20.0, -9.0, 0.0], [-20.0, -11.0, 0.0]])
    out = compare(robust, ps)
    # Rollout 0 better; rollout 1 mean -10 = PS (not worse); rollout 2 mean 0 > -10 with zero
    # spread on both: worse beyond the bands, first at index 2.
    assert {k: out[k] for k in ("n_rollouts", "worse_mean", "worse_significant")} == {
        "n_rollouts": 3,
        "worse_mean": 1,
        "worse_significant": 1,
    }
    assert out["first_worse_significant"] == 2
    half = 1.96 * math.sqrt(2.0) / math.sqrt(2.0)
    assert band(robust)[1][1] == pytest.approx(half)


def test_max_t_is_the_largest_studentised_bootstrap_deviation_over_rollouts():
    # a: 3 runs x 2 rollouts, b: 2 runs. Rollout 0: a = 0, 3, 0 (mean 1, var 3), b = 1, 1
    # (mean 1, var 0): d = 0, se = sqrt(3 / 3 + 0) = 1. Rollout 1: a = 0, 6, 0 (mean 2, var 12),
    # b = 0, 2 (mean 1, var 2): d = 1, se = sqrt(12 / 3 + 2 / 2) = sqrt(5).
    a = np.array([[0.0, 0.0], [3.0, 6.0], [0.0, 0.0]])
    b = np.array([[1.0, 0.0], [1.0, 2.0]])
    idx_a = np.array([[1, 1, 1], [0, 0, 2], [0, 1, 2]])
    idx_b = np.array([[0, 0], [1, 1], [1, 0]])
    got = max_t(a, b, idx_a, idx_b)
    # Resample 1: a* = 3, 6 and b* = 1, 0: d* = 2, 6; |2 - 0| / 1 = 2, |6 - 1| / sqrt(5) = 2.236.
    # Resample 2: a* = 0, 0 and b* = 1, 2: d* = -1, -2; 1 and 3 / sqrt(5) = 1.342.
    # Resample 3: the data themselves (b's runs swapped): d* = d, t = 0 at both rollouts.
    assert got.tolist() == pytest.approx([math.sqrt(5.0), 3 / math.sqrt(5.0), 0.0])


def test_a_rollout_where_neither_agent_varies_counts_as_t_zero():
    a = np.array([[5.0, 0.0], [5.0, 2.0]])
    b = np.array([[4.0, 1.0], [4.0, 1.0]])
    # Rollout 0 constant in both (d = 1, se = 0): every resample has d* = 1. Rollout 1: a = 0, 2
    # (var 2), b constant: se = 1; resample (1, 1) gives d* = 2 - 1 = 1, d = 0: t = 1.
    got = max_t(a, b, np.array([[1, 1]]), np.array([[0, 1]]))
    assert got.tolist() == [1.0]


def test_order_quantile_takes_the_ceil_level_n_th_smallest():
    values = np.array([2.5, 0.0, 1.0, 4.0])
    assert order_quantile(values, 0.75) == 2.5  # ceil(3) = 3rd smallest of 0, 1, 2.5, 4
    assert order_quantile(values, 0.76) == 4.0  # ceil(3.04) = 4th
    assert order_quantile(values, 0.0) == 0.0


def test_familywise_band_of_identical_rollouts_is_the_pointwise_bootstrap_band():
    # When every rollout holds the same column, the max over rollouts is that one column's |t|:
    # the critical value is the pointwise bootstrap-t quantile, computed here by a plain loop
    # over the same resamples (the generator's seed), and independent columns widen it.
    rng = np.random.default_rng(7)
    col_a, col_b = rng.normal(0.0, 1.0, 12), rng.normal(0.5, 2.0, 9)
    a, b = np.repeat(col_a[:, None], 5, axis=1), np.repeat(col_b[:, None], 5, axis=1)
    draw = np.random.default_rng(0)
    idx_a = draw.integers(0, 12, size=(2000, 12))
    idx_b = draw.integers(0, 9, size=(2000, 9))
    d = col_a.mean() - col_b.mean()
    se = math.sqrt(col_a.var(ddof=1) / 12 + col_b.var(ddof=1) / 9)
    ts = sorted(
        abs(col_a[i].mean() - col_b[j].mean() - d) / se for i, j in zip(idx_a, idx_b, strict=True)
    )
    assert familywise_critical(a, b, n_boot=2000, seed=0) == pytest.approx(ts[1899])
    wide = familywise_critical(rng.normal(size=(12, 50)), rng.normal(size=(9, 50)))
    assert wide > ts[1899] + 0.5


def test_compare_flags_family_wise_only_beyond_the_simultaneous_band():
    # Two runs each, rollouts 0-2: a = (0, 2), (0.5, 2.5), (10, 12); b = 0 throughout. d = 1,
    # 1.5, 11 and se = sqrt(2 / 2) = 1 everywhere. Bootstrap resamples of two runs give a* means
    # of the lower run, the mean or the upper run, so every resample's max |t| is 0 or 1, and 1
    # in half of them: c = 1. Rollout 0 (d - c se = 0) is not beyond the band, rollouts 1 (0.5)
    # and 2 (10) are; the per-rollout test (d > 1.96 + 0: b has no spread) flags only rollout 2.
    a = np.array([[0.0, 0.5, 10.0], [2.0, 2.5, 12.0]])
    b = np.zeros((2, 3))
    out = compare(a, b)
    assert out["familywise_critical"] == 1.0
    assert out["worse_familywise"] == 2 and out["first_worse_familywise"] == 1
    assert out["worse_significant"] == 1 and out["first_worse_significant"] == 2


def test_kept_counts_runs_corrected_in_the_block_after_the_taught_ones():
    n_feedback = np.array(
        [
            [30.0, 20.0, 0.0, 0.0, 0.0, 0.0],  # block 2 (rollouts 2-3) silent: policy search
            [30.0, 20.0, 0.0, 1.0, 0.0, 0.0],  # one correction in block 2: taught
            [0.0, 0.0, 5.0, 5.0, 0.0, 0.0],
        ]
    )
    assert kept(n_feedback, 1, 2) == 2
    assert kept(n_feedback, 2, 2) == 0  # block 3 (rollouts 4-5) silent everywhere
    assert kept(n_feedback, 0, 2) == 2


def test_spread_summary_compares_robust_per_teacher_and_eta():
    ps = np.full((2, 3), -10.0)
    good = np.array([[-20.0, -30.0, -40.0], [-20.0, -30.0, -40.0]])
    costs = {
        ("", "pibb-cma", 0.0): ps,
        ("a.json", "simultaneous", 0.0): good,
        ("a.json", "robust", 0.0): np.array([[-20.0, -9.0, -40.0], [-20.0, -9.0, -40.0]]),
    }
    feedback = {("a.json", 0.0): np.array([[1.0, 0.0, 1.0], [0.0, 0.0, 0.0]])}
    out = spread_summary(costs, feedback, {"a.json": -4900.0}, 1, 1)
    e = out["a.json"]["etas"]["0"]
    assert out["a.json"]["own_cost"] == -4900.0
    # Rollout 1: robust -9 vs PS -10 and Simultaneous -30, no spread: worse beyond both.
    assert e["vs_ps"]["worse_significant"] == 1 and e["vs_ps"]["first_worse_significant"] == 1
    assert e["vs_simultaneous"]["worse_significant"] == 1
    assert e["final"] == {"robust": [-40.0, 0.0], "simultaneous": [-40.0, 0.0],
                          "pibb-cma": [-10.0, 0.0]}  # fmt: skip
    assert e["kept"] == 0  # block 1 (rollout 1) has no correction in either run


def test_null_summary_compares_each_agent_with_its_other_seed_once_for_ps():
    zero = np.zeros((2, 2))
    worse = np.array([[1.0, 0.0], [1.0, 0.0]])  # rollout 0 worse by 1 with no spread
    curves = {("pibb-cma", 0.0): zero, ("pibb-cma", 0.4): zero, ("simultaneous", 0.4): zero}
    other = {("pibb-cma", 0.0): worse, ("pibb-cma", 0.4): worse, ("simultaneous", 0.4): zero}
    out = null_summary(curves, other)
    # PS ignores eta: compared once (smallest eta). Simultaneous equal to itself: never worse.
    assert sorted(out) == ["pibb-cma eta=0", "simultaneous eta=0.4"]
    assert out["pibb-cma eta=0"]["worse_mean"] == 1
    assert out["pibb-cma eta=0"]["worse_significant"] == 1
    assert out["simultaneous eta=0.4"]["worse_mean"] == 0


def test_the_caveat_names_only_the_blocks_measured_before_the_random_starts():
    summary = {"rows": [], "robust_vs_ps": {}, "robust_vs_simultaneous": {}}
    head = {"command": "c", "summary": summary, "random_starts": True}
    teacher = {"max_rate": 10, "delay_ms": 300, "jitter_ms": 50}
    live = {"x": {"command": "l", "speed": 1.0, "summary": [], "sessions": [], "minutes": 1.0,
                  "teacher": teacher}}  # fmt: skip
    text = render({"live": live, "headless": {"cartpole": head}})
    assert "The figures of the live teaching benchmark were measured before" in text
    assert "robust-hybrid comparison were" not in text
    old = {"cartpole": dict(head, random_starts=False)}
    both = render({"live": live, "headless": old})
    assert "live teaching benchmark and of the headless robust-hybrid comparison" in both
    fresh = {k: dict(v, random_starts=True) for k, v in live.items()}
    assert "measured before" not in render({"live": fresh, "headless": {"cartpole": head}})


def test_rewrite_replaces_only_the_generated_section():
    doc = f"# R\n\ntext\n\n{BEGIN}\nold\n{END}\n\n## after\n"
    new = rewrite(doc, f"{BEGIN}\nnew\n{END}\n")
    assert new == f"# R\n\ntext\n\n{BEGIN}\nnew\n{END}\n## after\n"
    assert rewrite("# R\n", "S\n") == "# R\n\nS\n"


def test_reproduction_md_section_is_rendered_from_the_stored_results():
    data = json.loads((ROOT / "docs/results/teaching.json").read_text())
    doc = (ROOT / "docs/reproduction.md").read_text()
    assert render(data) in doc


def test_targets_take_the_best_agents_median_against_issue_14():
    summary = [
        {"task": "cartpole", "eta": 0.0, "agent": "coach", "median_minutes": 3.5,
         "reached": 4, "n_seeds": 5},
        {"task": "cartpole", "eta": 0.0, "agent": "simultaneous", "median_minutes": 2.5,
         "reached": 5, "n_seeds": 5},
        {"task": "cartpole", "eta": 0.2, "agent": "coach", "median_minutes": None,
         "reached": 1, "n_seeds": 5},
    ]  # fmt: skip
    zero, wrong = target_lines({"summary": summary})
    # eta 0: simultaneous' 2.5 <= 3 (coach's 3.5 would miss); eta 0.2: not reached, 5 min target.
    assert "<= 3 min: met (2.50 min (simultaneous); 5 of 5" in zero
    assert "<= 5 min: missed (not reached; 1 of 5" in wrong


def test_profile_delay_column_is_the_mean_over_all_presses():
    from coachlab.bench.teaching_doc import _mean_delay

    # 3 presses at 12 steps and 1 at 16 in one run, 2 at 15 in another: (36 + 16 + 30) / 6.
    runs = [{"delay_steps": {"12": 3, "16": 1}}, {"delay_steps": {"15": 2}}]
    assert _mean_delay(runs) == f"{82 / 6:.1f}" == "13.7"
    assert _mean_delay([{}]) == "-"


def test_live_entries_before_the_credit_option_say_their_keys_carried_the_judged_frame():
    teacher = {"max_rate": 10, "delay_ms": 300, "jitter_ms": 50}
    run = {"task": "pendulum", "agent": "coach", "eta": 0.0, "seed": 0, "minutes_to_full": None,
           "episodes": [{"steps": 500, "cost": -3.0, "minute": 0.2}], "n_presses": 5,
           "n_dropped": 1}  # fmt: skip

    def live(session):
        return {"live": {"p": {"command": "c", "speed": 1.0, "minutes": 1.0, "summary": [],
                               "teacher": teacher, "sessions": [session],
                               "random_starts": True}}}  # fmt: skip

    old = render(live(run))
    assert "measured before the credit option" in old and "coach eta=0 default seed 0" in old
    calibration = {"median_s": 0.3, "spread_s": 0.04, "n_used": 12}
    new = render(live({**run, "credit": "calibrated", "calibration": calibration}))
    assert "measured before the credit option" not in new
    assert "coach eta=0 calibrated (0.300 +- 0.040 s) seed 0" in new


def test_best_costs_take_the_median_of_each_sessions_best_episode():
    from coachlab.bench.teaching_doc import best_costs

    def run(seed, costs, credit="calibrated"):
        return {"task": "pendulum", "agent": "coach", "eta": 0.0, "seed": seed,
                "credit": credit, "episodes": [{"cost": c} for c in costs]}  # fmt: skip

    # Bests -5, -9, -7 -> median -7; the default-credit session is its own group.
    out = best_costs([run(0, [-1, -5]), run(1, [-9, -2]), run(2, [-7]), run(0, [-3], "default")])
    assert out == {("pendulum", "coach", 0.0, "calibrated"): -7.0,
                   ("pendulum", "coach", 0.0, "default"): -3.0}  # fmt: skip


def test_spread_lines_summarise_over_teachers_by_hand():
    from coachlab.bench.teaching_doc import _spread_lines

    def entry(final, ps, sim):
        return {"final": final, "vs_ps": {"worse_significant": ps},
                "vs_simultaneous": {"worse_significant": sim}, "kept": 1}  # fmt: skip

    spread = {
        "command": "c",
        "runs": 2,
        "rollouts": 3,
        "teachers": {
            # robust -5 below Simultaneous -4 and PS -3: below both.
            "a": {"own_cost": -1.0, "etas": {"0": entry(
                {"robust": [-5, 1], "simultaneous": [-4, 1], "pibb-cma": [-3, 1]}, 2, 0)}},
            # robust -3.5 between Simultaneous -4 and PS -3: below the worse only.
            "b": {"own_cost": -2.0, "etas": {"0": entry(
                {"robust": [-3.5, 1], "simultaneous": [-4, 1], "pibb-cma": [-3, 1]}, 0, 7)}},
        },
    }  # fmt: skip
    text = "\n".join(_spread_lines(spread))
    assert "| a (-1) | 0 | -5 +- 1 | -4 +- 1 | -3 +- 1 | 2 | 0 | 1 of 2 |" in text
    assert (
        "- eta=0, 2 teachers: `robust` beyond the bands behind PI^BB-CMA at 0-2 rollouts per "
        "teacher, behind Simultaneous at 0-7; its final mean (lower is better) is below both of "
        "theirs under 1 teachers and below the worse of the two under 2."
    ) in text
    # With the family-wise counts stored: 1 and 0 behind PS, 3 and 5 behind Simultaneous.
    for t, ps, sim in (("a", 1, 3), ("b", 0, 5)):
        e = spread["teachers"][t]["etas"]["0"]
        e["vs_ps"]["worse_familywise"], e["vs_simultaneous"]["worse_familywise"] = ps, sim
    text = "\n".join(_spread_lines(spread))
    assert "| a (-1) | 0 | -5 +- 1 | -4 +- 1 | -3 +- 1 | 2 (1) | 0 (3) | 1 of 2 |" in text
    assert "behind Simultaneous at 0-7 (beyond the family-wise band: 0-1 and 3-5);" in text


def test_mean_gap_averages_the_difference_of_means_over_the_rollouts_counted_from_1():
    from coachlab.bench.teaching_doc import mean_gap

    # Means over runs: a = 1, 4, 8, 0; b = 0, 1, 2, 100. Rollouts 2-3: (4 - 1 + 8 - 2) / 2 = 4.5.
    a = np.array([[0.0, 2.0, 8.0, 0.0], [2.0, 6.0, 8.0, 0.0]])
    b = np.array([[0.0, 1.0, 2.0, 100.0]])
    assert mean_gap(a, b, 2, 3) == 4.5
    assert mean_gap(a, b, 1, 1) == 1.0


def test_seed_entry_compares_robust_with_ps_at_04_and_simultaneous_at_0():
    from coachlab.bench.teaching_doc import seed_entry

    # 2 identical runs x 150 rollouts, so no spread: "beyond the bands" is "worse". PS -10
    # everywhere; robust at 0.4 -5 at rollout 2 and -9 from rollout 21 on: behind at 1 + 130
    # rollouts, first at rollout 2 (index 1), gap over 21-150 +1. Simultaneous -20; robust at 0
    # -19 at rollout 3 and -22 from rollout 21: behind at rollout 3 only, gap -2.
    def rows(value, changes):
        x = np.full(150, float(value))
        for where, v in changes:
            x[where] = v
        return np.stack([x, x])

    costs = {("pibb-cma", 0.0): rows(-10, []), ("simultaneous", 0.0): rows(-20, []),
             ("robust", 0.0): rows(-20, [(2, -19), (slice(20, None), -22)]),
             ("robust", 0.4): rows(-10, [(1, -5), (slice(20, None), -9)]),
             ("simultaneous", 0.4): rows(0, [])}  # fmt: skip
    e = seed_entry(costs, 3, 7, ["cmd"])
    assert (e["n_sure"], e["seed"], e["commands"]) == (3, 7, ["cmd"])
    assert e["vs_ps"]["worse_significant"] == 131 and e["vs_ps"]["first_worse_significant"] == 1
    assert e["vs_simultaneous"]["worse_significant"] == 1
    assert e["vs_simultaneous"]["first_worse_significant"] == 2
    assert (e["gap_ps"], e["gap_simultaneous"]) == (1.0, -2.0)
    assert e["final"] == {"robust 0": [-22.0, 0.0], "robust 0.4": [-9.0, 0.0],
                          "pibb-cma": [-10.0, 0.0], "simultaneous 0": [-20.0, 0.0]}  # fmt: skip


def test_spec_command_names_only_the_options_the_runs_changed():
    from coachlab.bench.teaching_doc import _spec_command

    spec = {"task": "cartpole", "agents": ["robust"], "eta": [0.0, 0.4], "runs": 50,
            "rollouts": 300, "seed": 3, "robust_sure": 3}  # fmt: skip
    assert _spec_command(spec) == (
        "coachlab experiment cartpole --agents robust --eta 0,0.4 --runs 50 --rollouts 300 "
        "--seed 3 --robust-sure 3 --jobs 2 --out OUT"
    )
    # The default n_sure (2; or a spec stored before the option) is not written; the seed is.
    spec = {**spec, "seed": 0, "agents": ["pibb-cma", "robust"]}
    del spec["robust_sure"]
    assert _spec_command(spec).endswith("--agents pibb-cma,robust --eta 0,0.4 --runs 50 "
                                        "--rollouts 300 --seed 0 --jobs 2 --out OUT")  # fmt: skip
    assert _spec_command({**spec, "robust_sure": 2}) == _spec_command(spec)
    assert _spec_command({**spec, "robust_chance_until": None}) == _spec_command(spec)
    assert _spec_command({**spec, "robust_chance_until": 4}).endswith(
        "--seed 0 --robust-chance-until 4 --jobs 2 --out OUT"
    )


def test_seed_lines_count_the_seeds_meeting_each_target_and_the_totals_by_hand():
    from coachlab.bench.teaching_doc import _seed_lines

    def entry(n_sure, seed, ps, ps_fw, sim, sim_fw, gap):
        return {"n_sure": n_sure, "seed": seed, "commands": [f"c{n_sure} --seed {seed} --out"],
                "vs_ps": {"worse_significant": ps, "worse_familywise": ps_fw},
                "vs_simultaneous": {"worse_significant": sim, "worse_familywise": sim_fw},
                "gap_ps": gap, "gap_simultaneous": 1.0,
                "final": {"robust 0": [-3.0, 1.0], "robust 0.4": [-2.0, 1.0],
                          "pibb-cma": [-1.0, 1.0], "simultaneous 0": [-4.0, 1.0]}}  # fmt: skip

    entries = [entry(2, 1, 27, 0, 2, 1, 10.0), entry(2, 0, 0, 0, 0, 0, -10.0),
               entry(3, 0, 4, 1, 0, 0, 5.0)]  # fmt: skip
    text = "\n".join(_seed_lines(entries))
    # Rows sorted by rule, then seed.
    assert text.index("| 2 sure, block 3 while falling (2) | 0 |") < text.index("(2) | 1 |")
    row = (
        "| 2 sure, block 3 while falling (2) | 1 | 27 (0) | +10 | 2 (1) | +1 | -3 / -2 | -1 / -4 |"
    )
    assert row in text
    # Rule 2: both targets met on seed 0 only, per rollout and family-wise (seed 1 is 1 beyond
    # the family-wise band behind Simultaneous); totals 27 (0) and 2 (1); gaps
    # +10 and -10: mean 0, sd sqrt(((10)^2 + (-10)^2) / 1) = 14.1.
    assert (
        "- 2 sure, block 3 while falling (2): 2 seeds; both targets met at every rollout by "
        "the per-rollout test on 1 of 2 seeds, by the family-wise band on 1 of 2; rollouts "
        "behind PS at eta = 0.4 in total 27 (0), behind Simultaneous at eta = 0 2 (1); mean gap "
        "to PS +0 (sd over seeds 14), to Simultaneous +1."
    ) in text
    assert "- 3 sure (3): 1 seeds; both targets met at every rollout by the per-rollout test on " \
        "0 of 1 seeds, by the family-wise band on 0 of 1;" in text  # fmt: skip
    assert "- The default is `--robust-sure 2` (`RobustConfig.n_sure`;" in text
    assert "band) with `--robust-chance-until` unset (`RobustConfig.chance_until`," in text
    # On seed 0, the one both rules ran, rule 2 meets both targets family-wise, rule 3 not.
    assert "on the seeds every rule ran (0): 2 sure, block 3 while falling (2); 3 sure (3)." in text
    # One command line per rule with the seeds it ran.
    assert (
        "- `c2 --seed S --out` for S = 0, 1" in text and "- `c3 --seed S --out` for S = 0" in text
    )


def test_delayed_reference_compares_a_seeds_ps_d_rollouts_late_with_the_others():
    from coachlab.bench.teaching_doc import _delayed_lines, delayed_reference

    # Two identical runs per seed (no spread: "beyond the bands" is "worse"). Seed 0 falls
    # 0, -1, -2, -3, -4; seed 1 is flat at -1. Seed 0 one rollout late (its 0, -1, -2, -3 at
    # rollouts 2-5) against seed 1's -1: worse at rollout 2 only (0 > -1). Seed 1 late (-1 at
    # rollouts 2-5) against seed 0's -1, -2, -3, -4: worse at rollouts 3, 4, 5.
    ps = {0: np.array([[0.0, -1, -2, -3, -4]] * 2), 1: np.full((2, 5), -1.0)}
    out = delayed_reference(ps, (1,))
    assert out == {"1": [
        {"late": 0, "other": 1, "n_rollouts": 4, "worse_significant": 1, "worse_familywise": 1},
        {"late": 1, "other": 0, "n_rollouts": 4, "worse_significant": 3, "worse_familywise": 3},
    ]}  # fmt: skip
    assert _delayed_lines(out) == [
        "- PI^BB-CMA 1 rollouts late against PI^BB-CMA of another master seed (its rollout "
        "t - 1 at rollout t, from rollout 2 on; 2 ordered pairs of the seeds above, each seed "
        "late against the next and the previous): behind beyond both per-rollout bands "
        "somewhere in 2 of 2 pairs (mean 2.0 rollouts), beyond the family-wise band in 2 of 2 "
        "(mean 2.0)."
    ]
    # Four seeds: a ring 0-1-2-3-0 in both directions, 8 of the 12 ordered pairs.
    four = {s: np.full((2, 5), -1.0) for s in (0, 1, 2, 3)}
    pairs = [(r["late"], r["other"]) for r in delayed_reference(four, (1,))["1"]]
    assert pairs == [(0, 1), (0, 3), (1, 0), (1, 2), (2, 1), (2, 3), (3, 0), (3, 2)]


def test_step_adaptation_sentence_compares_each_row_with_its_twin_without_it():
    from coachlab.bench.teaching_doc import _step_adaptation_lines

    def row(variant, bests):
        return {"task": "pendulum", "variant": variant, "runs": [{"best_cost": b} for b in bests]}

    rows = [
        row("session default, calibrated credit (x)", [-438.0, -440.0, -437.0]),  # median -438
        row("same, without step adaptation (before 0.2.0)", [-434.0, -431.0, -435.0]),  # -434
        row("same at speed 4 (estimate / 4 ...)", [-269.0, -247.0, -219.0]),  # -247
        row("same at speed 4, without step adaptation", [-410.0, -412.0, -428.0]),  # -412
        row("same, credit counted back from the arrival step (before)", [-226.0, -155.0]),
        row("same, and without step adaptation", [-420.0, -424.0, -406.0]),  # -420
        {"task": "cartpole", "variant": "same, without step adaptation", "runs": []},
    ]
    [text, blank] = _step_adaptation_lines(rows)
    assert blank == ""
    assert "from -434 to -438 at speed 1" in text
    assert "at speed 4 from -412 to -247" in text
    assert "100 ms after the press from -420 to -190" in text  # median of -226, -155
    assert "but it loses" in text and "for that calibrated gain at speed 1" in text
    assert _step_adaptation_lines(rows[:3]) == []  # a twin missing: no sentence
    # Without a gain at speed 1 (-430 with it against -434 without) the sentence says so.
    rows[0] = row("session default, calibrated credit (x)", [-430.0])
    [text, _] = _step_adaptation_lines(rows)
    assert "from -434 to -430 at speed 1" in text and "does not gain" in text
    assert "calibrated gain" not in text
    # Where a mis-timed row is not worse with it (-420 against -412), no "loses".
    rows[2] = row("same at speed 4 (estimate / 4 ...)", [-420.0])
    [text, _] = _step_adaptation_lines(rows)
    assert "and it changes it where" in text and "loses" not in text


def test_seed_lines_keep_rules_apart_by_their_late_chance():
    from coachlab.bench.teaching_doc import _seed_lines

    def entry(until, gap, seed=0):
        e = {"n_sure": 2, "seed": seed, "commands": ["c"], "gap_ps": gap, "gap_simultaneous": 0.0,
             "vs_ps": {"worse_significant": 1, "worse_familywise": 0},
             "vs_simultaneous": {"worse_significant": 0, "worse_familywise": 0},
             "final": {k: [0.0, 0.0] for k in ("robust 0", "robust 0.4", "pibb-cma",
                                                "simultaneous 0")}}  # fmt: skip
        return e if until == "absent" else {**e, "chance_until": until}

    # Stored before the option (no key) and unset are one rule; 3 another, listed after it.
    text = "\n".join(_seed_lines([entry(3, 5.0), entry("absent", 1.0, 1), entry(None, 2.0)]))
    late = "2 sure, block 3 while falling, the taught stream's chance after 3 blocks only while "
    assert text.index("| 2 sure, block 3 while falling (2) | 1 |") < text.index(late)
    assert f"| {late}improving (2, 3) | 0 | 1 (0) | +5 |" in text
    assert "- 2 sure, block 3 while falling (2): 2 seeds;" in text
    assert f"- {late}improving (2, 3): 1 seeds;" in text
    # On seed 0, the one both ran, both meet the targets family-wise and per rollout with 1
    # rollout behind per rollout and none family-wise; the unset rule's gap there, 2, is below 5.
    assert f"ran (0): 2 sure, block 3 while falling (2); {late}improving (2, 3)." in text


def test_block_lines_render_each_curve_and_the_ranges_over_seeds_by_hand():
    from coachlab.bench.teaching_doc import _not_yet_improved, block_lines

    def stats(taught, chance, first, ahead_means, balanced, ps_balanced):
        return {"n_runs": 4, "n_blocks": 30, "taught": taught, "late": chance + 1.0,
                "late_by": {"chance": chance, "ahead": 0.5, "trend": 0.5}, "first_ps": first,
                "ahead_runs": 2, "ahead_balanced": 1, "ahead_taught": ahead_means[0],
                "ahead_ps": ahead_means[1], "improving_2": 1, "falling_2": 3,
                "balanced": balanced, "ps_balanced": ps_balanced}  # fmt: skip

    entries = [
        {"n_sure": 2, "chance_until": None, "seed": 1,
         "etas": {"0.4": stats(8.0, 2.0, {"3": 2, "4": 1, "9": 1}, (-60.0, -35.0), 1, 2)}},
        {"n_sure": 2, "chance_until": None, "seed": 0,
         "etas": {"0.4": stats(7.0, 1.5, {"never": 1, "3": 3}, (None, None), 0, 1),
                  "0": stats(17.0, 0.5, {"never": 4}, (None, None), 3, 1)}},
        {"n_sure": 2, "chance_until": 3, "seed": 0,
         "etas": {"0.4": stats(5.0, 0.0, {"3": 4}, (None, None), 2, 1)}},
    ]  # fmt: skip
    text = "\n".join(block_lines(entries))
    # Rows by rule, then seed, then eta; PS from block 3 / 4 / later / never.
    rows = [line for line in text.splitlines() if line.startswith("| 2")]
    assert rows == [
        "| 2 | 0 | 0 | 17.0 of 30 | 1.5 | 0.5 / 0.5 / 0.5 | 0 / 0 / 0 / 4 | 2 (1) | - | 3 / 1 "
        "| 1 (3) |",
        "| 2 | 0 | 0.4 | 7.0 of 30 | 2.5 | 1.5 / 0.5 / 0.5 | 3 / 0 / 0 / 1 | 2 (1) | - | 0 / 1 "
        "| 1 (3) |",
        "| 2 | 1 | 0.4 | 8.0 of 30 | 3.0 | 2.0 / 0.5 / 0.5 | 2 / 1 / 1 / 0 | 2 (1) | -60 / -35 "
        "| 1 / 2 | 1 (3) |",
        "| 2, 3 | 0 | 0.4 | 5.0 of 30 | 1.0 | 0.0 / 0.5 / 0.5 | 4 / 0 / 0 / 0 | 2 (1) | - | "
        "2 / 1 | 1 (3) |",
    ]
    # Rule 2 at eta 0.4 over seeds 0 and 1: taught 7.0-8.0, late 2.5-3.0, chance 1.5-2.0;
    # balancing 0 + 1 of 8 runs, PI^BB-CMA's 1 + 2.
    assert (
        "- 2 sure, block 3 while falling (2), eta = 0.4 (seeds 0, 1): taught 7.0-8.0 of 30 "
        "blocks per run, 2.5-3.0 after block 5: 1.5-2.0 as the laggard's chance, 0.5 far "
        "ahead, 0.5 by the trend test; balancing 1 of 8 runs (PI^BB-CMA 3)."
    ) in text
    assert "- 2 sure, block 3 while falling (2), eta = 0 (seeds 0): taught 17.0 of 30" in text
    # At eta = 0 one run of 4 passes the trend test after 2 blocks: 75 % have not improved.
    assert _not_yet_improved(entries) == "75 % of " and _not_yet_improved(None) == "many of "


def _frozen_run(seed: int = 0) -> dict:
    return {"seed": seed, "taught_costs": [-10.0, -440.0, -447.0, -430.0],
            "frozen_costs": [-5.0, -446.0, -441.0, -445.0],
            "teacher_costs": [-446.0, -445.0, -447.0, -444.0], "frozen_alone": -443.0,
            "minutes_to_full": 0.5, "best_cost": -447.0, "n_presses": 1, "n_dropped": 0,
            "presses_per_s": 1.0, "median_action_change": 0.1, "median_alpha": 0.5,
            "policy_cost": -440.0}  # fmt: skip


def test_frozen_entry_sets_each_taught_episode_beside_its_frozen_pupil_and_teacher():
    from coachlab.bench.teaching_doc import frozen_entry

    e = frozen_entry(_frozen_run(), -445.8)
    # Best taught: episode 2 (-447; teacher -447 there, its frozen weights -441 there).
    assert (e["best_taught"], e["teacher_at_taught"], e["frozen_at_taught"]) == (-447, -447, -441)
    # Best frozen: episode 1 (-446; teacher -445 there).
    assert (e["best_frozen"], e["teacher_at_frozen"], e["frozen_alone"]) == (-446, -445, -443)
    # At or below -445.8: taught -447; frozen -446; teacher -446 and -447.
    assert (e["taught_reached"], e["frozen_reached"], e["teacher_reached"]) == (1, 1, 2)
    # Last 3 episodes: taught - teacher = 5, 0, 14 -> 5; frozen - teacher = -1, 6, -1 -> -1.
    assert (e["taught_gap"], e["frozen_gap"]) == (5.0, -1.0)


def test_sweep_rows_render_and_plot_against_the_teachers_delay(tmp_path):
    from coachlab.bench.teaching_doc import _frozen_lines, _sweep_lines, plot_sweep

    rows = [
        {"task": "pendulum", "variant": f"delay sweep: teacher delay {d} ms", "reference": -445.8,
         "teacher": {"delay_ms": float(d)}, "runs": [_frozen_run(0), _frozen_run(1)]}
        for d in (0, 300)
    ]  # fmt: skip
    other = {"task": "pendulum", "variant": "something else", "reference": -445.8,
             "runs": [_frozen_run()]}  # fmt: skip
    sweep = _sweep_lines([*rows, other])
    assert sum(line.startswith("| teacher delay") for line in sweep) == 2
    # Both seeds reach taught and frozen; medians of two equal runs are the run's own values.
    assert "| teacher delay 300 ms | 2 / 2 of 2 | -447.0 | -446.0 | -443.0 | +5.0 | -1.0 |" in sweep
    frozen = _frozen_lines([*rows, other])
    assert (
        "| delay sweep: teacher delay 0 ms | 1 | 4 | -447.0 (-447.0) | -441.0 | -446.0 "
        "(-445.0) | -443.0 | +5.0 | -1.0 | 1 / 1 / 2 |" in frozen
    )
    assert not any("something else" in line for line in frozen)
    assert plot_sweep(rows, tmp_path / "sweep.png") and (tmp_path / "sweep.png").stat().st_size
    assert not plot_sweep([other], tmp_path / "none.png") and not (tmp_path / "none.png").exists()
    assert _sweep_lines([other]) == [] == _frozen_lines([{**other, "reference": None}])


def test_limit_paragraph_compares_presses_policy_and_the_teachers_own_spread():
    from coachlab.bench.teaching_doc import _limit_lines

    base = {"task": "pendulum", "variant": "session default, calibrated credit (x)",
            "reference": -445.8, "runs": [_frozen_run(0), _frozen_run(1)]}  # fmt: skip
    text = " ".join(_limit_lines([base]))
    # Taught best -447, frozen best -446 (teacher -445 at its start): the presses made the
    # best 1 better, the frozen pupil is 1 ahead of the teacher: the gap is not in the policy.
    assert "best taught episode is -447.0 (median over 2 seeds)" in text
    assert "best frozen pupil -446.0 (-443.0 over" in text
    assert "make the best 1.0 better" in text and "is 1.0 ahead of the teacher" in text
    assert "in the scoring while the teacher presses" in text
    # 8 episodes: taught -447 and frozen -446 reach -445.8 once per seed; the teacher from 4
    # starts (-446, -447 per seed), its costs -447 ... -444.
    assert "Of the 8 episodes 2 taught and 2 frozen reach the threshold -445.8" in text
    assert "from 4 of those starts (its own cost ranges -447.0 to -444.0" in text
    worse = {**base, "runs": [{**_frozen_run(), "frozen_costs": [-5.0, -430.0, -441.0, -420.0]}]}
    # Frozen best -441 (teacher -447 there), 6 short; the presses made the best 6 better.
    assert "in the learned policy" in " ".join(_limit_lines([worse]))
    assert _limit_lines([{**base, "variant": "other"}]) == []


def test_limit_paragraph_names_the_memory_and_tolerance_rows_when_stored():
    from coachlab.bench.teaching_doc import _limit_lines

    def row(name: str) -> dict:
        return {"task": "pendulum", "variant": name, "reference": -445.8,
                "runs": [_frozen_run(0)]}  # fmt: skip

    rows = [row("session default, calibrated credit"), row("calibrated, sign memory 0.1 (x)"),
            row("calibrated, teacher's perception tolerance 0.05 V (y)")]  # fmt: skip
    text = " ".join(_limit_lines(rows))
    assert "With the sign memory of before (rate 0.1) the best taught episode is -447.0" in text
    assert "differences of at most 0.05 V (an option, not the benchmark's teacher)" in text
    assert "1 of 1 seeds reaching the threshold taught" in text
