"""``coachlab user``: researcher accounts (add, list, remove) and their API tokens.

Works on the database directly (the same default as ``coachlab serve``), so accounts can be made
before the server starts; a running server sees them at once (logins live in the database).
"""

from __future__ import annotations

import argparse
import getpass
import sys
import time

from coachlab.cli import UsageError, add_db_option, database_url


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the sub-command and its actions."""
    p = subparsers.add_parser(
        "user",
        help="manage researcher accounts",
        description="Researcher accounts: an admin sees every study, a researcher only their "
        "own. Passwords are stored as argon2id hashes, API tokens as sha256.",
    )
    add_db_option(p)
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    a = actions.add_parser("add", help="create an account (asks for the password)")
    a.add_argument("username")
    a.add_argument("--role", choices=["researcher", "admin"], default="researcher")
    a.add_argument(
        "--password-stdin", action="store_true", help="read the password from stdin (scripts)"
    )
    actions.add_parser("list", help="list the accounts")
    r = actions.add_parser("remove", help="delete an account, its logins and tokens")
    r.add_argument("username")
    t = actions.add_parser("token", help="make an API token for scripts (printed once)")
    t.add_argument("username")
    t.add_argument("--name", default="script", help="what the token is for")
    p.set_defaults(func=run)


def _password(from_stdin: bool) -> str:
    if from_stdin:
        return sys.stdin.readline().rstrip("\n")
    first = getpass.getpass("password: ")
    if getpass.getpass("again: ") != first:
        raise UsageError("the passwords differ")
    return first


def run(args: argparse.Namespace) -> int:
    """Carry out the chosen action."""
    from coachlab.storage import users  # noqa: PLC0415
    from coachlab.storage.db import open_engine  # noqa: PLC0415

    engine = open_engine(database_url(args.db))
    try:
        if args.action == "add":
            account = users.add_user(
                engine, args.username, _password(args.password_stdin), args.role
            )
            print(f"added {account.role} {account.username}")
        elif args.action == "list":
            rows = users.list_users(engine)
            if not rows:
                print("no accounts (the admin token still works)")
            for account, created, n_tokens in rows:
                when = time.strftime("%Y-%m-%d %H:%M", time.gmtime(created))
                print(f"{account.username:24s} {account.role:10s} {when} UTC  {n_tokens} token(s)")
        elif args.action == "remove":
            users.remove_user(engine, args.username)
            print(f"removed {args.username}")
        elif args.action == "token":
            token = users.new_api_token(engine, args.username, args.name)
            print(token)
            print("send it as 'Authorization: Bearer <token>' (shown only now)", file=sys.stderr)
    except users.UserError as exc:
        raise UsageError(str(exc)) from None
    finally:
        engine.dispose()
    return 0
