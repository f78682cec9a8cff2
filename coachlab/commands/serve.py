"""``coachlab serve``: run the web server (teach page, websocket, REST) with uvicorn."""

from __future__ import annotations

import argparse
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


def run(args: argparse.Namespace) -> int:
    """Build the settings, print the URL and serve until interrupted."""
    import uvicorn  # noqa: PLC0415 - keep `coachlab --help` fast
    from pydantic import ValidationError  # noqa: PLC0415

    from coachlab.server.app import create_app  # noqa: PLC0415
    from coachlab.server.settings import Settings  # noqa: PLC0415

    overrides: dict[str, object] = {}
    if args.host is not None:
        overrides["host"] = args.host
    if args.port is not None:
        if not 0 < args.port < 65536:
            raise UsageError(f"--port must be 1..65535, got {args.port}")
        overrides["port"] = args.port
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
    uvicorn.run(
        app,
        host=settings.host,
        port=settings.port,
        log_level=args.log_level,
        ws_max_size=max(65536, settings.max_message_bytes * 4),
        # No permessage-deflate: compressing every 50 Hz state frame cost the tick loop as much
        # as sending it (profile in docs/performance.md); the frames are < 1 kB.
        ws_per_message_deflate=False,
        timeout_graceful_shutdown=5,
        proxy_headers=True,
        forwarded_allow_ips=settings.forwarded_allow_ips,
    )
    return 0
