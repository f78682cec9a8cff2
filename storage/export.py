"""Study and session exports: a zip with one CSV and one JSONL file per table and a manifest.

``manifest.json`` records what a reader needs to trust and reuse the data: the study definition,
the schema and code versions, every seed (study, participants, sessions), the export time, the
row count and sha256 of every file, and the withdrawals and deletions (who, when; not their data).
CSV cells holding lists or objects (theta, state, h, orders) are JSON text; JSONL keeps them as
JSON. Tables are streamed row by row into the zip, so memory stays flat for large studies.
"""

from __future__ import annotations

import csv
import datetime as dt
import hashlib
import io
import json
import shutil
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from typing import IO, Any

from sqlalchemy import Engine, Select, select
from sqlalchemy.orm import Session

from coachlab import __version__
from coachlab.storage.experiments import SimulatedTeacherRow
from coachlab.storage.models import (
    SCHEMA_VERSION,
    Base,
    ControlEventRow,
    EpisodeRow,
    FeedbackEventRow,
    ParticipantRow,
    QuestionnaireAnswerRow,
    QuestionnaireResponseRow,
    StepSampleRow,
    StudyEventRow,
    StudyRow,
    StudyRunRow,
    TeachingSessionRow,
)

#: Version of the export layout (file names, manifest keys).
EXPORT_VERSION = 1

#: Participant columns exported as ``assignments`` (never the token hash).
ASSIGNMENT_COLUMNS = (
    "id",
    "label",
    "i_participant",
    "order",
    "seed",
    "status",
    "i_step",
    "created_at",
    "expires_at",
    "consented_at",
    "completed_at",
)


class _HashingWriter(io.RawIOBase):
    """A binary sink that forwards to ``target`` and keeps a sha256 and a byte count."""

    def __init__(self, target: IO[bytes]) -> None:
        self.target = target
        self.sha256 = hashlib.sha256()
        self.n_bytes = 0

    def writable(self) -> bool:
        return True

    def write(self, data: Any) -> int:
        b = bytes(data)
        self.sha256.update(b)
        self.n_bytes += len(b)
        self.target.write(b)
        return len(b)


def _columns(table: type[Base]) -> list[str]:
    return [c.name for c in table.__table__.columns]


def _cell(value: Any) -> Any:
    if isinstance(value, list | dict):
        return json.dumps(value, separators=(",", ":"))
    return value


class _ZipTables:
    """Writes tables into an open zip and collects their manifest entries."""

    def __init__(self, zf: zipfile.ZipFile) -> None:
        self.zf = zf
        self.files: dict[str, dict[str, Any]] = {}
        self.row_counts: dict[str, int] = {}

    def _open(self, name: str) -> tuple[IO[bytes], _HashingWriter]:
        raw = self.zf.open(name, "w", force_zip64=True)
        return raw, _HashingWriter(raw)

    def _close(self, name: str, raw: IO[bytes], hw: _HashingWriter, n_rows: int) -> None:
        raw.close()
        self.files[name] = {"rows": n_rows, "bytes": hw.n_bytes, "sha256": hw.sha256.hexdigest()}

    def table(self, name: str, columns: list[str], rows: Iterator[dict[str, Any]]) -> None:
        """Write ``<name>.csv`` and ``<name>.jsonl`` from one pass over ``rows``.

        A zip takes one open member at a time, so the JSONL goes through a spooled temporary
        file and is copied in after the CSV.
        """
        csv_raw, csv_hw = self._open(f"{name}.csv")
        csv_text = io.TextIOWrapper(csv_hw, encoding="utf-8", newline="", write_through=True)
        writer = csv.writer(csv_text, lineterminator="\n")
        writer.writerow(columns)
        n = 0
        with tempfile.SpooledTemporaryFile(max_size=16 * 2**20) as spool:
            for row in rows:
                writer.writerow([_cell(row[c]) for c in columns])
                line = json.dumps({c: row[c] for c in columns}, separators=(",", ":"))
                spool.write(line.encode())
                spool.write(b"\n")
                n += 1
            csv_text.flush()
            csv_text.detach()
            self._close(f"{name}.csv", csv_raw, csv_hw, n)
            spool.seek(0)
            jsonl_raw, jsonl_hw = self._open(f"{name}.jsonl")
            shutil.copyfileobj(spool, jsonl_hw, 2**20)
            self._close(f"{name}.jsonl", jsonl_raw, jsonl_hw, n)
        self.row_counts[name] = n

    def orm(
        self,
        db: Session,
        name: str,
        table: type[Base],
        query: Select[Any],
        columns: list[str] | None = None,
        transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    ) -> None:
        """Write the rows of an ORM query (streamed in chunks)."""
        cols = columns or _columns(table)

        def rows() -> Iterator[dict[str, Any]]:
            for obj in db.scalars(query.execution_options(yield_per=2000)):
                row = {c: getattr(obj, c) for c in cols}
                yield transform(row) if transform else row

        self.table(name, cols, rows())

    def manifest(self, manifest: dict[str, Any]) -> None:
        """Write ``manifest.json`` (with the collected files and row counts)."""
        manifest["files"] = self.files
        manifest["row_counts"] = self.row_counts
        self.zf.writestr("manifest.json", json.dumps(manifest, indent=2, sort_keys=False))


