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
one and the credit window (defined in simulated steps) sees the same delays. "Minutes" are
simulated minutes = wall minutes x S. What is not scaled: the server's own latency (a tick, the
websocket round trip), which at S = 4 counts four times as much in simulated time as at S = 1, so
a speed-4 run is slightly pessimistic for the teacher.

``python -m coachlab.bench.teaching [--speed 4] [--minutes 5] [--seeds 5] [--quick] [--merge]
[--out docs/results/teaching.json]``; the results go under ``"live"`` -> the task list in the
JSON, and ``python -m coachlab.bench.teaching_doc`` puts them into docs/reproduction.md. With
``--merge`` the sessions of other (task, agent, eta, seed) cases already stored under the same
task list are kept and the summary covers them all, so a benchmark can be measured in short
runs (each command is recorded).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from coachlab.client import CoachlabClient, teach
from coachlab.server.runner import ServerThread
from coachlab.server.settings import Settings
from coachlab.sims.registry import make
from coachlab.teaching.live_teacher import LiveTeacherConfig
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


def scaled(config: LiveTeacherConfig, speed: float) -> LiveTeacherConfig:
    """The teacher's wall-clock timing at session speed ``speed`` (human pace in sim time)."""
    return replace(
        config,
        delay_ms=config.delay_ms / speed,
        jitter_ms=config.jitter_ms / speed,
        hold_ms=config.hold_ms / speed,
        max_rate=config.max_rate * speed,
    )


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
    with CoachlabClient(server.url) as api:
        sid = api.create_session(case.task, case.agent, seed=case.seed).session_id
    episodes: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    def on_episode(msg: dict[str, Any]) -> None:
        minute = (time.perf_counter() - t0) * speed / 60.0
        episodes.append({"minute": minute, "steps": int(msg["steps"]), "cost": float(msg["cost"])})

    config = scaled(replace(HUMAN, eta=case.eta), speed)
    report = teach(
        server.ws_url,
        sid,
        config,
        duration_s=minutes * 60.0 / speed,
        speed=speed,
        seed=case.seed,
        on_episode=on_episode,
    )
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
    }


def summarise(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Median minutes to a full-length episode per (task, agent, eta); unreached counts as inf."""
    groups: dict[tuple[str, str, float], list[float]] = {}
    for r in results:
        m = r["minutes_to_full"]
        groups.setdefault((r["task"], r["agent"], r["eta"]), []).append(
            float("inf") if m is None else m
        )
    out = []
    for (task, agent, eta), mins in sorted(groups.items()):
        med = statistics.median(mins)
        out.append(
            {
                "task": task,
                "agent": agent,
                "eta": eta,
                "n_seeds": len(mins),
                "reached": sum(m != float("inf") for m in mins),
                "median_minutes": None if med == float("inf") else med,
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


def _case_key(r: dict[str, Any]) -> tuple[str, str, float, int]:
    return (r["task"], r["agent"], r["eta"], r["seed"])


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
            ax.plot(xs, ys, lw=0.8, label=f"{r['agent']} eta={r['eta']:g} seed {r['seed']}")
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
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if args.quick:
        tasks, agents, etas, seeds, args.minutes = ["cartpole"], ["coach"], [0.0], [0], 0.25
    cases = [Case(t, a, e, s) for t in tasks for a in agents for e in etas for s in seeds]
    refs = {t: (teacher_cost(t) if t == "pendulum" else None) for t in tasks}
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(port=0, data_dir=Path(tmp), viser=False, sample_every=25)
        with ServerThread(settings) as server:
            results = []
            for case in cases:
                r = run_case(server, case, args.minutes, args.speed, refs[case.task])
                print(
                    f"{case.task} {case.agent} eta={case.eta:g} seed={case.seed}: "
                    f"{len(r['episodes'])} episodes, longest "
                    f"{max((e['steps'] for e in r['episodes']), default=0)} steps, "
                    f"minutes to full: {r['minutes_to_full']}",
                    flush=True,
                )
                results.append(r)
    command = (
        "python -m coachlab.bench.teaching "
        f"--speed {args.speed:g} --minutes {args.minutes:g} --seeds {len(seeds)} "
        + (f"--first-seed {seeds[0]} " if seeds and seeds[0] else "")
        + f"--tasks {','.join(tasks)} --agents {','.join(agents)} "
        f"--etas {','.join(f'{e:g}' for e in etas)}" + (" --merge" if args.merge else "")
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    stored = json.loads(args.out.read_text()) if args.out.exists() else {}
    key = ",".join(tasks)
    before = stored.get("live", {}).get(key) if args.merge else None
    if before is not None and (
        before["speed"] != args.speed or before["teacher"] != HUMAN.__dict__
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
    plot(sessions, args.out.with_name(f"{args.out.stem}_{'_'.join(tasks)}.png"))
    for row in out["summary"]:
        print(json.dumps(row))
    return out


if __name__ == "__main__":
    main()
