"""Database setup: an engine for any SQLAlchemy URL, SQLite in WAL mode by default."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, select
from sqlalchemy.orm import Session, sessionmaker

from coachlab.storage.models import SCHEMA_VERSION, Base, SchemaInfo


def sqlite_url(path: str | Path) -> str:
    """The SQLAlchemy URL of an SQLite file (parent folders are created)."""
    p = Path(path).expanduser().resolve()
    p.parent.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{p}"


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    """Per-connection SQLite settings.

    WAL lets readers (API, exports) run while the writer writes. FULL sync makes a commit
    durable when it returns, power loss included (NORMAL in WAL mode may lose the last commits
    on power loss, though not on a process kill): the server tells a participant a key is
    stored after the commit, so the commit must mean it. The writer commits a few batches a
    second, so the fsyncs cost nothing that matters. Foreign keys are off by default in SQLite.
    """
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=FULL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=5000")
    cursor.close()


def open_engine(url: str) -> Engine:
    """Create an engine and the tables (idempotent).

    Args:
        url: Any SQLAlchemy URL; a bare file path is taken as an SQLite file.
    """
    if "://" not in url:
        url = sqlite_url(url)
    kwargs: dict[str, Any] = {}
    is_sqlite = url.startswith("sqlite")
    if is_sqlite:
        kwargs["connect_args"] = {"check_same_thread": False}
    engine = create_engine(url, **kwargs)
    if is_sqlite:
        event.listen(engine, "connect", _sqlite_pragmas)
    Base.metadata.create_all(engine)
    with Session(engine) as db:
        if db.scalar(select(SchemaInfo)) is None:
            db.add(SchemaInfo(id=1, version=SCHEMA_VERSION))
            db.commit()
    return engine


def session_factory(engine: Engine) -> sessionmaker[Session]:
    """ORM session factory bound to ``engine`` (objects stay usable after commit)."""
    return sessionmaker(engine, expire_on_commit=False)
