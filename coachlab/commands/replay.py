"""``coachlab replay SESSION_ID``: re-run a logged session and check it reproduces its costs."""

from __future__ import annotations

import argparse
import math

from coachlab import __version__
from coachlab.cli import UsageError, add_db_option, database_url


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the sub-command."""
    p = subparsers.add_parser(
        "replay",
        help="re-run a logged teaching session and check its episode costs",
        description="Re-run a logged session deterministically from its seed and its logged "
        "key and control events, and compare the episode costs with the logged ones.",
    )
    p.add_argument("session_id", help="id of the logged session")
    add_db_option(p)
    p.add_argument(
        "--rtol", type=float, default=1e-9, help="relative tolerance on each cost (1e-9)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Replay and print one line per episode; exit 0 if every cost matches, else 1."""
    from coachlab.storage.db import open_engine  # noqa: PLC0415
    from coachlab.storage.recorder import load_session  # noqa: PLC0415
    from coachlab.teaching.session import replay  # noqa: PLC0415

    url = database_url(args.db)
    engine = open_engine(url)
    try:
        logged = load_session(engine, args.session_id)
    finally:
        engine.dispose()
    if logged is None:
        raise UsageError(f"no session {args.session_id!r} in {url}")
    if not logged.episodes:
        print(f"session {logged.session_id}: no finished episodes to check")
        return 0
    result = replay(logged.config, logged.inputs, len(logged.episodes))
    n_bad = 0
    print(
        f"session {logged.session_id}: {logged.config.task} / {logged.config.agent}, seed "
        f"{logged.config.seed}, {len(logged.inputs)} inputs, {len(logged.episodes)} episodes, "
        f"recorded with coachlab {logged.meta.get('code_version')}"
    )
    print(f"{'episode':>7} {'logged':>14} {'replayed':>14}  ok")
    for (i_episode, cost, _), again in zip(logged.episodes, result.costs, strict=False):
        ok = math.isclose(cost, again, rel_tol=args.rtol, abs_tol=args.rtol)
        n_bad += not ok
        print(f"{i_episode:>7} {cost:>14.6f} {again:>14.6f}  {'yes' if ok else 'NO'}")
    missing = len(logged.episodes) - len(result.costs)
    if missing:
        print(f"replay ended {missing} episodes early")
        n_bad += missing
    print("reproduced" if n_bad == 0 else f"{n_bad} episodes differ")
    recorded = logged.meta.get("code_version")
    if n_bad and recorded != __version__:
        print(
            f"the session was recorded with coachlab {recorded} and replayed with {__version__}: "
            "CHANGELOG.md lists the changes that alter what a seed and the same inputs give; "
            f"replay it with coachlab {recorded}, the version that recorded it"
        )
    return 0 if n_bad == 0 else 1
