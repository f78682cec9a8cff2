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
from collections.abc import Callable, Iterator, Mapping
from typing import IO, Any

from sqlalchemy import ColumnElement, Engine, Select, func, or_, select
from sqlalchemy.orm import Session

from coachlab import __version__
from coachlab.storage.experiments import SimulatedTeacherRow
from coachlab.storage.models import (
    SCHEMA_VERSION,
    Base,
    ControlEventRow,
    DelayCalibrationRow,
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

#: Version of the export layout (file names, manifest keys). 2: the study export gained the
#: delay calibrations (``calibrations``, ``calibration_trials``) and the summary's delay columns.
EXPORT_VERSION = 2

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
    "step_started_at",
    "external_id",
    "external_study_id",
    "external_session_id",
    "completion_code",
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


#: First characters that make a spreadsheet read a cell as a formula (OWASP "CSV injection").
FORMULA_CHARS = ("=", "+", "-", "@", "\t", "\r")


def csv_text(value: str) -> str:
    """A text cell safe to open in a spreadsheet: a leading ``'`` before a formula character.

    Text starting with ``= + - @``, a tab or a carriage return (e.g. a free-text answer
    ``=HYPERLINK(...)``) would run as a formula in Excel, LibreOffice or Google Sheets; the
    quote makes it literal text. Numbers are not text cells, so ``-1.5`` stays a number. The
    JSONL files keep every value unchanged.
    """
    return "'" + value if value.startswith(FORMULA_CHARS) else value


def _cell(value: Any) -> Any:
    if isinstance(value, list | dict):
        return json.dumps(value, separators=(",", ":"))
    if isinstance(value, str):
        return csv_text(value)
    return value


#: Columns holding server wall-clock times [s since the epoch, UTC]; each gets an ``<name>_iso``.
TIME_COLUMNS = frozenset(
    {"created_at", "updated_at", "ended_at", "started_at", "submitted_at", "at", "server_time",
     "expires_at", "consented_at", "completed_at", "step_started_at", "budget_reached_at"}
)  # fmt: skip


def iso(t: float | None) -> str | None:
    """ISO-8601 UTC text of an epoch time, with milliseconds (None stays None)."""
    if t is None:
        return None
    return dt.datetime.fromtimestamp(t, dt.UTC).isoformat(timespec="milliseconds")


def with_iso(columns: list[str]) -> list[str]:
    """``columns`` with ``<name>_iso`` after every time column."""
    out = []
    for c in columns:
        out.append(c)
        if c in TIME_COLUMNS:
            out.append(f"{c}_iso")
    return out


def _add_iso(row: dict[str, Any]) -> dict[str, Any]:
    for c in TIME_COLUMNS & row.keys():
        row[f"{c}_iso"] = iso(row[c])
    return row


class _ZipTables:
    """Writes tables into an open zip and collects their manifest entries."""

    def __init__(self, zf: zipfile.ZipFile, folder: str) -> None:
        self.zf = zf
        self.folder = folder
        self.files: dict[str, dict[str, Any]] = {}
        self.row_counts: dict[str, int] = {}

    def _open(self, name: str) -> tuple[IO[bytes], _HashingWriter]:
        raw = self.zf.open(f"{self.folder}/{name}", "w", force_zip64=True)
        return raw, _HashingWriter(raw)

    def _close(self, name: str, raw: IO[bytes], hw: _HashingWriter, n_rows: int) -> None:
        raw.close()
        self.files[name] = {"rows": n_rows, "bytes": hw.n_bytes, "sha256": hw.sha256.hexdigest()}

    def table(self, name: str, columns: list[str], rows: Iterator[dict[str, Any]]) -> None:
        """Write ``<name>.csv`` and ``<name>.jsonl`` from one pass over ``rows``.

        Every time column gets an ISO-8601 twin (``<column>_iso``). A zip takes one open member
        at a time, so the JSONL goes through a spooled temporary file and is copied in after
        the CSV.
        """
        columns = with_iso(columns)
        rows = (_add_iso(dict(row)) for row in rows)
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
        manifest["folder"] = self.folder
        manifest["files"] = self.files
        manifest["row_counts"] = self.row_counts
        manifest["file_descriptions"] = {
            name: FILE_DESCRIPTIONS[name.rsplit(".", 1)[0]]
            for name in self.files
            if name.rsplit(".", 1)[0] in FILE_DESCRIPTIONS
        }
        text = json.dumps(manifest, indent=2, sort_keys=False)
        self.zf.writestr(f"{self.folder}/manifest.json", text)


#: What each exported table holds (also in docs/studies.md and every manifest).
FILE_DESCRIPTIONS: dict[str, str] = {
    "summary": "One row per participant x condition (practice left out): participant label, "
    "external id, condition and its label, order position, episodes, presses, applied "
    "corrections, final/best/mean cost, running time, whether the time budget ended it, and "
    "the questionnaire scores (tlx, sus, score_<questionnaire>).",
    "sessions": "One row per teaching session (config, seed, status), with its participant "
    "and condition.",
    "episodes": "One row per finished episode: cost (lower is better), steps, end reason, "
    "learner phase, corrections, policy weights theta at its end.",
    "simulated_teachers": "Sessions that a simulated teacher (coachlab teacher) drove instead "
    "of a person, with its settings; absent sessions were taught by people.",
    "feedback_events": "Every key press (kind=down) and release (kind=up): step it arrived at, "
    "the frame the person saw, correction h, whether it was applied and why not (reason: "
    "paused, finished, ps_phase, no_effect, repeat, ...).",
    "control_events": "Controls that took effect (pause, resume, reset, ...): source client or "
    'server; a server pause with value "budget" marks where a time budget ran out.',
    "step_samples": "Decimated trajectory samples: state, action, corrections, cost so far.",
    "questionnaire_responses": "One row per submitted questionnaire with its score (SUS 0-100, "
    "raw NASA-TLX 0-100, custom: empty).",
    "questionnaire_answers": "One row per item: value_number for Likert and slider answers, "
    "value_text for text and choice answers (value: either, as answered).",
    "assignments": "Participants: label, counterbalancing index, condition order, seed, status, "
    "recruitment-platform ids, progress times.",
    "runs": "Which session ran which condition at which position, with its running time and, "
    "for time budgets, the moment the budget ran out (budget_*).",
    "events": "The study's audit log: participants added, withdrawn, deleted, links reissued.",
    "calibrations": "One row per reaction-delay calibration (practice): status (done, failed, "
    "pending), estimated median delay and robust spread [s], trials used / anticipations / "
    "misses / outliers, the page's frame interval, the estimator.",
    "calibration_trials": "One row per calibration trial: foreperiod, the page's stamps "
    "(start, stimulus first drawn, key press; ms on its clock) and frame counts, delay [s] "
    "and verdict (used, anticipation, miss, outlier).",
}


def _now() -> tuple[float, str]:
    now = dt.datetime.now(dt.UTC)
    return now.timestamp(), now.isoformat(timespec="seconds")


def _session_tables(
    out: _ZipTables,
    db: Session,
    session_ids: list[str],
    who: Mapping[str, tuple[str | None, str | None]] | None = None,
) -> list[str]:
    """Write the log tables of ``session_ids``, one session at a time.

    Args:
        out: The zip.
        db: The database session.
        session_ids: Sessions, in the order their rows are written.
        who: Per session id, ``(participant label, condition)`` added as the columns
            ``participant_label`` and ``condition`` of every row (None: no such columns).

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
        if who is not None:
            cols = [*cols, "participant_label", "condition"]

        def rows(table: Any = table, order: Any = order) -> Any:
            for sid in session_ids:
                # Core rows, not ORM objects: about 3x faster for the large tables.
                query = select(table.__table__).where(table.session_id == sid).order_by(*order)
                result = db.execute(query.execution_options(yield_per=5000)).mappings()
                if who is None:
                    yield from result
                    continue
                label, condition = who.get(sid, (None, None))
                for row in result:
                    yield {**row, "participant_label": label, "condition": condition}

        out.table(name, cols, rows())
    wanted = set(session_ids)
    return sorted(wanted & set(db.scalars(select(SimulatedTeacherRow.session_id).distinct())))


def export_study(
    engine: Engine, study_id: str, target: IO[bytes], *, folder: str | None = None
) -> dict[str, Any]:
    """Write a study's zip to ``target``; every file sits in one top-level folder.

    Tables: ``summary`` (tidy, one row per participant x condition), ``sessions``,
    ``episodes``, ``simulated_teachers``, ``feedback_events``, ``control_events``,
    ``step_samples``, ``questionnaire_responses``, ``questionnaire_answers``, ``assignments``
    (participants and their condition orders), ``runs`` (which session ran which condition at
    which position), ``events`` (the study's audit log), ``calibrations`` and
    ``calibration_trials`` (reaction-delay calibrations), each as CSV and JSONL
    (:data:`FILE_DESCRIPTIONS`). Every table has the ``participant_label`` column. The manifest
    lists ``simulated_session_ids``.

    Args:
        engine: The database.
        study_id: The study.
        target: Where the zip goes.
        folder: Name of the top-level folder (default ``<study name>-<UTC time>``).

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
        stamp = dt.datetime.fromtimestamp(exported_at, dt.UTC).strftime("%Y%m%d-%H%M%S")
        out = _ZipTables(zf, folder or f"{safe_name(study.name)}-{stamp}")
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
        who = {r.session_id: (labels.get(r.participant_id), r.condition) for r in runs}
        ordered = [sessions[sid] for sid in session_ids if sid in sessions]
        responses = list(
            db.scalars(
                select(QuestionnaireResponseRow)
                .where(QuestionnaireResponseRow.study_id == study_id)
                .order_by(QuestionnaireResponseRow.id)
            )
        )
        out.table(
            "summary",
            [*SUMMARY_COLUMNS, *(f"score_{q}" for q in scored_questionnaires(study.definition))],
            iter(_summary_rows(db, study, participants, runs, responses, sessions)),
        )
        cols = [*_columns(TeachingSessionRow), "participant_label"]
        out.table("sessions", cols, ({**{c: getattr(s, c) for c in cols[:-1]},
                  "participant_label": who[s.id][0]} for s in ordered))  # fmt: skip
        simulated = _session_tables(out, db, [s.id for s in ordered], who)
        response_cols = [*_columns(QuestionnaireResponseRow), "participant_label"]
        out.table(
            "questionnaire_responses",
            response_cols,
            (
                {**{c: getattr(r, c) for c in response_cols[:-1]},
                 "participant_label": labels.get(r.participant_id)}
                for r in responses
            ),
        )  # fmt: skip
        by_response = {r.id: r for r in responses}
        answer_cols = [
            "id", "response_id", "participant_id", "participant_label", "questionnaire",
            "condition", "item", "value_number", "value_text", "value",
        ]  # fmt: skip
        answers = db.scalars(
            select(QuestionnaireAnswerRow)
            .join(
                QuestionnaireResponseRow,
                QuestionnaireResponseRow.id == QuestionnaireAnswerRow.response_id,
            )
            .where(QuestionnaireResponseRow.study_id == study_id)
            .order_by(QuestionnaireAnswerRow.id)
            .execution_options(yield_per=2000)
        )
        out.table("questionnaire_answers", answer_cols, (_answer_row(a, by_response[a.response_id],
                  labels) for a in answers))  # fmt: skip
        out.table(
            "assignments",
            ["participant_label", *ASSIGNMENT_COLUMNS],
            ({"participant_label": p.label, **{c: getattr(p, c) for c in ASSIGNMENT_COLUMNS}}
             for p in participants),
        )  # fmt: skip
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
        _calibration_tables(out, db, DelayCalibrationRow.study_id == study_id, labels)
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
                {"label": e.participant_label, "kind": e.kind, "at": e.at, "at_iso": iso(e.at)}
                for e in events
                if e.kind in ("withdrawn", "deleted")
            ],
            "notes": NOTES,
        }
        out.manifest(manifest)
    return manifest


