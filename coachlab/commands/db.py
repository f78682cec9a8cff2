"""``coachlab db``: the database's schema revision, migrations, backups.

- ``coachlab db wait``: wait until the database accepts connections (a container's start);
- ``coachlab db current``: the database's revision and the code's (exit 1 when they differ);
- ``coachlab db upgrade``: migrate to the code's head (also a database made by release 0.1);
- ``coachlab db dump FILE`` / ``coachlab db restore FILE``: every row to a portable file and back
  into an empty database (SQLite or PostgreSQL, either way round);
- ``coachlab db revision -m MESSAGE``: (developers) write a new migration from the difference
  between the models and a database at the head (autogenerate; review it before committing).

The database is ``--db`` or, as for ``coachlab serve``, ``COACHLAB_DATABASE_URL`` /
``./data/coachlab.db``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

from coachlab.cli import UsageError, add_db_option, database_url


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the sub-command and its actions."""
    p = subparsers.add_parser(
        "db",
        help="schema migrations and backups",
        description="Show and upgrade the database's schema revision (Alembic), dump and "
        "restore its rows. See docs/deploy.md.",
    )
    add_db_option(p)
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    w = actions.add_parser("wait", help="wait until the database accepts connections")
    w.add_argument("--timeout", type=float, default=60.0, help="give up after this long [s]")
    actions.add_parser("current", help="print the database's and the code's schema revision")
    u = actions.add_parser("upgrade", help="migrate the database to the code's schema")
    u.add_argument("--revision", default="head", help="target revision (head)")
    d = actions.add_parser("dump", help="write every row to FILE (gzip'd JSON lines)")
    d.add_argument("file", type=Path)
    r = actions.add_parser("restore", help="load FILE into an empty database")
    r.add_argument("file", type=Path)
    v = actions.add_parser("revision", help="(developers) autogenerate a new migration")
    v.add_argument("-m", "--message", required=True, help="what the migration changes")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:  # noqa: C901 - one branch per action
    """Carry out one action; returns the exit code."""
    from coachlab.storage import backup  # noqa: PLC0415
    from coachlab.storage.db import (  # noqa: PLC0415
        current_revision,
        head_revision,
        make_engine,
        schema_state,
        upgrade,
    )

    engine = make_engine(database_url(args.db))
    shown = engine.url.render_as_string(hide_password=True)
    try:
        if args.action == "wait":
            return _wait(engine, args.timeout)
        if args.action == "current":
            state = schema_state(engine)
            print(f"database {shown}")
            print(f"  revision: {current_revision(engine) or '(none)'} ({state})")
            print(f"  code needs: {head_revision()}")
            return 0 if state == "current" else 1
        if args.action == "upgrade":
            before = current_revision(engine) or "(none)"
            upgrade(engine, args.revision)
            print(f"database {shown}: {before} -> {current_revision(engine)}")
            return 0
        if args.action == "dump":
            counts = backup.dump(engine, args.file)
            print(f"wrote {sum(counts.values())} rows of {len(counts)} tables to {args.file}")
            return 0
        if args.action == "restore":
            if not args.file.is_file():
                raise UsageError(f"no such file: {args.file}")
            counts = backup.restore(engine, args.file)
            print(f"restored {sum(counts.values())} rows of {len(counts)} tables into {shown}")
            return 0
        return _revision(args.message)
    except backup.BackupError as exc:
        raise UsageError(str(exc)) from exc
    finally:
        engine.dispose()


def _wait(engine: Any, timeout: float) -> int:
    """Try to connect every half second until it works (0) or ``timeout`` passed (1)."""
    from sqlalchemy import text  # noqa: PLC0415
    from sqlalchemy.exc import OperationalError  # noqa: PLC0415

    deadline = time.monotonic() + timeout
    while True:
        try:
            with engine.connect() as conn:
                conn.execute(text("SELECT 1"))
            return 0
        except OperationalError as exc:
            if time.monotonic() > deadline:
                print(f"coachlab db wait: no database after {timeout:g} s: {exc.orig}")
                return 1
            time.sleep(0.5)


def _revision(message: str) -> int:
    """Autogenerate a migration against a scratch SQLite database at the head."""
    from alembic import command  # noqa: PLC0415
    from alembic.script import ScriptDirectory  # noqa: PLC0415

    from coachlab.storage.db import alembic_config, make_engine, upgrade  # noqa: PLC0415

    with tempfile.TemporaryDirectory() as tmp:
        scratch = make_engine(str(Path(tmp) / "scratch.db"))
        upgrade(scratch)
        with scratch.begin() as conn:
            config = alembic_config(conn)
            n_revisions = len(list(ScriptDirectory.from_config(config).walk_revisions()))
            command.revision(
                config, message=message, autogenerate=True, rev_id=f"{n_revisions + 1:04d}"
            )
        scratch.dispose()
    return 0
