"""Why teaching is slow at human pace: the live session and teacher on a virtual clock.

The same :class:`~coachlab.teaching.session.TeachingSession` and
:class:`~coachlab.teaching.live_teacher.LiveTeacher` as the live benchmark
(:mod:`coachlab.bench.teaching`), with the transport replaced by a virtual 50 Hz clock: one tick
per step (speed 1), every state frame goes to the teacher, and its key messages reach the session
at the first tick at or after they are due. So there is no server latency and no machine load:
minutes are simulated minutes, and a profile takes seconds. Per case it reports the minutes to
the first full-length episode (as the live benchmark judges it), the learned policy's own cost at
the end (run alone, no presses, from the starts the teacher's own cost is averaged over), the
presses per second, the
share of advice the rate limit dropped, and what one press does: the change of the policy's
action at the state the press arrived in (median |f(s) . delta theta| per applied correction)
and COACH's learning rate alpha = |H| at that state after the press.

``python -m coachlab.bench.teaching_profile [--seeds 3] [--tasks cartpole,pendulum] [--merge]
[--out docs/results/teaching.json]`` stores the profile under ``"profile"`` (with ``--merge`` the
stored rows of the tasks not profiled now are kept, and each command is recorded);
``python -m coachlab.bench.teaching_doc`` renders it.
"""

from __future__ import annotations

import argparse
import heapq
import json
import statistics
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from coachlab.bench.teaching import HUMAN, calibration_delays, scaled, scaled_window, success
from coachlab.learners.delay import estimate_delay
from coachlab.learners.features import RBFGrid
from coachlab.learners.policy import dot_features
from coachlab.teaching.episodes import run_batch
from coachlab.teaching.events import (
    Control,
    EpisodeEnded,
    FeedbackLogged,
    Frame,
    KeyDown,
    KeyUp,
    PublishState,
    Tick,
)
from coachlab.teaching.live_teacher import KeyPress, LiveTeacher, LiveTeacherConfig
from coachlab.teaching.session import SessionConfig, TeachingSession
from coachlab.teaching.teachers import (
    costs_from,
    load_teacher,
    policy_cost,
    rbf_teacher,
    teacher_cost,
)


@dataclass(frozen=True)
class Variant:
    """One profiled setting: session overrides and teacher overrides."""

    name: str
    session: dict[str, Any] = field(default_factory=dict)
    teacher: dict[str, Any] = field(default_factory=dict)
    speed: float = 1.0
    """Session speed; the teacher's timing is divided by it (as in the live benchmark)."""
    calibrated: bool = False
    """Credit from the teacher's practice calibration (``bench.teaching.calibration_delays``
    through the server's estimator), its wall-clock delay being the human's / speed."""
    judged_frame: bool = False
    """Key messages carry the frame the teacher reacted to instead of the frame shown at the
    press (what a browser and ``coachlab teacher`` send): an intent no browser knows."""
    latency_ms: float = 0.0
    """Wall-clock time from the frame shown at a press to the key's arrival at the session
    beyond the press itself (a network's frame-to-screen plus key-to-server way)."""
    matched: bool = False
    """Credit from the teacher's own delay law (median ``delay_ms``, spread ``jitter_ms`` /
    sqrt 3, the standard deviation of its uniform jitter): what a perfect calibration gives,
    also below the 100 ms a calibration rejects as anticipations (the delay sweep)."""


#: The teacher's delays of the delay sweep [ms] (0: no delay, immediate credit).
SWEEP_DELAYS_MS = (0.0, 100.0, 200.0, 300.0)
#: Prefix of the delay sweep's variant names (``bench.teaching_doc`` finds its rows by it).
SWEEP = "delay sweep"