#: Columns of ``calibration_trials.csv`` (the JSON ``trials`` of ``delay_calibrations``).
TRIAL_COLUMNS = (
    "calibration_id", "participant_label", "i_trial", "foreperiod_ms", "start_time",
    "shown_time", "press_time", "shown_frame", "press_frame", "delay_s", "verdict",
)  # fmt: skip


def _calibration_tables(
    out: _ZipTables, db: Session, which: ColumnElement[bool], labels: Mapping[str, str]
) -> None:
    """``calibrations`` (one row each, without the trials) and ``calibration_trials``.

    Args:
        out: The zip being written.
        db: The open database session.
        which: The calibrations to write (a condition on :class:`DelayCalibrationRow`).
        labels: Participant id -> label.
    """
    rows = list(
        db.scalars(
            select(DelayCalibrationRow)
            .where(which)
            .order_by(DelayCalibrationRow.created_at, DelayCalibrationRow.id)
        )
    )
    cols = [c for c in _columns(DelayCalibrationRow) if c not in ("trials", "foreperiods_ms")]
    cols = [*cols, "n_trials", "participant_label"]
    out.table(
        "calibrations",
        cols,
        (
            {**{c: getattr(r, c) for c in cols[:-2]}, "n_trials": len(r.foreperiods_ms),
             "participant_label": labels.get(r.participant_id or "")}
            for r in rows
        ),
    )  # fmt: skip
    out.table(
        "calibration_trials",
        list(TRIAL_COLUMNS),
        (
            {**{c: t.get(c) for c in TRIAL_COLUMNS}, "calibration_id": r.id,
             "participant_label": labels.get(r.participant_id or "")}
            for r in rows
            for t in r.trials
        ),
    )  # fmt: skip