def _now() -> tuple[float, str]:
    now = dt.datetime.now(dt.UTC)
    return now.timestamp(), now.isoformat(timespec="seconds")


def _session_tables(out: _ZipTables, db: Session, session_ids: list[str]) -> list[str]:
    """Write the log tables of ``session_ids`` (in chunks of ids: SQL parameter limits).

    Returns:
        The ids among ``session_ids`` that a simulated teacher drove (``coachlab teacher``).
    """
    children: tuple[tuple[str, Any, Any], ...] = (
        ("episodes", EpisodeRow, (EpisodeRow.session_id, EpisodeRow.i_episode)),
        (
            "simulated_teachers",
            SimulatedTeacherRow,
            (SimulatedTeacherRow.session_id, SimulatedTeacherRow.id),
        ),
        ("feedback_events", FeedbackEventRow, (FeedbackEventRow.session_id, FeedbackEventRow.seq)),
        ("control_events", ControlEventRow, (ControlEventRow.session_id, ControlEventRow.seq)),
        ("step_samples", StepSampleRow, (StepSampleRow.session_id, StepSampleRow.frame_id)),
    )
    for name, table, order in children:
        cols = _columns(table)

        def rows(table: Any = table, order: Any = order, cols: list[str] = cols) -> Any:
            for sid in session_ids:
                # Core rows, not ORM objects: about 3x faster for the large tables.
                query = select(table.__table__).where(table.session_id == sid).order_by(*order)
                yield from db.execute(query.execution_options(yield_per=5000)).mappings()

        out.table(name, cols, rows())
    wanted = set(session_ids)
    return sorted(wanted & set(db.scalars(select(SimulatedTeacherRow.session_id).distinct())))