def sweep_variant(delay_ms: float) -> Variant:
    """The delay sweep's case at ``delay_ms`` (step adaptation on, the session default).

    The human-paced teacher's jitter (none at 0 ms) and credit matched to its delay law
    (:attr:`Variant.matched`; immediate credit at 0 ms).
    """
    jitter = min(HUMAN.jitter_ms, delay_ms)
    teacher = {"delay_ms": delay_ms, "jitter_ms": jitter}
    name = f"{SWEEP}: teacher delay {delay_ms:.0f} +- {jitter:.0f} ms"
    if delay_ms == 0.0:
        return Variant(name + ", immediate credit", {"immediate_credit": True}, teacher)
    return Variant(name + ", credit matched to it", teacher=teacher, matched=True)


#: What is profiled: the paper's COACH step against the normalised human model at human pace;
#: on the pendulum also where its keys are read and how the reaction delay limits learning.
VARIANTS: dict[str, tuple[Variant, ...]] = {
    "cartpole": (
        Variant("paper step (Alg. 3)", {"normalised_model": False}),
        Variant("paper step, no rate limit (24 presses/s)", {"normalised_model": False},
                {"max_rate": 24.0, "hold_ms": 20.0}),
        Variant("normalised human model (session default)"),
    ),
    "pendulum": (
        Variant("paper step, keys read on arrival",
                {"normalised_model": False, "keys_at_seen_state": False}),
        Variant("normalised human model, keys read on arrival", {"keys_at_seen_state": False}),
        Variant("normalised, keys read in the frame shown at the press (session default)"),
        # A judged frame id is no shown frame: counting the window back from it would take the
        # delay twice, so these two credit from the arrival step (as they were measured).
        Variant("same, keys read in the frame the teacher judged (no browser knows it)",
                {"credit_at_shown_frame": False}, judged_frame=True),
        Variant("same, credit window 0.25-0.35 s (the teacher's delay +- jitter)",
                {"credit_low": 0.25, "credit_high": 0.35, "credit_at_shown_frame": False},
                judged_frame=True),
        Variant("same, teacher without delay, immediate credit", {"immediate_credit": True},
                {"delay_ms": 0.0, "jitter_ms": 0.0}),
        Variant("session default at speed 4 (as the live benchmark)", speed=4.0),
        Variant("same at speed 4, teacher without delay, immediate credit",
                {"immediate_credit": True}, {"delay_ms": 0.0, "jitter_ms": 0.0}, 4.0),
        Variant("session default, calibrated credit (the teacher's practice calibration); "
                "keys read in the shown frame less the calibrated delay", calibrated=True),
        Variant("same, without step adaptation (before 0.2.0)", {"step_adaptation": False},
                calibrated=True),
        Variant("same at speed 4 (estimate / 4 as the scaled teacher's wall delay, x 4 by the "
                "session)", speed=4.0, calibrated=True),
        Variant("same at speed 4, without step adaptation", {"step_adaptation": False},
                speed=4.0, calibrated=True),
        Variant("calibrated, 100 ms from the shown frame to the key's arrival, credit counted "
                "back from the shown frame (session default)", calibrated=True,
                latency_ms=100.0),
        Variant("same, credit counted back from the arrival step (before 0.2.0)",
                {"credit_at_shown_frame": False}, calibrated=True, latency_ms=100.0),
        Variant("same, and without step adaptation",
                {"credit_at_shown_frame": False, "step_adaptation": False}, calibrated=True,
                latency_ms=100.0),
        Variant("calibrated, e = 1 V (half the default)", {"error_magnitude": (1.0,)},
                calibrated=True),
        Variant("calibrated, e = 3 V", {"error_magnitude": (3.0,)}, calibrated=True),
        Variant("calibrated, beta = 0.1", {"beta": 0.1}, calibrated=True),
        Variant("calibrated, teacher with the paper's epsilon decay x 0.95 per episode",
                teacher={"epsilon_decay": 0.95}, calibrated=True),
        Variant("calibrated, sign memory 0.1 (step adaptation before step_memory)",
                {"step_memory": 0.1}, calibrated=True),
        Variant("calibrated, teacher's perception tolerance 0.05 V (not the benchmark's "
                "teacher)", teacher={"tolerance": 0.05}, calibrated=True),
        *(sweep_variant(d) for d in SWEEP_DELAYS_MS),
    ),
}  # fmt: skip


