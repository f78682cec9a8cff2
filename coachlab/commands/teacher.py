"""``coachlab teacher``: a simulated teacher (paper eq. 12-13) teaching a live session."""

from __future__ import annotations

import argparse
import sys

from coachlab.cli import UsageError


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the sub-command."""
    p = sub.add_parser(
        "teacher",
        help="teach a live session with a simulated teacher over the websocket",
        description="Connect to a live teaching session (/ws/teach/ID) and send key presses "
        "computed from the paper's simulated teacher (eq. 12-13): with probability epsilon "
        "(x decay per episode) advise h = sign(P_teacher(s) - P(s)), flipped with probability "
        "eta, after a human-like reaction delay. The session is marked as simulated in the log. "
        "With --new TASK it first creates a free session (the server must allow them) and prints "
        "its id. Exit codes: 0 done, 2 bad arguments (also a new session's options the server "
        "refuses), 3 unknown/closed/finished session, 4 connection refused or lost, or a new "
        "session refused (server full).",
        epilog="example:\n  coachlab teacher --url ws://127.0.0.1:8000 --session ID --eta 0.2 "
        "--delay-ms 300 --episodes 10\n"
        "  coachlab teacher --url ws://127.0.0.1:8000 --new pendulum --agent simultaneous "
        "--no-normalised-model --duration 120",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--url", required=True, help="server URL, ws://host:port")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--session", help="live session id")
    which.add_argument(
        "--new",
        metavar="TASK",
        help="create a free session of this task first (POST /api/sessions; its id is printed)",
    )
    made = p.add_argument_group("the new session (with --new)")
    made.add_argument(
        "--agent", choices=("coach", "sequential", "simultaneous"), default="coach", help="agent"
    )
    made.add_argument("--session-seed", type=int, help="the session's seed (default: random)")
    made.add_argument("--max-episodes", type=int, help="the session ends after this many")
    made.add_argument(
        "--normalised-model",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="COACH's normalised human-model step (default: the server's, on); "
        "--no-normalised-model is the paper's Alg. 3 step",
    )
    made.add_argument(
        "--keys-at-seen-state",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="read state-dependent keys in the state of the frame the teacher saw "
        "(default: the server's)",
    )
    p.add_argument("--eta", type=float, default=0.0, help="mistake probability (0)")
    p.add_argument("--epsilon0", type=float, default=0.6, help="initial advice probability")
    p.add_argument("--decay", type=float, default=0.95, help="epsilon factor per episode")
    p.add_argument("--delay-ms", type=float, default=300.0, help="reaction delay [ms] (300)")
    p.add_argument("--jitter-ms", type=float, default=50.0, help="delay jitter +- [ms] (50)")
    p.add_argument("--max-rate", type=float, default=10.0, help="most presses per second (10)")
    p.add_argument("--hold-ms", type=float, default=40.0, help="key hold time [ms] (40)")
    p.add_argument(
        "--teacher", choices=("auto", "rbf", "expert"), default="auto", help="teacher policy"
    )
    p.add_argument("--episodes", type=int, help="stop after this many episodes")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--speed", type=float, help="ask the session to run at 0.25-4x")
    p.add_argument("--seed", type=int, help="seed of the teacher's randomness")
    p.add_argument(
        "--no-mark", action="store_true", help="do not mark the session as simulated (not advised)"
    )
    p.add_argument("--quiet", action="store_true", help="no per-episode lines")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Teach until the episodes, the duration or the session are over."""
    import httpx

    from coachlab.client import ApiError, CoachlabClient, TeacherError, split_url, teach
    from coachlab.teaching.live_teacher import LiveTeacherConfig

    if args.episodes is not None and args.episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {args.episodes}")
    if args.speed is not None and not 0.25 <= args.speed <= 4:
        raise UsageError(f"--speed must be in 0.25...4, got {args.speed}")
    try:
        config = LiveTeacherConfig(
            eta=args.eta,
            epsilon0=args.epsilon0,
            epsilon_decay=args.decay,
            delay_ms=args.delay_ms,
            jitter_ms=min(args.jitter_ms, args.delay_ms),
            max_rate=args.max_rate,
            hold_ms=args.hold_ms,
            teacher=args.teacher,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from exc

    if args.new is None:
        session_id = args.session
    else:
        options = {
            "seed": args.session_seed,
            "max_episodes": args.max_episodes,
            "normalised_model": args.normalised_model,
            "keys_at_seen_state": args.keys_at_seen_state,
        }
        try:
            http, _ = split_url(args.url, "")
            with CoachlabClient(http, timeout=10) as api:
                session_id = api.create_session(
                    args.new, args.agent, **{k: v for k, v in options.items() if v is not None}
                ).session_id
        except ValueError as exc:  # a URL that is not ws(s) or http(s)
            raise UsageError(str(exc)) from exc
        except ApiError as exc:
            print(f"coachlab teacher: cannot create the session: {exc}", file=sys.stderr)
            return 2 if exc.status == 422 else 4
        except httpx.HTTPError as exc:
            print(f"coachlab teacher: cannot reach {http}: {exc}", file=sys.stderr)
            return 4
        print(f"session {session_id}", file=sys.stderr, flush=True)

    def show(msg: dict[str, object]) -> None:
        if not args.quiet:
            print(
                f"episode {msg['episode']}: cost {msg['cost']:.1f}, {msg['steps']} steps, "
                f"{msg['n_feedback']} corrections ({msg['reason']})",
                flush=True,
            )

    try:
        report = teach(
            args.url,
            session_id,
            config,
            episodes=args.episodes,
            duration_s=args.duration,
            speed=args.speed,
            seed=args.seed,
            mark=not args.no_mark,
            on_episode=show,
        )
    except TeacherError as exc:
        print(f"coachlab teacher: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except ValueError as exc:  # e.g. the teacher policy kind is not available for the task
        raise UsageError(str(exc)) from exc
    print(
        f"{len(report.episodes)} episodes ({report.reason}); {report.n_presses} presses, "
        f"{report.n_applied} applied, {report.n_dropped} advice dropped by the rate limit",
        file=sys.stderr,
    )
    return 0
