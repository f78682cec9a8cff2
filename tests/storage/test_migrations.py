"""Alembic migrations: they build exactly the models' schema, and upgrade release 0.1's databases.

``data/release-0.1.sqlite`` is a database as release 0.1 left it (``create_all`` plus the
``schema_info`` row, no revision) with the rows of a real session and study
(``data/make_release_db.py``). The PostgreSQL variants rebuild it in a fresh database of a
throwaway cluster (``pg_url``, tests/conftest.py): its tables as reflected from the file
(types mapped to PostgreSQL's) and its rows.
"""

from __future__ import annotations

import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import BLOB, LargeBinary, MetaData, create_engine, insert, select, text

from coachlab.cli import main as cli
from coachlab.storage.db import (
    SchemaOutOfDate,
    check_schema,
    current_revision,
    head_revision,
    make_engine,
    open_engine,
    schema_state,
    target_metadata,
    upgrade,
)

RELEASE_DB = Path(__file__).parent / "data" / "release-0.1.sqlite"


def _diff(engine) -> list[Any]:
    with engine.connect() as conn:
        context = MigrationContext.configure(conn, opts={"compare_type": True})
        return compare_metadata(context, target_metadata())


def _release_rows() -> dict[str, set[tuple[Any, ...]]]:
    """Every row of the release file, read with the plain sqlite3 module (not SQLAlchemy)."""
    con = sqlite3.connect(RELEASE_DB)
    names = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
    out = {}
    for name in names:
        cols = [r[1] for r in con.execute(f"PRAGMA table_info({name})")]
        out[name] = {
            tuple(zip(cols, row, strict=True)) for row in con.execute(f"SELECT * FROM {name}")
        }
    con.close()
    return out


def _rows(engine, release: dict[str, set[tuple[Any, ...]]]) -> dict[str, set[tuple[Any, ...]]]:
    """The release's rows as found in ``engine``: the release's columns only (later revisions
    add columns), JSON columns re-encoded as SQLite stored them."""
    metadata = MetaData()
    metadata.reflect(engine, only=list(release))
    con = sqlite3.connect(RELEASE_DB)
    out = {}
    with engine.connect() as conn:
        for name in release:
            table = metadata.tables[name]
            cols = [r[1] for r in con.execute(f"PRAGMA table_info({name})")]
            out[name] = {
                tuple(zip(cols, (_plain(v) for v in row), strict=True))
                for row in conn.execute(select(*(table.c[c] for c in cols)))
            }
    con.close()
    return out


def _plain(value: Any) -> Any:
    import json  # noqa: PLC0415

    if isinstance(value, dict | list):
        return json.dumps(value)
    if isinstance(value, bool):
        return int(value)
    return value


def _legacy_on_postgres(url: str) -> None:
    """Rebuild the release file in an empty PostgreSQL database (tables and rows, no revision)."""
    source = create_engine(f"sqlite:///{RELEASE_DB}")
    metadata = MetaData()
    metadata.reflect(source)
    for table in metadata.tables.values():
        for col in table.columns:
            if isinstance(col.type, BLOB):
                col.type = LargeBinary()
    target = create_engine(url)
    metadata.create_all(target)
    with source.connect() as src, target.begin() as dst:
        for table in metadata.sorted_tables:
            rows = [dict(r._mapping) for r in src.execute(select(table))]
            if rows:
                dst.execute(insert(table), rows)
    source.dispose()
    target.dispose()


# --------------------------------------------------------------------------- models == migrations


def test_fresh_sqlite_database_is_built_by_the_migrations_and_matches_the_models(tmp_path):
    engine = open_engine(str(tmp_path / "new.db"))
    assert current_revision(engine) == head_revision()
    assert _diff(engine) == []
    with engine.connect() as conn:  # the version row release 0.1 wrote is still written
        assert conn.execute(text("SELECT id, version FROM schema_info")).all() == [(1, 1)]