def message(frame: Frame) -> dict[str, Any]:
    """The fields of a ``state`` message the teacher reads (as server/manager.py sends them)."""
    return {
        "frame_id": frame.frame_id,
        "episode": frame.i_episode,
        "step": frame.step,
        "state": list(frame.state),
        "action": list(frame.action),
        "mode": frame.mode,
        "phase": frame.phase,
        "paused": frame.is_paused,
        "finished": frame.is_finished,
        "selection": frame.selection,
    }


def run_virtual(
    config: SessionConfig,
    teacher: LiveTeacherConfig,
    minutes: float,
    *,
    seed: int,
    speed: float = 1.0,
    judged_frame: bool = False,
    latency_s: float = 0.0,
) -> dict[str, Any]:
    """Teach one session for ``minutes`` simulated minutes on the virtual clock.

    At ``speed`` S each 50 Hz tick takes S steps and ``teacher`` is in wall-clock time (pass
    :func:`coachlab.bench.teaching.scaled` for a human-paced teacher in simulated time). A key
    message carries the latest frame the teacher had been sent, as from a browser (or, with
    ``judged_frame``, the frame the teacher reacted to), and reaches the session ``latency_s``
    of wall-clock time after the press (at the first tick at or after that).
    """
    session = TeachingSession(config)
    if speed != 1.0:
        session.handle(Control("speed", speed))
    live = LiveTeacher(config.task, teacher, rng=np.random.default_rng(seed))
    dt = session.task.spec.dt
    grid, coach = session._grid, session._coach  # the profile reads the learner's internals
    due: list[tuple[float, int, KeyPress]] = []
    # Pressed keys on their way to the session: (arrival, order, press, the frame it carries).
    sent: list[tuple[float, int, KeyPress, int]] = []
    episodes: list[dict[str, Any]] = []
    changes: list[float] = []
    alphas: list[float] = []
    n_pushed = 0
    delays: dict[int, int] = {}
    # Each episode's start state and the weights it started with (the frozen pupil's).
    starts: list[tuple[np.ndarray, np.ndarray]] = []
    shown = session.frame_id
    for k in range(int(round(minutes * 60.0 / dt / speed))):
        now = k * dt
        if session.step == 0 and len(starts) == session.i_episode:
            starts.append((session.state, np.array(session._episode.theta_start)))
        while due and due[0][0] <= now:
            at, order, press = heapq.heappop(due)
            frame_id = press.seen_frame_id if judged_frame else shown
            heapq.heappush(sent, (at + latency_s, order, press, frame_id))
        while sent and sent[0][0] <= now:
            _, _, press, frame_id = heapq.heappop(sent)
            kind = KeyDown if press.action == "down" else KeyUp
            for e in session.handle(kind(press.key, frame_id=frame_id)):
                if isinstance(e, FeedbackLogged) and e.is_applied and e.kind == "down":
                    # Steps from the judged state to the step the credit counts back from.
                    d = e.frame_id - press.seen_frame_id
                    delays[d] = delays.get(d, 0) + 1
        n_before = len(session._pending)
        theta = session.theta if n_before else None
        obs = session.task.observe(session.state[None])
        effects = session.handle(Tick())
        if theta is not None and not any(isinstance(e, EpisodeEnded) for e in effects):
            f = grid(obs)
            du = dot_features(f, (session.theta - theta)[None])[0]
            changes.append(float(np.max(np.abs(du))) / n_before)
            alphas.append(float(np.max(np.abs(dot_features(f, coach.psi)[0].clip(-1, 1)))))
        for e in effects:
            if isinstance(e, PublishState):
                shown = e.frame.frame_id
                for p in live.on_state(message(e.frame), now):
                    n_pushed += 1
                    heapq.heappush(due, (p.at, n_pushed, p))
            elif isinstance(e, EpisodeEnded):
                minute = (k + 1) * dt * speed / 60.0
                episodes.append({"minute": minute, "steps": e.n_steps, "cost": e.cost})
    n_presses = live.n_advice - live.n_dropped
    # The learned policy alone (no presses), judged as the teacher's own cost is (teacher_cost).
    alone = policy_cost(session.task, grid, rbf_teacher(session.theta, session.task))
    return {
        "episodes": episodes,
        "policy_cost": alone,
        **frozen_scores(session, starts[: len(episodes)]),
        "n_presses": n_presses,
        "n_dropped": live.n_dropped,
        "presses_per_s": n_presses / (minutes * 60.0),
        "median_action_change": statistics.median(changes) if changes else None,
        "median_alpha": statistics.median(alphas) if alphas else None,
        "delay_steps": {str(d): n for d, n in sorted(delays.items())},
    }


