"""Teaching benchmark in minutes at human pace: live sessions through a real server.

Starts the real app (:class:`~coachlab.server.runner.ServerThread`, SQLite in a temp folder, on
127.0.0.1) and teaches one live session per (task, agent, eta, seed) with the human-paced
simulated teacher of ``coachlab teacher`` (:mod:`coachlab.teaching.live_teacher`: at most 10
presses/s, 300 +- 50 ms reaction delay, 40 ms key hold, paper eq. 12-13 advice with the episode
decay). It reports, per task, agent and eta, the minutes until the first full-length episode
(cart-pole: the task's horizon, 5000 steps; pendulum: an episode cost no worse than the teacher
policy's own cost, ``teaching.teachers.teacher_cost``), and plots episode length vs. minutes.

Faster than real time (``--speed S``, the session's speed control, 0.25-4): the session then
advances S simulated steps per wall-clock step, and every timing of the teacher (delay, jitter,
hold, press rate) is divided by S, so in *simulated* time the teacher is exactly the human-paced
one. The session's credit window is a person's reaction in wall-clock seconds, scaled by the
speed, so the benchmark gives its sessions the window divided by S (:func:`scaled_window`; a
calibration of the scaled teacher does the same by itself), and the credit sees the same delays in
simulated steps as at speed 1. "Minutes" are
simulated minutes = wall minutes x S. What is not scaled: the server's own latency (a tick, the
websocket round trip), which at S = 4 counts four times as much in simulated time as at S = 1, so
a speed-4 run is slightly pessimistic for the teacher.

On the pendulum that unscaled part is not slight: a key reaches the session at the first tick
after it is due, and a frame shows the state at the end of its tick, so the delay from the state
the teacher judged to the step its correction is credited from is a whole number of ticks, one
less than the ticks it waited: 12 or 16 steps at speed 4 (mean ~13) against 12-17 at speed 1,
while the swing's half period is ~14 steps (issue 14's profile; see bench/teaching_profile.py).
Measure the pendulum at speed 1.

Credit (``--credits``): ``default`` is the session's uniform 0.2-0.6 s window; ``calibrated``
first runs the practice calibration a participant would (a reaction-time test through the
server's ``/api/sessions/{id}/calibration`` on a practice session: ``DEFAULT_TRIALS`` trials,
each delay drawn from the teacher's own reaction law,
:func:`coachlab.teaching.live_teacher.reaction_delay`, in wall-clock time) and teaches with the
session created from that calibration. The server's estimator rejects delays under 100 ms as
anticipations, so the scaled teacher of speed 4 (75 ms) cannot be calibrated: at speed S > 1 the
calibrated credit needs a teacher that is no faster than a person.

``python -m coachlab.bench.teaching [--speed 4] [--minutes 5] [--seeds 5] [--credits default]
[--parallel 1] [--quick] [--merge] [--out docs/results/teaching.json]``; the results go under
``"live"`` -> the task list (with ``@speed S`` for a speed other than 4) in the JSON, and
``python -m coachlab.bench.teaching_doc`` puts them into docs/reproduction.md. With ``--merge``
the sessions of other (task, agent, eta, credit, seed) cases already stored under the same key
are kept and the summary covers them all, so a benchmark can be measured in short runs (each
command is recorded). ``--parallel N`` teaches N sessions at once (one teacher thread each, all
in one server, within its ``max_sessions``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from coachlab.client import CoachlabClient, teach
from coachlab.learners.delay import ANTICIPATION_S
from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.sims.registry import make
from coachlab.storage.calibrations import DEFAULT_TRIALS
from coachlab.teaching.live_teacher import LiveTeacherConfig, reaction_delay
from coachlab.teaching.session_config import SessionConfig
from coachlab.teaching.teachers import teacher_cost

#: The human-paced teacher (issue 14; ``coachlab teacher`` defaults, decay 1.0 as measured there).
HUMAN = LiveTeacherConfig(
    eta=0.0, delay_ms=300.0, jitter_ms=50.0, max_rate=10.0, hold_ms=40.0, epsilon_decay=1.0
)


@dataclass(frozen=True)
class Case:
    """One live session of the benchmark."""

    task: str
    agent: str
    eta: float
    seed: int
    credit: str = "default"
    """default (the session's uniform window) or calibrated (after a practice calibration)."""


CREDITS = ("default", "calibrated")
#: Stream of the practice calibration's random numbers (apart from the teaching's).
CALIBRATION_STREAM = 1


def calibration_delays(config: LiveTeacherConfig, seed: int) -> list[float]:
    """The delays [s] the teacher shows in a practice calibration of ``DEFAULT_TRIALS`` trials."""
    rng = np.random.default_rng((seed, CALIBRATION_STREAM))
    return [float(d) for d in reaction_delay(config, rng, DEFAULT_TRIALS)]


def calibrate(api: CoachlabClient, config: LiveTeacherConfig, seed: int) -> dict[str, Any]:
    """Run the practice calibration through the server; its stored estimate.

    A practice session (never connected, so paused) gets a calibration schedule; each trial's
    stamps are what the page would measure for a press ``calibration_delays`` after the
    stimulus was drawn.

    Raises:
        RuntimeError: If the server found the calibration unusable (e.g. anticipations).
    """
    practice = api.create_session("cartpole", "coach", seed=seed).session_id
    schedule = api.start_calibration(practice)
    trials, start = [], 1000.0
    for i, (fp, delay) in enumerate(
        zip(schedule["foreperiods_ms"], calibration_delays(config, seed), strict=True)
    ):
        shown = start + fp
        trials.append(
            {"i_trial": i, "start_time": start, "shown_time": shown,
             "press_time": shown + 1000.0 * delay, "shown_frame": None, "press_frame": None}
        )  # fmt: skip
        start = shown + 2000.0
    done = api.upload_calibration(practice, schedule["calibration_id"], trials)
    if done["status"] != "done":
        raise RuntimeError(f"the teacher's calibration is unusable: {done}")
    return done


def scaled(config: LiveTeacherConfig, speed: float) -> LiveTeacherConfig:
    """The teacher's wall-clock timing at session speed ``speed`` (human pace in sim time)."""
    return replace(
        config,
        delay_ms=config.delay_ms / speed,
        jitter_ms=config.jitter_ms / speed,
        hold_ms=config.hold_ms / speed,
        max_rate=config.max_rate * speed,
    )


def scaled_window(speed: float) -> dict[str, float]:
    """The default credit window for the teacher :func:`scaled` to ``speed`` (session options).

    A session's window is a person's reaction in wall-clock seconds and the session multiplies
    it by its speed (``SessionConfig.credit_wall_clock``). The scaled teacher reacts in 1/S of a
    person's wall-clock time, so its window is the default 0.2-0.6 s divided by S: S times that
    is 0.2-0.6 s of simulated time again, the steps the teacher's delays span (and the window
    of the stored sessions, which ran before the window followed the speed).
    """
    default = SessionConfig()
    return {"credit_low": default.credit_low / speed, "credit_high": default.credit_high / speed}


def success(task: str, steps: int, cost: float, reference: float | None) -> bool:
    """Whether an episode is "full length": the horizon (cart-pole) or teacher-level cost."""
    if task == "pendulum":
        assert reference is not None
        return cost <= reference
    return steps >= make(task).spec.max_steps


def run_case(
    server: ServerThread, case: Case, minutes: float, speed: float, reference: float | None
) -> dict[str, Any]:
    """Teach one session for ``minutes`` simulated minutes; episodes with their minute stamps."""
    config = scaled(replace(HUMAN, eta=case.eta), speed)
    calibration: dict[str, Any] | None = None
    options: dict[str, Any] = {"seed": case.seed}
    with CoachlabClient(server.url) as api:
        if case.credit == "calibrated":
            calibration = calibrate(api, config, case.seed)
            options["calibration_id"] = calibration["calibration_id"]
        else:
            options.update(scaled_window(speed))
        sid = api.create_session(case.task, case.agent, **options).session_id
    episodes: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    def on_episode(msg: dict[str, Any]) -> None:
        minute = (time.perf_counter() - t0) * speed / 60.0
        episodes.append({"minute": minute, "steps": int(msg["steps"]), "cost": float(msg["cost"])})

    report = teach(
        server.ws_url,
        sid,
        config,
        duration_s=minutes * 60.0 / speed,
        speed=speed,
        seed=case.seed,
        on_episode=on_episode,
    )
    with CoachlabClient(server.url) as api:
        used = api.session(sid)["config"]  # what the session's credit was built from
    first = next(
        (e["minute"] for e in episodes if success(case.task, e["steps"], e["cost"], reference)),
        None,
    )
    return {
        **case.__dict__,
        "minutes": minutes,
        "episodes": episodes,
        "minutes_to_full": first,
        "n_presses": report.n_presses,
        "n_dropped": report.n_dropped,
        "calibration": None
        if calibration is None
        else {k: calibration[k] for k in ("median_s", "spread_s", "n_used")},
        "session_delay": [used["delay_median"], used["delay_spread"]],
        "session_window": [used["credit_low"], used["credit_high"]],
    }


def summarise(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Median minutes to a full-length episode per (task, agent, eta, credit).

    Unreached counts as inf; the range is over the seeds that reached it.
    """
    groups: dict[tuple[str, str, float, str], list[float]] = {}
    for r in results:
        m = r["minutes_to_full"]
        groups.setdefault((r["task"], r["agent"], r["eta"], r.get("credit", "default")), []).append(
            float("inf") if m is None else m
        )
    out = []
    for (task, agent, eta, credit), mins in sorted(groups.items()):
        med = statistics.median(mins)
        reached = [m for m in mins if m != float("inf")]
        out.append(
            {
                "task": task,
                "agent": agent,
                "eta": eta,
                "credit": credit,
                "n_seeds": len(mins),
                "reached": len(reached),
                "median_minutes": None if med == float("inf") else med,
                "range_minutes": [min(reached), max(reached)] if reached else None,
            }
        )
    return out


def merge(
    before: dict[str, Any] | None, results: list[dict[str, Any]], command: str
) -> tuple[list[str], list[dict[str, Any]]]:
    """Commands and sessions of a stored benchmark entry plus a new run (``--merge``).

    A stored session of a (task, agent, eta, seed) case the new run measured again is dropped.
    """
    if before is None:
        return [command], results
    new = {_case_key(r) for r in results}
    kept = [r for r in before["sessions"] if _case_key(r) not in new]
    return [*before.get("commands", [before["command"]]), command], kept + results


def _case_key(r: dict[str, Any]) -> tuple[str, str, float, str, int]:
    return (r["task"], r["agent"], r["eta"], r.get("credit", "default"), r["seed"])


def plot(results: list[dict[str, Any]], path: Path) -> None:
    """Episode length vs. simulated minutes, one panel per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in results})
    fig, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for r in (r for r in results if r["task"] == task):
            xs = [e["minute"] for e in r["episodes"]]
            ys = [e["steps"] for e in r["episodes"]]
            credit = r.get("credit", "default")
            label = f"{r['agent']} eta={r['eta']:g} {credit} seed {r['seed']}"
            ax.plot(xs, ys, lw=0.8, label=label)
        ax.set_title(task)
        ax.set_xlabel("simulated minutes (wall minutes x speed), human-paced teacher")
        ax.set_ylabel("episode length [steps]")
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark and write the JSON (and the plot next to it)."""
    p = argparse.ArgumentParser(prog="python -m coachlab.bench.teaching")
    p.add_argument("--speed", type=float, default=4.0, help="session speed 0.25-4 (4)")
    p.add_argument("--minutes", type=float, default=5.0, help="simulated minutes per session")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--first-seed", type=int, default=0, help="seeds first-seed ... + seeds - 1")
    p.add_argument("--tasks", default="cartpole,pendulum")
    p.add_argument("--agents", default="coach,simultaneous")
    p.add_argument("--etas", default="0,0.2")
    p.add_argument("--credits", default="default", help="default and/or calibrated")
    p.add_argument("--parallel", type=int, default=1, help="sessions taught at once (<= 16)")
    p.add_argument("--quick", action="store_true", help="one short cart-pole session (tests)")
    p.add_argument("--out", type=Path, default=Path("docs/results/teaching.json"))
    p.add_argument(
        "--merge", action="store_true", help="keep the stored sessions of the other cases"
    )
    args = p.parse_args(argv)
    if not 0.25 <= args.speed <= 4:
        p.error(f"--speed must be in 0.25...4, got {args.speed}")
    tasks, agents = args.tasks.split(","), args.agents.split(",")
    etas = [float(e) for e in args.etas.split(",")]
    credits = args.credits.split(",")
    if not set(credits) <= set(CREDITS) or not 1 <= args.parallel <= 16:
        p.error(f"--credits takes {', '.join(CREDITS)}; --parallel 1 ... 16")
    # The teacher's delays are uniform in delay +- jitter at speed 1, divided by the speed.
    fastest_s = (HUMAN.delay_ms - HUMAN.jitter_ms) / 1000.0
    if "calibrated" in credits and fastest_s / args.speed < ANTICIPATION_S:
        p.error(
            f"--credits calibrated needs a speed whose teacher reacts no faster than a person: at "
            f"--speed {args.speed:g} its delays go down to {1000 * fastest_s / args.speed:.0f} "
            f"ms, which the calibration rejects as anticipations (< "
            f"{1000 * ANTICIPATION_S:.0f} ms); use --speed 1 (or up to "
            f"{fastest_s / ANTICIPATION_S:.1f})"
        )
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if args.quick:
        tasks, agents, etas, seeds, args.minutes = ["cartpole"], ["coach"], [0.0], [0], 0.25
        credits = ["default"]
    cases = [
        Case(t, a, e, s, c)
        for t in tasks for a in agents for e in etas for c in credits for s in seeds
    ]  # fmt: skip
    refs = {t: (teacher_cost(t) if t == "pendulum" else None) for t in tasks}
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(
            port=0, data_dir=Path(tmp), viser=False, sample_every=25,
            reserved_study_sessions=0, max_free_sessions_per_client=17,
        )  # fmt: skip
        with ServerThread(settings) as server:

            def one(case: Case) -> dict[str, Any]:
                r = run_case(server, case, args.minutes, args.speed, refs[case.task])
                print(
                    f"{case.task} {case.agent} eta={case.eta:g} {case.credit} "
                    f"seed={case.seed}: {len(r['episodes'])} episodes, longest "
                    f"{max((e['steps'] for e in r['episodes']), default=0)} steps, best cost "
                    f"{min((e['cost'] for e in r['episodes']), default=0.0):.0f}, "
                    f"minutes to full: {r['minutes_to_full']}",
                    flush=True,
                )
                return r

            with ThreadPoolExecutor(args.parallel) as pool:
                results = list(pool.map(one, cases))
    command = (
        "python -m coachlab.bench.teaching "
        f"--speed {args.speed:g} --minutes {args.minutes:g} --seeds {len(seeds)} "
        + (f"--first-seed {seeds[0]} " if seeds and seeds[0] else "")
        + f"--tasks {','.join(tasks)} --agents {','.join(agents)} "
        f"--etas {','.join(f'{e:g}' for e in etas)}"
        + (f" --credits {','.join(credits)}" if credits != ["default"] else "")
        + (f" --parallel {args.parallel}" if args.parallel > 1 else "")
        + (" --merge" if args.merge else "")
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    stored = json.loads(args.out.read_text()) if args.out.exists() else {}
    key = ",".join(tasks) + ("" if args.speed == 4.0 else f"@speed {args.speed:g}")
    before = stored.get("live", {}).get(key) if args.merge else None
    # A teacher field newer than the stored sessions had its default when they ran.
    if before is not None and (
        before["speed"] != args.speed
        or {**LiveTeacherConfig().__dict__, **before["teacher"]} != HUMAN.__dict__
    ):
        p.error("--merge needs the stored sessions' speed and teacher")
    commands, sessions = merge(before, results, command)
    out = {
        "command": command,
        "commands": commands,
        "speed": args.speed,
        "minutes": args.minutes,
        "teacher": HUMAN.__dict__,
        "references": refs,
        # Measured on the random-start benchmark (every run since it landed; older stored
        # entries lack the flag and the doc says they predate it).
        "random_starts": True,
        "summary": summarise(sessions),
        "sessions": sessions,
    }
    # One entry per task set (beside the headless results of bench/teaching_doc.py).
    stored.setdefault("live", {})[key] = out
    args.out.write_text(json.dumps(stored, indent=1))
    suffix = "" if args.speed == 4.0 else f"_speed{args.speed:g}"
    plot(sessions, args.out.with_name(f"{args.out.stem}_{'_'.join(tasks)}{suffix}.png"))
    for row in out["summary"]:
        print(json.dumps(row))
    return out


if __name__ == "__main__":
    main()