NOTES = (
    "Withdrawn and deleted participants have every row removed; only the audit entry (label, "
    "time, rows removed) remains in events.*. CSV cells with lists or objects are JSON text; "
    "CSV text cells starting with = + - @, a tab or a carriage return get a leading ' so that "
    "spreadsheets do not run them as formulas (the JSONL files are unchanged). Times are seconds "
    "since the epoch (UTC), each with an ISO-8601 twin column <name>_iso, except client_time: "
    "the browser's milliseconds since it loaded the page (it starts again at 0 after a reload)."
)

#: Columns of ``summary.csv`` (plus ``score_<questionnaire>`` for every scored questionnaire).
SUMMARY_COLUMNS = (
    "participant_label", "external_id", "condition", "condition_label", "position", "agent",
    "task", "status", "n_episodes", "n_presses", "n_corrections", "final_cost", "best_cost",
    "mean_cost", "running_s", "is_budget_reached", "delay_median_s", "delay_spread_s",
    "calibration_id", "tlx", "sus",
)  # fmt: skip


def _summary_rows(
    db: Session,
    study: StudyRow,
    participants: list[ParticipantRow],
    runs: list[StudyRunRow],
    responses: list[QuestionnaireResponseRow],
    sessions: Mapping[str, TeachingSessionRow],
) -> list[dict[str, Any]]:
    """One row per participant x condition of their order (practice left out)."""
    definition = study.definition
    conditions = {c["name"]: c for c in definition["conditions"]}
    scored = scored_questionnaires(definition)
    scores: dict[tuple[str, str | None, str], float | None] = {}
    for response in responses:
        key = (response.participant_id, response.condition, response.questionnaire)
        scores[key] = response.score
    by_key: dict[tuple[str, str], list[StudyRunRow]] = {}
    for run in runs:
        if not run.is_practice:
            by_key.setdefault((run.participant_id, run.condition), []).append(run)
    all_ids = [r.session_id for r in runs if not r.is_practice]
    costs: dict[str, list[float]] = {sid: [] for sid in all_ids}
    presses: dict[str, int] = dict.fromkeys(all_ids, 0)
    applied: dict[str, int] = dict.fromkeys(all_ids, 0)
    for i in range(0, len(all_ids), 500):
        chunk = all_ids[i : i + 500]
        for sid, cost in db.execute(
            select(EpisodeRow.session_id, EpisodeRow.cost)
            .where(EpisodeRow.session_id.in_(chunk))
            .order_by(EpisodeRow.session_id, EpisodeRow.i_episode)
        ):
            costs[sid].append(float(cost))
        for sid, is_applied, n in db.execute(
            select(FeedbackEventRow.session_id, FeedbackEventRow.is_applied, func.count())
            .where(
                FeedbackEventRow.session_id.in_(chunk),
                FeedbackEventRow.kind == "down",
                or_(FeedbackEventRow.reason.is_(None), FeedbackEventRow.reason != "repeat"),
            )
            .group_by(FeedbackEventRow.session_id, FeedbackEventRow.is_applied)
        ):
            presses[sid] += n
            if is_applied:
                applied[sid] += n
    rows = []
    for p in participants:
        for position, name in enumerate(p.order):
            c = conditions.get(name, {})
            its_runs = sorted(by_key.get((p.id, name), []), key=lambda r: r.id)
            sids = [r.session_id for r in its_runs]
            cs = [x for sid in sids for x in costs[sid]]
            running = [r.running_s for r in its_runs if r.running_s is not None]
            status = its_runs[-1].status if its_runs else "not_started"
            row: dict[str, Any] = {
                "participant_label": p.label,
                "external_id": p.external_id,
                "condition": name,
                "condition_label": c.get("label") or None,
                "position": position,
                "agent": c.get("agent"),
                "task": c.get("task"),
                "status": status,
                "n_episodes": len(cs),
                "n_presses": sum(presses[sid] for sid in sids),
                "n_corrections": sum(applied[sid] for sid in sids),
                "final_cost": cs[-1] if cs else None,
                "best_cost": min(cs) if cs else None,
                "mean_cost": sum(cs) / len(cs) if cs else None,
                "running_s": sum(running) if running else None,
                "is_budget_reached": any(r.budget_reached_at is not None for r in its_runs),
                # The credit the condition's (last) session used: a calibrated delay or none.
                **_calibrated_credit(sessions.get(sids[-1]) if sids else None),
                "tlx": None,
                "sus": None,
            }
            for q, kind in scored.items():
                # A questionnaire after each condition scores it; one at the end, the study.
                value = scores.get((p.id, name, q), scores.get((p.id, None, q)))
                row[f"score_{q}"] = value
                short = "tlx" if kind == "nasa_tlx" else "sus"
                if row[short] is None:
                    row[short] = value
            rows.append(row)
    return rows