def frozen_scores(
    session: TeachingSession, starts: list[tuple[np.ndarray, np.ndarray]]
) -> dict[str, Any]:
    """The frozen pupil: each episode's starting weights run alone from its start state.

    A taught episode's cost is scored while the teacher keeps pressing and every press moves
    the weights mid-episode; the frozen cost is what the weights the episode started with do
    without presses from the same start, and the teacher's cost is the teacher's own from that
    start. ``frozen_alone`` is the frozen pupil with the lowest frozen cost judged as the
    teacher's own cost is (:func:`policy_cost`: its mean over the evaluation starts).

    Args:
        session: The session after teaching (its task and feature grid are used).
        starts: Per finished episode, its start state ``(n_state,)`` and starting weights
            ``(n_features, n_action)``.
    """
    if not starts:
        return {"frozen_costs": [], "teacher_costs": [], "frozen_alone": None}
    task, grid = session.task, session._grid
    states = np.stack([s for s, _ in starts])
    thetas = np.stack([t for _, t in starts])
    horizon = session._horizon
    unused = np.random.default_rng(0)  # no teacher, given starts: nothing is drawn
    frozen = run_batch(task, grid, thetas, rng=unused, starts=states, max_steps=horizon).costs
    teacher, _ = load_teacher(task.spec.name)
    own = costs_from(task, RBFGrid.for_task(task.spec), teacher, states, horizon)
    best = rbf_teacher(thetas[int(np.argmin(frozen))], task)
    return {
        "frozen_costs": [float(c) for c in frozen],
        "teacher_costs": [float(c) for c in own],
        "frozen_alone": policy_cost(task, grid, best),
    }


