"""The ``coachlab`` command line: one sub-command per module in ``coachlab.commands``."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from coachlab import __version__
from coachlab.errors import UsageError

__all__ = ["UsageError", "add_db_option", "build_parser", "database_url", "main"]

#: Help of every sub-command's ``--db`` (one wording, one resolution: :func:`database_url`).
DB_HELP = "SQLAlchemy URL or SQLite file (default: COACHLAB_DATABASE_URL, else ./data/coachlab.db)"

#: Sub-command name -> module defining ``add_parser(subparsers)`` and ``run(args) -> int``.
COMMANDS: dict[str, str] = {
    "db": "coachlab.commands.db",
    "experiment": "coachlab.commands.experiment",
    "plot": "coachlab.commands.plot",
    "serve": "coachlab.commands.serve",
    "replay": "coachlab.commands.replay",
    "study": "coachlab.commands.study",
    "teacher": "coachlab.commands.teacher",
    "user": "coachlab.commands.user",
    "teachers": "coachlab.commands.teachers",
    "report": "coachlab.commands.report",
}


def add_db_option(parser: argparse.ArgumentParser, *, default: object = None) -> None:
    """Add the ``--db`` option every database command shares (read it with :func:`database_url`).

    Args:
        parser: The (sub-)parser to add it to.
        default: ``None``, or ``argparse.SUPPRESS`` for a sub-parser whose ``--db`` must not
            overwrite one given before the action.
    """
    parser.add_argument("--db", default=default, help=DB_HELP)


def database_url(db: str | None) -> str:
    """The database a command works on: ``--db`` (a URL, or an SQLite file), else the server's.

    The server's is ``COACHLAB_DATABASE_URL``, else ``./data/coachlab.db`` in the data folder
    (:class:`coachlab.server.settings.Settings`), the same as ``coachlab serve`` uses.
    """
    from coachlab.server.settings import Settings  # noqa: PLC0415 - the CLI starts lazily
    from coachlab.storage.db import sqlite_url  # noqa: PLC0415

    if db is not None:
        return db if "://" in db else sqlite_url(db)
    return Settings().resolved_database_url()


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every available sub-command."""
    parser = argparse.ArgumentParser(
        prog="coachlab",
        description="Teach simulated robots by corrective feedback (COACH, policy search, "
        "COACH+PS hybrids): live in the browser, or headless with simulated teachers.",
    )
    parser.add_argument("--version", action="version", version=f"coachlab {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in COMMANDS.values():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue  # command not part of this build
            raise
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``coachlab`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args))
    except UsageError as exc:
        print(f"coachlab {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"coachlab {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