def _calibrated_credit(session: TeachingSessionRow | None) -> dict[str, Any]:
    config = session.config if session is not None else {}
    return {
        "delay_median_s": config.get("delay_median"),
        "delay_spread_s": config.get("delay_spread"),
        "calibration_id": config.get("calibration_id"),
    }


def scored_questionnaires(definition: dict[str, Any]) -> dict[str, str]:
    """``{name: kind}`` of a stored definition's SUS and NASA-TLX questionnaires, in order."""
    return {q["name"]: q["kind"] for q in definition.get("questionnaires", [])
            if q.get("kind") in ("sus", "nasa_tlx")}  # fmt: skip


def _answer_row(
    a: QuestionnaireAnswerRow, response: QuestionnaireResponseRow, labels: dict[str, str]
) -> dict[str, Any]:
    value = json.loads(a.value)
    is_number = isinstance(value, int | float) and not isinstance(value, bool)
    return {
        "id": a.id,
        "response_id": a.response_id,
        "participant_id": a.participant_id,
        "participant_label": labels.get(a.participant_id),
        "questionnaire": response.questionnaire,
        "condition": response.condition,
        "item": a.item,
        "value_number": value if is_number else None,
        "value_text": None if is_number else value,
        "value": value,
    }


def safe_name(name: str) -> str:
    """``name`` with every character but letters, digits, ``-_.`` replaced by ``_``."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def export_session(engine: Engine, session_id: str, target: IO[bytes]) -> dict[str, Any]:
    """Write one session's zip (its row, episodes, feedback, controls, samples, calibrations).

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
        out = _ZipTables(zf, f"session-{session_id}")
        cols = _columns(TeachingSessionRow)
        out.table("sessions", cols, iter([{c: getattr(row, c) for c in cols}]))
        simulated = _session_tables(out, db, [session_id])
        # The session's own calibrations (a practice or free session ran them) and the one its
        # credit was built from (it may belong to the participant's practice session).
        used = (row.config or {}).get("calibration_id")
        mine = DelayCalibrationRow.session_id == session_id
        who = db.get(ParticipantRow, row.participant_id) if row.participant_id else None
        _calibration_tables(
            out,
            db,
            mine if used is None else or_(mine, DelayCalibrationRow.id == used),
            {} if who is None else {who.id: who.label},
        )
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