def profile(
    task: str, seeds: list[int], minutes: float, only: str | None = None
) -> list[dict[str, Any]]:
    """Every variant of ``task`` over ``seeds`` (COACH, eta = 0, the human-paced teacher).

    ``only``: just the variants whose name starts with it.
    """
    reference = teacher_cost(task) if task == "pendulum" else None
    rows = []
    for variant in VARIANTS[task]:
        if only is not None and not variant.name.startswith(only):
            continue
        runs = []
        for seed in seeds:
            human = replace(HUMAN, **variant.teacher)
            overrides = dict(variant.session)
            if variant.calibrated:
                est = estimate_delay(np.array(calibration_delays(human, seed)))
                overrides["delay_median"] = est.median_s / variant.speed
                overrides["delay_spread"] = est.spread_s / variant.speed
            elif variant.matched:
                overrides["delay_median"] = human.delay_ms / 1000.0 / variant.speed
                overrides["delay_spread"] = human.jitter_ms / 1000.0 / np.sqrt(3.0) / variant.speed
            else:  # the default window in the scaled teacher's wall-clock time, as live
                for name, value in scaled_window(variant.speed).items():
                    overrides.setdefault(name, value)
            config = SessionConfig(task=task, agent="coach", seed=seed, **overrides)
            timing = scaled(human, variant.speed)
            r = run_virtual(
                config,
                timing,
                minutes,
                seed=seed,
                speed=variant.speed,
                judged_frame=variant.judged_frame,
                latency_s=variant.latency_ms / 1000.0,
            )
            first = next(
                (
                    e["minute"]
                    for e in r["episodes"]
                    if success(task, e["steps"], e["cost"], reference)
                ),
                None,
            )
            best = min(e["cost"] for e in r["episodes"])
            taught = [e["cost"] for e in r["episodes"]]
            runs.append(
                {"seed": seed, "minutes_to_full": first, "best_cost": best, **r,
                 "taught_costs": taught}
            )  # fmt: skip
            del runs[-1]["episodes"]
            print(f"{task} {variant.name} seed {seed}: {first} min, best {best:.0f}", flush=True)
        rows.append(
            {"task": task, "variant": variant.name, "minutes": minutes, "reference": reference,
             "teacher": asdict(replace(HUMAN, **variant.teacher)), "runs": runs}
        )  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> None:
    """Run the profile and store it in the teaching results JSON."""
    p = argparse.ArgumentParser(
        prog="python -m coachlab.bench.teaching_profile",
        description="Profile live teaching on a virtual 50 Hz clock: the live session and the "
        "human-paced simulated teacher without the server, so minutes are simulated minutes and "
        "no machine load enters. Per case: minutes to the first full-length episode, the "
        "learned policy's own cost, presses per second, dropped advice and what one press "
        "does. Render the stored profile with python -m coachlab.bench.teaching_doc.",
    )
    p.add_argument("--seeds", type=int, default=3, help="seeds per case (default 3)")
    p.add_argument("--tasks", default="cartpole,pendulum", help="comma-separated tasks to profile")
    p.add_argument(
        "--merge", action="store_true", help="keep the stored rows of the tasks not profiled now"
    )
    p.add_argument(
        "--only",
        help="profile just the variants whose name starts with this (needs --merge: the other "
        "stored rows are kept, these replaced or added)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("docs/results/teaching.json"),
        help="the teaching results JSON the profile is stored in (under 'profile')",
    )
    args = p.parse_args(argv)
    if args.only is not None and not args.merge:
        p.error("--only needs --merge")
    minutes = {"cartpole": 3.0, "pendulum": 2.0}
    tasks = args.tasks.split(",")
    rows = []
    for task in tasks:
        rows += profile(task, list(range(args.seeds)), minutes.get(task, 3.0), args.only)
    stored = json.loads(args.out.read_text()) if args.out.exists() else {}
    command = f"python -m coachlab.bench.teaching_profile --seeds {args.seeds} --tasks {args.tasks}"
    if args.only is not None:
        command += f" --only {json.dumps(args.only)}"
    commands = [command + (" --merge" if args.merge else "")]
    old = stored.get("profile")
    if args.merge and old is not None:
        if args.only is None:
            kept = [r for r in old["rows"] if r["task"] not in tasks]
            merged = kept + rows
        else:  # the stored rows in their order, these replacing theirs or appended
            fresh = {(r["task"], r["variant"]): r for r in rows}
            kept = [r for r in old["rows"] if (r["task"], r["variant"]) not in fresh]
            merged = [fresh.pop((r["task"], r["variant"]), r) for r in old["rows"]]
            merged += fresh.values()
        # Commands that profiled the kept rows stay on record, in the order they ran (this
        # command once: its earlier run's rows are replaced by this one's).
        earlier = [c for c in old.get("commands", [old["command"]]) if kept and c != commands[0]]
        commands = earlier + commands
        rows = merged
    stored["profile"] = {"command": " and ".join(commands), "commands": commands, "rows": rows}
    args.out.write_text(json.dumps(stored, indent=1))


if __name__ == "__main__":
    main()
