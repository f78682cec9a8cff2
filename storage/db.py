"""Database setup: engines for any SQLAlchemy URL (SQLite in WAL mode by default) and migrations.

The schema is owned by Alembic migrations (``storage/migrations``, shipped with the package).
:func:`open_engine` checks the database's revision against the code's head: a brand-new, empty
database is upgraded at once (so ``make run`` and the tests just work), one at the head is used
as is, and any other (an older revision, or a database made by release 0.1's ``create_all``,
which has tables but no revision) is refused with :class:`SchemaOutOfDate`, whose message names
the command to run (``coachlab db upgrade``). Upgrading an existing database is never implicit:
it is the moment to take a backup (``coachlab db dump``).
"""

from __future__ import annotations

import functools
import importlib
from pathlib import Path
from typing import Any, Literal

from sqlalchemy import Connection, Engine, MetaData, create_engine, event, inspect
from sqlalchemy.orm import Session, sessionmaker

from coachlab.storage.models import Base

#: Folder of the Alembic environment (env.py, versions/).
MIGRATIONS_DIR = Path(__file__).parent / "migrations"
#: Modules whose tables belong to the schema (imported so their models join ``Base.metadata``).
MODEL_MODULES = ("coachlab.storage.models", "coachlab.storage.experiments")
#: Alembic's own bookkeeping table (one row: the revision the database is at).
VERSION_TABLE = "alembic_version"

SchemaState = Literal["empty", "legacy", "behind", "current", "ahead"]


class SchemaOutOfDate(RuntimeError):
    """The database's schema is not the one this code needs; the message says what to run."""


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


def make_engine(url: str) -> Engine:
    """An engine for ``url`` with coachlab's connection settings; the schema is not touched.

    Args:
        url: Any SQLAlchemy URL; a bare file path is taken as an SQLite file.
    """
    if "://" not in url:
        url = sqlite_url(url)
    kwargs: dict[str, Any] = {}
    is_sqlite = url.startswith("sqlite")
    if is_sqlite:
        kwargs["connect_args"] = {"check_same_thread": False}
    else:  # a server restart leaves dead pooled connections: test each before use
        kwargs["pool_pre_ping"] = True
    engine = create_engine(url, **kwargs)
    if is_sqlite:
        event.listen(engine, "connect", _sqlite_pragmas)
    return engine


def target_metadata() -> MetaData:
    """The metadata of every coachlab table (what the migrations must produce)."""
    for name in MODEL_MODULES:
        importlib.import_module(name)
    return Base.metadata


def alembic_config(connection: Connection | None = None) -> Any:
    """An Alembic ``Config`` for the packaged migrations, bound to ``connection`` if given."""
    from alembic.config import Config  # noqa: PLC0415 - only needed when migrating

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    if connection is not None:
        config.attributes["connection"] = connection
    return config


@functools.cache
def head_revision() -> str:
    """The newest revision of the packaged migrations (what this code needs)."""
    from alembic.script import ScriptDirectory  # noqa: PLC0415

    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if head is None:
        raise RuntimeError(f"no migrations in {MIGRATIONS_DIR}")
    return head


def current_revision(engine: Engine) -> str | None:
    """The revision stored in the database (None: no ``alembic_version`` table or row)."""
    from alembic.runtime.migration import MigrationContext  # noqa: PLC0415

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def schema_state(engine: Engine) -> SchemaState:
    """Where the database stands against the code's head revision.

    Returns:
        ``empty`` (no tables at all), ``legacy`` (tables but no revision: made by release 0.1's
        ``create_all``), ``behind`` (an older revision), ``current`` or ``ahead`` (a revision this
        code does not know: made by newer code).
    """
    from alembic.script import ScriptDirectory  # noqa: PLC0415

    tables = set(inspect(engine).get_table_names())
    revision = current_revision(engine)
    if revision is None:
        return "legacy" if tables - {VERSION_TABLE} else "empty"
    if revision == head_revision():
        return "current"
    script = ScriptDirectory.from_config(alembic_config())
    known = {rev.revision for rev in script.walk_revisions()}
    return "behind" if revision in known else "ahead"


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Run the migrations up to ``revision`` (one transaction on PostgreSQL)."""
    from alembic import command  # noqa: PLC0415

    with engine.begin() as conn:
        command.upgrade(alembic_config(conn), revision)


def check_schema(engine: Engine, *, create: bool = True) -> None:
    """Make sure the schema is the code's: upgrade an empty database, refuse any other mismatch.

    Args:
        engine: The database.
        create: Upgrade a brand-new empty database to the head (else refuse it too).

    Raises:
        SchemaOutOfDate: The database needs ``coachlab db upgrade`` (or newer code).
    """
    state = schema_state(engine)
    if state == "current":
        return
    if state == "empty" and create:
        upgrade(engine)
        return
    shown = engine.url.render_as_string(hide_password=True)
    if state == "ahead":
        raise SchemaOutOfDate(
            f"database {shown} is at revision {current_revision(engine)}, newer than this "
            f"code's {head_revision()}: run the coachlab version that made it"
        )
    where = {
        "empty": "is empty",
        "legacy": "was made by coachlab 0.1 (no schema revision)",
        "behind": f"is at schema revision {current_revision(engine)}",
    }[state]
    raise SchemaOutOfDate(
        f"database {shown} {where}; this code needs revision {head_revision()}. Back it up "
        f"(copy the SQLite file, or pg_dump), then run: coachlab db upgrade --db URL"
    )


def open_engine(url: str, *, create: bool = True) -> Engine:
    """An engine whose schema is the code's (see :func:`check_schema`).

    Args:
        url: Any SQLAlchemy URL; a bare file path is taken as an SQLite file.
        create: Build the schema in a brand-new empty database.

    Raises:
        SchemaOutOfDate: The database needs ``coachlab db upgrade`` first.
    """
    engine = make_engine(url)
    try:
        check_schema(engine, create=create)
    except BaseException:
        engine.dispose()
        raise
    return engine


def session_factory(engine: Engine) -> sessionmaker[Session]:
    """ORM session factory bound to ``engine`` (objects stay usable after commit)."""
    return sessionmaker(engine, expire_on_commit=False)
