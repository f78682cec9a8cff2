"""Portable backups: every row of every coachlab table to one gzip'd JSON-lines file, and back.

A dump is database-neutral (dump SQLite, restore into PostgreSQL or the other way round) and
exact: floats are written with ``repr`` (JSON round-trips IEEE doubles), JSON columns as JSON,
binary columns as base64. Layout, one JSON object per line::

    {"format": "coachlab-dump", "version": 1, "revision": "0001", "tables": {"studies": 3, ...}}
    {"table": "studies", "row": {...}}
    ...

:func:`restore` needs an empty database: it migrates it to the dump's revision, inserts the rows
parents first, moves PostgreSQL's id sequences past the restored ids, then migrates to the
code's head. For PostgreSQL, ``pg_dump -Fc`` / ``pg_restore`` is the other documented way
(docs/deploy.md); this one is what the tests round-trip on both databases.
"""

from __future__ import annotations

import base64
import gzip
import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from sqlalchemy import Connection, Engine, LargeBinary, Table, func, insert, select, text

from coachlab.storage.db import (
    VERSION_TABLE,
    current_revision,
    head_revision,
    schema_state,
    target_metadata,
    upgrade,
)

FORMAT = "coachlab-dump"
FORMAT_VERSION = 1
#: Rows per INSERT on restore.
BATCH = 500


class BackupError(RuntimeError):
    """A dump cannot be written or restored (message says why)."""


def _tables() -> list[Table]:
    return [t for t in target_metadata().sorted_tables if t.name != VERSION_TABLE]


def _encode(table: Table, row: dict[str, Any]) -> dict[str, Any]:
    out = dict(row)
    for col in table.columns:
        if isinstance(col.type, LargeBinary) and out.get(col.name) is not None:
            out[col.name] = base64.b64encode(out[col.name]).decode("ascii")
    return out


def _decode(table: Table, row: dict[str, Any]) -> dict[str, Any]:
    out = dict(row)
    for col in table.columns:
        if isinstance(col.type, LargeBinary) and out.get(col.name) is not None:
            out[col.name] = base64.b64decode(out[col.name])
    return out


def dump(engine: Engine, path: str | Path) -> dict[str, int]:
    """Write every row to ``path`` (gzip'd JSON lines) in one read transaction.

    Returns:
        Rows written per table.

    Raises:
        BackupError: The database is not at this code's schema revision.
    """
    if schema_state(engine) != "current":
        raise BackupError(
            f"the database is at revision {current_revision(engine)}, not {head_revision()}: "
            "dump it with the coachlab version that made it, or upgrade it first"
        )
    tables = _tables()
    counts: dict[str, int] = {}
    with engine.connect() as conn, conn.begin():  # one snapshot of every table
        for table in tables:
            counts[table.name] = int(
                conn.execute(select(func.count()).select_from(table)).scalar_one()
            )
        header = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "revision": head_revision(),
            "tables": counts,
        }
        with gzip.open(path, "wt", encoding="utf-8") as f:
            f.write(json.dumps(header) + "\n")
            for table in tables:
                order = list(table.primary_key.columns)
                for row in conn.execute(select(table).order_by(*order)).mappings():
                    line = {"table": table.name, "row": _encode(table, dict(row))}
                    f.write(json.dumps(line, separators=(",", ":")) + "\n")
    return counts


def _read(path: str | Path) -> tuple[dict[str, Any], Iterator[dict[str, Any]]]:
    f = gzip.open(path, "rt", encoding="utf-8")
    try:
        header = json.loads(f.readline())
    except (OSError, json.JSONDecodeError) as exc:
        f.close()
        raise BackupError(f"{path} is not a coachlab dump: {exc}") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        f.close()
        raise BackupError(f"{path} is not a coachlab dump")

    def lines() -> Iterator[dict[str, Any]]:
        with f:
            for line in f:
                yield json.loads(line)

    return header, lines()


def _advance_sequences(conn: Connection, tables: Iterable[Table], counts: dict[str, int]) -> None:
    """Move each PostgreSQL id sequence past the restored ids (explicit ids do not advance it)."""
    for table in tables:
        pk = list(table.primary_key.columns)
        if len(pk) != 1 or not counts.get(table.name):
            continue
        sequence = conn.execute(
            text("SELECT pg_get_serial_sequence(:t, :c)"), {"t": table.name, "c": pk[0].name}
        ).scalar()
        if sequence is not None:
            top = conn.execute(select(func.max(pk[0]))).scalar()
            conn.execute(text("SELECT setval(:s, :v)"), {"s": sequence, "v": top})


def restore(engine: Engine, path: str | Path) -> dict[str, int]:
    """Load a dump into an empty database, then migrate it to the code's head.

    Returns:
        Rows restored per table.

    Raises:
        BackupError: The file is no dump, the database is not empty, or rows are missing.
    """
    header, lines = _read(path)
    if schema_state(engine) != "empty":
        raise BackupError("restore needs an empty database (a new SQLite file or PostgreSQL db)")
    upgrade(engine, header["revision"])
    tables = {t.name: t for t in _tables()}
    counts = dict.fromkeys(header["tables"], 0)
    with engine.begin() as conn:
        if conn.dialect.name == "sqlite":
            conn.execute(text("PRAGMA defer_foreign_keys=ON"))
        # The schema's own row (schema_info) is made by the migration; the dump's replaces it.
        for name in header["tables"]:
            if name in tables and header["tables"][name]:
                conn.execute(tables[name].delete())
        batch: list[dict[str, Any]] = []
        current: Table | None = None
        for line in lines:
            table = tables.get(line["table"])
            if table is None:
                raise BackupError(f"the dump has an unknown table {line['table']!r}")
            if table is not current and batch and current is not None:
                conn.execute(insert(current), batch)
                batch = []
            current = table
            batch.append(_decode(table, line["row"]))
            counts[table.name] += 1
            if len(batch) >= BATCH:
                conn.execute(insert(table), batch)
                batch = []
        if batch and current is not None:
            conn.execute(insert(current), batch)
        if counts != header["tables"]:
            raise BackupError(f"the dump is truncated: header {header['tables']}, read {counts}")
        if conn.dialect.name == "postgresql":
            _advance_sequences(conn, tables.values(), counts)
    upgrade(engine)
    return counts