def test_fresh_postgres_database_matches_the_models(new_pg_db):
    engine = make_engine(new_pg_db())
    assert schema_state(engine) == "empty"
    upgrade(engine)
    assert schema_state(engine) == "current"
    assert _diff(engine) == []
    engine.dispose()


def test_the_comparison_sees_a_missing_column(tmp_path):
    """The agreement check can fail: drop a column the models have and it is reported."""
    engine = open_engine(str(tmp_path / "new.db"))
    with engine.begin() as conn:
        conn.execute(text("ALTER TABLE teaching_sessions DROP COLUMN condition"))
    diff = _diff(engine)
    assert [(d[0], d[3].name) for d in diff] == [("add_column", "condition")]


# --------------------------------------------------------------------------- release 0.1 upgrades


def test_release_database_is_refused_until_upgraded_with_no_row_lost(tmp_path, capsys):
    db = tmp_path / "study.db"
    shutil.copy(RELEASE_DB, db)
    before = _release_rows()
    assert sum(len(v) for v in before.values()) > 20  # a real session and study
    with pytest.raises(SchemaOutOfDate, match="coachlab db upgrade"):
        open_engine(str(db))
    assert cli(["db", "--db", str(db), "current"]) == 1
    assert "(legacy)" in capsys.readouterr().out
    assert cli(["db", "--db", str(db), "upgrade"]) == 0
    engine = open_engine(str(db))
    assert current_revision(engine) == head_revision()
    assert _diff(engine) == []
    assert _rows(engine, before) == before
    engine.dispose()


def test_release_database_on_postgres_upgrades_with_no_row_lost(new_pg_db):
    url = new_pg_db()
    _legacy_on_postgres(url)
    before = _release_rows()
    engine = make_engine(url)
    assert schema_state(engine) == "legacy"
    with pytest.raises(SchemaOutOfDate, match="coachlab db upgrade"):
        check_schema(engine)
    assert cli(["db", "--db", url, "upgrade"]) == 0
    assert current_revision(engine) == head_revision()
    assert _rows(engine, before) == before
    engine.dispose()


def test_database_from_newer_code_is_refused(tmp_path):
    engine = open_engine(str(tmp_path / "new.db"))
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = 'ffff9999'"))
    assert schema_state(engine) == "ahead"
    with pytest.raises(SchemaOutOfDate, match="newer than this code"):
        check_schema(engine)


def test_serve_refuses_an_out_of_date_database_and_names_the_command(tmp_path):
    db = tmp_path / "study.db"
    shutil.copy(RELEASE_DB, db)
    r = subprocess.run(
        [sys.executable, "-m", "coachlab.cli", "serve", "--db", str(db), "--port", "1"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2
    assert "run: coachlab db upgrade" in r.stderr
    assert "Traceback" not in r.stderr


def test_revision_0002_drops_duplicated_inputs_keeping_the_first(tmp_path):
    engine = make_engine(str(tmp_path / "old.db"))
    upgrade(engine, "0001")
    with engine.begin() as conn:
        conn.execute(text(
            "INSERT INTO teaching_sessions (id, created_at, task, agent, mode, seed, config, "
            "code_version, status, n_episodes) VALUES ('s', 0, 'cartpole', 'coach', 'teach', 1, "
            "'{}', 'v', 'live', 0)"
        ))  # fmt: skip
        for row_id, seq in ((1, 0), (2, 1), (3, 1), (4, 2)):  # id 3 re-logs seq 1
            conn.execute(text(
                "INSERT INTO feedback_events (id, session_id, seq, frame_id, i_episode, step, key, "
                f"kind, h, is_applied) VALUES ({row_id}, 's', {seq}, 0, 0, 0, 'k', 'down', '[]', 1)"
            ))  # fmt: skip
    upgrade(engine)
    with engine.connect() as conn:
        kept = conn.execute(text("SELECT id, seq FROM feedback_events ORDER BY id")).all()
    assert kept == [(1, 0), (2, 1), (4, 2)]
    assert _diff(engine) == []
    engine.dispose()
