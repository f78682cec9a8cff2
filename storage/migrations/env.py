"""Alembic environment of coachlab's schema (run by :mod:`coachlab.storage.db`, not by hand).

The connection comes from ``config.attributes["connection"]`` (set by
:func:`coachlab.storage.db.upgrade`); a ``sqlalchemy.url`` main option works too, so the stock
``alembic`` command can be pointed at this folder. SQLite gets batch mode (it cannot ALTER most
things in place); ``compare_type`` makes autogenerate notice changed column types.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy import Connection, engine_from_config, pool

from coachlab.storage.db import target_metadata

config = context.config


def _run(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata(),
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    """Run the migrations on the given connection (or one made from ``sqlalchemy.url``)."""
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    engine = engine_from_config(
        config.get_section(config.config_ini_section, {}),
        prefix="sqlalchemy.",
        poolclass=pool.NullPool,
    )
    with engine.connect() as conn:
        _run(conn)


if context.is_offline_mode():
    raise SystemExit("coachlab migrations run online only (give a database URL)")
run_migrations_online()
