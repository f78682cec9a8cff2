"""``coachlab serve``: run the web server (teach page, websocket, REST) with uvicorn."""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
from pathlib import Path

from coachlab.cli import UsageError, add_db_option, database_url


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the sub-command."""
    p = subparsers.add_parser(
        "serve",
        help="serve the teach page and API",
        description="Serve the live teaching page, its websocket and the REST API. Settings not "
        "given here come from COACHLAB_* environment variables.",
    )
    p.add_argument("--host", default=None, help="interface (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="HTTP port (default 8000)")
    p.add_argument(
        "--fd",
        type=int,
        default=None,
        help="serve on this inherited, bound TCP socket instead of --host/--port (a parent that "
        "bound the port keeps it: no other process can take it in between)",
    )
    add_db_option(p)
    p.add_argument("--data-dir", type=Path, default=None, help="data folder (default ./data)")
    p.add_argument("--no-viser", action="store_true", help="no 3-D view (2-D canvas only)")
    p.add_argument(
        "--free-sessions",
        choices=["local", "on", "token", "off"],
        default=None,
        help="who may start sessions outside a study: local (default: this machine; others "
        "need a researcher login), on (anyone), token (researchers), off",
    )
    p.add_argument("--public-url", default=None, help="address participants use (for links)")
    p.add_argument(
        "--root-path", default=None, help="public path prefix behind a proxy (e.g. /coachlab)"
    )
    p.add_argument("--log-level", default="info", help="uvicorn log level")
    p.set_defaults(func=run)


def check_database(url: str) -> None:
    """Refuse to serve a database whose schema is not the code's (an empty one is built).

    Raises:
        UsageError: With the command to run (``coachlab db upgrade``).
    """
    from coachlab.storage.db import SchemaOutOfDate, open_engine  # noqa: PLC0415

    try:
        open_engine(url).dispose()
    except SchemaOutOfDate as exc:
        raise UsageError(str(exc)) from exc


def socket_address(fd: int) -> tuple[str, int]:
    """Host and port a TCP socket, given by its file descriptor, is bound to.

    Raises:
        UsageError: When ``fd`` is not an open, bound TCP socket.
    """
    try:
        with socket.socket(fileno=os.dup(fd)) as sock:  # a copy: uvicorn serves the original
            if sock.type != socket.SOCK_STREAM or sock.family not in (
                socket.AF_INET,
                socket.AF_INET6,
            ):
                raise UsageError(f"--fd {fd} is not a TCP socket")
            host, port = sock.getsockname()[:2]
    except OSError as exc:
        raise UsageError(f"--fd {fd} is not an open socket ({exc.strerror})") from None
    if port == 0:
        raise UsageError(f"--fd {fd} is not bound to a port")
    return str(host), int(port)


def run(args: argparse.Namespace) -> int:
    """Build the settings, print the URL and serve until interrupted."""
    import uvicorn  # noqa: PLC0415 - keep `coachlab --help` fast
    from pydantic import ValidationError  # noqa: PLC0415

    from coachlab.server.app import create_app  # noqa: PLC0415
    from coachlab.server.runner import uvicorn_config  # noqa: PLC0415
    from coachlab.server.settings import Settings  # noqa: PLC0415

    overrides: dict[str, object] = {}
    if args.host is not None:
        overrides["host"] = args.host
    if args.port is not None:
        if not 0 < args.port < 65536:
            raise UsageError(f"--port must be 1..65535, got {args.port}")
        overrides["port"] = args.port
    if args.fd is not None:
        overrides["host"], overrides["port"] = socket_address(args.fd)
    if args.data_dir is not None:
        overrides["data_dir"] = args.data_dir
    if args.db is not None:
        overrides["database_url"] = database_url(args.db)
    if args.root_path is not None:
        overrides["root_path"] = args.root_path
    if args.no_viser:
        overrides["viser"] = False
    if args.free_sessions is not None:
        overrides["free_sessions"] = args.free_sessions
    if args.public_url is not None:
        overrides["public_url"] = args.public_url
    try:
        settings = Settings(**overrides)  # type: ignore[arg-type]
    except ValidationError as exc:  # e.g. production without a secret (never echo the input)
        raise UsageError("; ".join(e["msg"] for e in exc.errors(include_input=False))) from None
    check_database(settings.resolved_database_url())
    app = create_app(settings)
    shown = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
    database = settings.resolved_database_url()
    print(
        f"coachlab: open http://{shown}:{settings.port}{settings.root_path}/  "
        f"(database {database})",
        flush=True,
    )
    config = uvicorn_config(app, settings, log_level=args.log_level, timeout_graceful_shutdown=5)
    server = uvicorn.Server(config)
    # An inherited socket is handed over as the TCP socket it is: uvicorn's own fd= option
    # opens it as a Unix socket, and asyncio sets TCP_NODELAY on TCP sockets only.
    sockets = None if args.fd is None else [socket.socket(fileno=args.fd)]
    with contextlib.suppress(KeyboardInterrupt):
        server.run(sockets=sockets)
    if not server.started:
        return 3  # uvicorn's exit status for a failed start (uvicorn.main.STARTUP_FAILURE)
    return 0