def _folder(zf: zipfile.ZipFile) -> str:
    """The top-level folder of an export (the one holding ``manifest.json``)."""
    for name in zf.namelist():
        if name.endswith("/manifest.json") and name.count("/") == 1:
            return name.split("/", 1)[0]
    raise KeyError("manifest.json")


def read_table(source: IO[bytes] | str, name: str) -> bytes:
    """The bytes of one file of an export zip, e.g. ``read_table(zip, "summary.csv")``."""
    with zipfile.ZipFile(source) as zf:
        return zf.read(f"{_folder(zf)}/{name}")


def manifest_of(source: IO[bytes] | str) -> dict[str, Any]:
    """Read the manifest of an export zip."""
    data: dict[str, Any] = json.loads(read_table(source, "manifest.json"))
    return data


def verify(source: IO[bytes] | str) -> list[str]:
    """Check an export's checksums and row counts against its manifest; returns the problems."""
    problems = []
    with zipfile.ZipFile(source) as zf:
        folder = _folder(zf)
        manifest = json.loads(zf.read(f"{folder}/manifest.json"))
        for name, info in manifest["files"].items():
            data = zf.read(f"{folder}/{name}")
            if hashlib.sha256(data).hexdigest() != info["sha256"]:
                problems.append(f"{name}: checksum mismatch")
            n_lines = data.count(b"\n") - (1 if name.endswith(".csv") else 0)
            if name.endswith(".jsonl") and n_lines != info["rows"]:
                problems.append(f"{name}: {n_lines} rows, manifest says {info['rows']}")
    return problems
