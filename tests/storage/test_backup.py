"""``coachlab db dump`` / ``restore``: a study's database round-trips with nothing lost.

The source is release 0.1's database (a real session and study, ``data/release-0.1.sqlite``)
upgraded to the head, plus an experiment with a binary block, so every column type (JSON,
floats, booleans, bytes, nulls) is in it. After the round trip every row of every table is
compared with the source's, and new rows get fresh ids (PostgreSQL's sequences moved on).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from sqlalchemy import select, text
from sqlalchemy.orm import Session

from coachlab.cli import main as cli
from coachlab.storage.db import make_engine, open_engine, target_metadata
from coachlab.storage.experiments import ExperimentBlockRow, ExperimentRow
from coachlab.storage.models import StudyEventRow

RELEASE_DB = Path(__file__).parent / "data" / "release-0.1.sqlite"
BLOB = bytes(range(256)) * 3


def _source(tmp_path: Path) -> str:
    db = tmp_path / "source.db"
    shutil.copy(RELEASE_DB, db)
    assert cli(["db", "--db", str(db), "upgrade"]) == 0
    engine = open_engine(str(db))
    with Session(engine) as s:
        s.add(ExperimentRow(id="e1", created_at=1.5, status="done", spec={"a": [1, 2.25]},
                            spec_key="k", executor="local", code_version="v", total=4,
                            teacher_cost=0.1 + 0.2, summary=None))  # fmt: skip
        s.flush()
        s.add(ExperimentBlockRow(experiment_id="e1", name="b", finished_at=2.0, data=BLOB))
        s.commit()
    engine.dispose()
    return str(db)


def _everything(url: str) -> dict[str, list[tuple]]:
    """Every row of every table, read through the models' column types (JSON parsed, bytes)."""
    engine = make_engine(url)
    out = {}
    with engine.connect() as conn:
        for table in target_metadata().sorted_tables:
            order = list(table.primary_key.columns)
            out[table.name] = [tuple(r) for r in conn.execute(select(table).order_by(*order))]
    engine.dispose()
    return out


def _round_trip(source: str, target: str, tmp_path: Path) -> None:
    dump = tmp_path / "backup.jsonl.gz"
    assert cli(["db", "--db", source, "dump", str(dump)]) == 0
    assert cli(["db", "--db", target, "restore", str(dump)]) == 0
    before, after = _everything(source), _everything(target)
    assert after == before
    assert sum(len(v) for v in before.values()) > 30
    assert after["experiment_blocks"][0][-1] == BLOB
    cost = target_metadata().tables["experiments"].columns.keys().index("teacher_cost")
    assert after["experiments"][0][cost] == 0.1 + 0.2  # exact, not 0.3
    src, dst = make_engine(source), make_engine(target)
    with Session(src) as a, Session(dst) as b:
        # Ids go on after the restored ones.
        study_id = a.scalar(text("SELECT id FROM studies"))
        b.add(StudyEventRow(study_id=study_id, at=3.0, kind="added", detail={}))
        b.commit()
        top = a.scalar(text("SELECT MAX(id) FROM study_events"))
        assert b.scalar(text("SELECT MAX(id) FROM study_events")) == top + 1
    src.dispose()
    dst.dispose()


def test_dump_restore_round_trips_on_sqlite(tmp_path):
    _round_trip(_source(tmp_path), str(tmp_path / "restored.db"), tmp_path)


def test_dump_restore_round_trips_into_postgres(tmp_path, new_pg_db):
    _round_trip(_source(tmp_path), new_pg_db(), tmp_path)


def test_postgres_dump_restores_into_sqlite(tmp_path, new_pg_db):
    middle = new_pg_db()
    dump = tmp_path / "a.jsonl.gz"
    assert cli(["db", "--db", _source(tmp_path), "dump", str(dump)]) == 0
    assert cli(["db", "--db", middle, "restore", str(dump)]) == 0
    _round_trip(middle, str(tmp_path / "back.db"), tmp_path)


def test_restore_refuses_a_database_with_data(tmp_path, capsys):
    source = _source(tmp_path)
    dump = tmp_path / "backup.jsonl.gz"
    assert cli(["db", "--db", source, "dump", str(dump)]) == 0
    assert cli(["db", "--db", source, "restore", str(dump)]) == 2
    assert "empty database" in capsys.readouterr().err


def test_restore_refuses_a_truncated_dump(tmp_path, capsys):
    import gzip  # noqa: PLC0415

    source = _source(tmp_path)
    dump = tmp_path / "backup.jsonl.gz"
    assert cli(["db", "--db", source, "dump", str(dump)]) == 0
    lines = gzip.open(dump, "rt").read().splitlines()
    with gzip.open(dump, "wt") as f:
        f.write("\n".join(lines[:-3]) + "\n")
    assert cli(["db", "--db", str(tmp_path / "r.db"), "restore", str(dump)]) == 2
    assert "truncated" in capsys.readouterr().err


@pytest.mark.parametrize("content", [b"not gzip", b""])
def test_restore_refuses_a_file_that_is_no_dump(tmp_path, capsys, content):
    bad = tmp_path / "bad.gz"
    bad.write_bytes(content)
    assert cli(["db", "--db", str(tmp_path / "r.db"), "restore", str(bad)]) == 2
    assert "not a coachlab dump" in capsys.readouterr().err