def export_study(engine: Engine, study_id: str, target: IO[bytes]) -> dict[str, Any]:
    """Write a study's zip to ``target``.

    Tables: ``sessions``, ``episodes``, ``simulated_teachers``, ``feedback_events``,
    ``control_events``, ``step_samples``, ``questionnaire_responses``,
    ``questionnaire_answers``, ``assignments`` (participants and their condition orders),
    ``runs`` (which session ran which condition at which position), ``events`` (the study's
    audit log), each as CSV and JSONL. The manifest lists ``simulated_session_ids``.

    Returns:
        The manifest.

    Raises:
        KeyError: If there is no such study.
    """
    exported_at, exported_iso = _now()
    with Session(engine) as db, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as zf:
        study = db.get(StudyRow, study_id)
        if study is None:
            raise KeyError(study_id)
        out = _ZipTables(zf)
        runs = list(
            db.scalars(
                select(StudyRunRow)
                .where(StudyRunRow.study_id == study_id)
                .order_by(StudyRunRow.participant_id, StudyRunRow.id)
            )
        )
        session_ids = [r.session_id for r in runs]
        sessions = {
            s.id: s
            for i in range(0, len(session_ids), 500)
            for s in db.scalars(
                select(TeachingSessionRow).where(
                    TeachingSessionRow.id.in_(session_ids[i : i + 500])
                )
            )
        }
        participants = list(
            db.scalars(
                select(ParticipantRow)
                .where(ParticipantRow.study_id == study_id)
                .order_by(ParticipantRow.i_participant)
            )
        )
        labels = {p.id: p.label for p in participants}
        cols = _columns(TeachingSessionRow)
        ordered = [sessions[sid] for sid in session_ids if sid in sessions]
        out.table("sessions", cols, ({c: getattr(s, c) for c in cols} for s in ordered))
        simulated = _session_tables(out, db, [s.id for s in ordered])
        out.orm(
            db,
            "questionnaire_responses",
            QuestionnaireResponseRow,
            select(QuestionnaireResponseRow)
            .where(QuestionnaireResponseRow.study_id == study_id)
            .order_by(QuestionnaireResponseRow.id),
        )
        answer_cols = [*_columns(QuestionnaireAnswerRow)]
        out.orm(
            db,
            "questionnaire_answers",
            QuestionnaireAnswerRow,
            select(QuestionnaireAnswerRow)
            .join(
                QuestionnaireResponseRow,
                QuestionnaireResponseRow.id == QuestionnaireAnswerRow.response_id,
            )
            .where(QuestionnaireResponseRow.study_id == study_id)
            .order_by(QuestionnaireAnswerRow.id),
            answer_cols,
            lambda row: {**row, "value": json.loads(row["value"])},
        )
        out.table(
            "assignments",
            list(ASSIGNMENT_COLUMNS),
            ({c: getattr(p, c) for c in ASSIGNMENT_COLUMNS} for p in participants),
        )
        run_cols = [*_columns(StudyRunRow), "participant_label"]
        out.table(
            "runs",
            run_cols,
            (
                {**{c: getattr(r, c) for c in run_cols[:-1]}, "participant_label": labels.get(
                    r.participant_id)}
                for r in runs
            ),
        )  # fmt: skip
        events = list(
            db.scalars(
                select(StudyEventRow)
                .where(StudyEventRow.study_id == study_id)
                .order_by(StudyEventRow.id)
            )
        )
        ev_cols = _columns(StudyEventRow)
        out.table("events", ev_cols, ({c: getattr(e, c) for c in ev_cols} for e in events))
        manifest: dict[str, Any] = {
            "kind": "study",
            "simulated_session_ids": simulated,
            "export_version": EXPORT_VERSION,
            "schema_version": SCHEMA_VERSION,
            "code_version": __version__,
            "session_code_versions": sorted({s.code_version for s in ordered}),
            "exported_at": exported_at,
            "exported_at_iso": exported_iso,
            "study": {
                "id": study.id,
                "name": study.name,
                "status": study.status,
                "created_at": study.created_at,
                "updated_at": study.updated_at,
                "code_version": study.code_version,
                "definition": study.definition,
            },
            "seeds": {
                "study": study.seed,
                "participants": {p.label: p.seed for p in participants},
                "sessions": {s.id: s.seed for s in ordered},
            },
            "n_participants": len(participants),
            "removed_participants": [
                {"label": e.participant_label, "kind": e.kind, "at": e.at}
                for e in events
                if e.kind in ("withdrawn", "deleted")
            ],
            "notes": (
                "Withdrawn and deleted participants have every row removed; only the audit "
                "entry (label, time, rows removed) remains in events.*. CSV cells with lists "
                "or objects are JSON text. Times are seconds since the epoch (UTC) except "
                "client_time, the browser's milliseconds since its page load."
            ),
        }
        out.manifest(manifest)
    return manifest


def export_session(engine: Engine, session_id: str, target: IO[bytes]) -> dict[str, Any]:
    """Write one session's zip (its row, episodes, feedback, controls, samples) to ``target``.

    Returns:
        The manifest.

    Raises:
        KeyError: If there is no such session.
    """
    exported_at, exported_iso = _now()
    with Session(engine) as db, zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as zf:
        row = db.get(TeachingSessionRow, session_id)
        if row is None:
            raise KeyError(session_id)
        out = _ZipTables(zf)
        cols = _columns(TeachingSessionRow)
        out.table("sessions", cols, iter([{c: getattr(row, c) for c in cols}]))
        simulated = _session_tables(out, db, [session_id])
        manifest: dict[str, Any] = {
            "kind": "session",
            "simulated": bool(simulated),
            "export_version": EXPORT_VERSION,
            "schema_version": SCHEMA_VERSION,
            "code_version": __version__,
            "session_code_version": row.code_version,
            "exported_at": exported_at,
            "exported_at_iso": exported_iso,
            "session_id": session_id,
            "study_id": row.study_id,
            "condition": row.condition,
            "participant_id": row.participant_id,
            "seeds": {"session": row.seed},
            "config": row.config,
        }
        out.manifest(manifest)
    return manifest


def manifest_of(source: IO[bytes] | str) -> dict[str, Any]:
    """Read the manifest of an export zip."""
    with zipfile.ZipFile(source) as zf:
        data: dict[str, Any] = json.loads(zf.read("manifest.json"))
    return data


def verify(source: IO[bytes] | str) -> list[str]:
    """Check an export's checksums and row counts against its manifest; returns the problems."""
    problems = []
    with zipfile.ZipFile(source) as zf:
        manifest = json.loads(zf.read("manifest.json"))
        for name, info in manifest["files"].items():
            data = zf.read(name)
            if hashlib.sha256(data).hexdigest() != info["sha256"]:
                problems.append(f"{name}: checksum mismatch")
            n_lines = data.count(b"\n") - (1 if name.endswith(".csv") else 0)
            if name.endswith(".jsonl") and n_lines != info["rows"]:
                problems.append(f"{name}: {n_lines} rows, manifest says {info['rows']}")
    return problems
