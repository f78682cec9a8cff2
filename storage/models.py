"""SQLAlchemy 2 models: the session log (sessions, episodes, feedback, step samples) and studies.

``teaching_sessions`` has nullable ``study_id``, ``condition`` and ``participant_id`` columns
(no foreign keys: the background writer inserts session rows on its own schedule) filled for the
sessions of a user study; the study tables (studies, participants, study runs, questionnaire
responses and answers, the study audit log) are written directly, not through the writer. Every
child table hangs off ``teaching_sessions`` by its string id. All times are wall-clock seconds
since the epoch (server) or the page's milliseconds (client), as stamped by the transport.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import JSON, Boolean, Float, ForeignKey, Index, Integer, String, Text
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

#: Bumped whenever a table changes shape; stored in ``schema_info``.
SCHEMA_VERSION = 1


class Base(DeclarativeBase):
    """Declarative base of every coachlab table."""

    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class SchemaInfo(Base):
    """One row: the schema version the database was created with."""

    __tablename__ = "schema_info"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    version: Mapped[int] = mapped_column(Integer)


class TeachingSessionRow(Base):
    """A teaching session: who taught what with which agent, and how to replay it."""

    __tablename__ = "teaching_sessions"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    created_at: Mapped[float] = mapped_column(Float)
    task: Mapped[str] = mapped_column(String(32))
    agent: Mapped[str] = mapped_column(String(32))
    mode: Mapped[str] = mapped_column(String(16))
    seed: Mapped[int] = mapped_column(Integer)
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    code_version: Mapped[str] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(16), default="live")
    """live, finished (episode limit) or closed (server shut down / idle)."""
    ended_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    n_episodes: Mapped[int] = mapped_column(Integer, default=0)
    study_id: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)
    condition: Mapped[str | None] = mapped_column(String(64), nullable=True)
    participant_id: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)


class EpisodeRow(Base):
    """One finished episode with its cost and the policy checkpoint theta at its end."""

    __tablename__ = "episodes"
    __table_args__ = (Index("ix_episodes_session_episode", "session_id", "i_episode", unique=True),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("teaching_sessions.id", ondelete="CASCADE"))
    i_episode: Mapped[int] = mapped_column(Integer)
    cost: Mapped[float] = mapped_column(Float)
    n_steps: Mapped[int] = mapped_column(Integer)
    reason: Mapped[str] = mapped_column(String(16))
    mode: Mapped[str] = mapped_column(String(16))
    phase: Mapped[str] = mapped_column(String(16))
    n_feedback: Mapped[int] = mapped_column(Integer)
    frame_id: Mapped[int] = mapped_column(Integer)
    """Session step count at the episode's end."""
    ended_at: Mapped[float] = mapped_column(Float)
    theta: Mapped[list[Any]] = mapped_column(JSON)
    """Policy weights at the episode's end, nested lists ``(n_features, n_action)``."""


class FeedbackEventRow(Base):
    """A key press or release with every stamp needed to analyse the teacher's delay."""

    __tablename__ = "feedback_events"
    # Unique: a batch re-sent after a writer death must not log an input twice.
    __table_args__ = (Index("ix_feedback_session_seq", "session_id", "seq", unique=True),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("teaching_sessions.id", ondelete="CASCADE"))
    seq: Mapped[int] = mapped_column(Integer)
    """Order among the session's inputs (keys and controls)."""
    frame_id: Mapped[int] = mapped_column(Integer)
    """Server step count at arrival (the correction acts in the next step)."""
    i_episode: Mapped[int] = mapped_column(Integer)
    step: Mapped[int] = mapped_column(Integer)
    server_time: Mapped[float | None] = mapped_column(Float, nullable=True)
    client_time: Mapped[float | None] = mapped_column(Float, nullable=True)
    seen_frame_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """The frame the person was looking at when pressing."""
    key: Mapped[str] = mapped_column(String(32))
    kind: Mapped[str] = mapped_column(String(8))
    h: Mapped[list[Any]] = mapped_column(JSON)
    is_applied: Mapped[bool] = mapped_column(Boolean)
    reason: Mapped[str | None] = mapped_column(String(16), nullable=True)


class ControlEventRow(Base):
    """A control (pause, resume, reset, speed, mode, end_episode) that took effect."""

    __tablename__ = "control_events"
    __table_args__ = (Index("ix_control_session_seq", "session_id", "seq", unique=True),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("teaching_sessions.id", ondelete="CASCADE"))
    seq: Mapped[int] = mapped_column(Integer)
    frame_id: Mapped[int] = mapped_column(Integer)
    i_episode: Mapped[int] = mapped_column(Integer)
    step: Mapped[int] = mapped_column(Integer)
    action: Mapped[str] = mapped_column(String(16))
    value: Mapped[str | None] = mapped_column(Text, nullable=True)
    """JSON-encoded value (a number for speed, a string for mode)."""
    source: Mapped[str] = mapped_column(String(8))
    server_time: Mapped[float | None] = mapped_column(Float, nullable=True)


class StepSampleRow(Base):
    """A decimated sample of the trajectory (state, action, corrections, cost so far)."""

    __tablename__ = "step_samples"
    __table_args__ = (Index("ix_samples_session_frame", "session_id", "frame_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("teaching_sessions.id", ondelete="CASCADE"))
    frame_id: Mapped[int] = mapped_column(Integer)
    i_episode: Mapped[int] = mapped_column(Integer)
    step: Mapped[int] = mapped_column(Integer)
    state: Mapped[list[Any]] = mapped_column(JSON)
    action: Mapped[list[Any]] = mapped_column(JSON)
    h: Mapped[list[Any]] = mapped_column(JSON)
    cost_so_far: Mapped[float] = mapped_column(Float)


class StudyRow(Base):
    """A user study: its validated definition (conditions, questionnaires, consent) and seed."""

    __tablename__ = "studies"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    name: Mapped[str] = mapped_column(String(120), unique=True)
    created_at: Mapped[float] = mapped_column(Float)
    updated_at: Mapped[float] = mapped_column(Float)
    status: Mapped[str] = mapped_column(String(16), default="open")
    """open (invite links work) or closed."""
    seed: Mapped[int] = mapped_column(Integer)
    definition: Mapped[dict[str, Any]] = mapped_column(JSON)
    code_version: Mapped[str] = mapped_column(String(64))
    source: Mapped[str | None] = mapped_column(Text, nullable=True)
    """The study file as the researcher wrote it (YAML or JSON text), shown on the admin page."""


class ParticipantRow(Base):
    """A participant of a study: hashed invite token, condition order, progress through the flow."""

    __tablename__ = "participants"
    __table_args__ = (
        # Unique: two participants with one index would share an order and a seed.
        Index("ix_participants_study_index", "study_id", "i_participant", unique=True),
        # Unique: one run per recruitment-platform id (NULLs, i.e. invited participants, differ).
        Index("ix_participants_study_external", "study_id", "external_id", unique=True),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    i_participant: Mapped[int] = mapped_column(Integer)
    """0-based index within the study (its counterbalancing row)."""
    label: Mapped[str] = mapped_column(String(64))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    """sha256 (hex) of the invite token; the token itself is never stored."""
    created_at: Mapped[float] = mapped_column(Float)
    expires_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    order: Mapped[list[Any]] = mapped_column(JSON)
    """Condition names in the participant's presentation order."""
    seed: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default="invited")
    """invited, active (consented), completed."""
    i_step: Mapped[int] = mapped_column(Integer, default=0)
    """Index into the participant's flow (consent, practice, conditions, questionnaires, done)."""
    consented_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    completed_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    step_started_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    """When the participant reached their current step."""
    external_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    """Recruitment-platform participant id (e.g. Prolific's ``PROLIFIC_PID``) of an open link."""
    external_study_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    """Recruitment-platform study id (e.g. ``STUDY_ID``)."""
    external_session_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    """Recruitment-platform session id (e.g. ``SESSION_ID``)."""
    completion_code: Mapped[str | None] = mapped_column(String(64), nullable=True)
    """This participant's own completion code (studies with per-participant codes)."""


class StudyRunRow(Base):
    """One teaching session a participant ran for a condition (or the practice) of a study."""

    __tablename__ = "study_runs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    session_id: Mapped[str] = mapped_column(String(32), unique=True)
    """Id of the ``teaching_sessions`` row (written by the background writer, maybe later)."""
    condition: Mapped[str] = mapped_column(String(64))
    i_step: Mapped[int] = mapped_column(Integer)
    position: Mapped[int] = mapped_column(Integer)
    """Position of the condition in the participant's order (-1 for the practice)."""
    is_practice: Mapped[bool] = mapped_column(Boolean, default=False)
    seed: Mapped[int] = mapped_column(Integer)
    started_at: Mapped[float] = mapped_column(Float)
    ended_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    status: Mapped[str] = mapped_column(String(16), default="running")
    """running, done, or interrupted (the server stopped; a new run resumes the condition)."""
    running_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    """Connected, unpaused running time of the session when the run ended [s]."""
    budget_reached_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    """Server time when the condition's ``minutes`` budget ran out and the session stopped."""
    budget_frame_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """Session step count at that moment."""
    budget_i_episode: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """Episode index at that moment (its partial episode has no ``episodes`` row)."""
    budget_step: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """Step within that episode."""


class QuestionnaireResponseRow(Base):
    """A submitted questionnaire with its score (SUS 0-100, raw NASA-TLX 0-100, custom: null)."""

    __tablename__ = "questionnaire_responses"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    questionnaire: Mapped[str] = mapped_column(String(64))
    kind: Mapped[str] = mapped_column(String(16))
    condition: Mapped[str | None] = mapped_column(String(64), nullable=True)
    i_step: Mapped[int] = mapped_column(Integer)
    score: Mapped[float | None] = mapped_column(Float, nullable=True)
    submitted_at: Mapped[float] = mapped_column(Float)


class QuestionnaireAnswerRow(Base):
    """One item's answer of a questionnaire response (JSON-encoded number or text)."""

    __tablename__ = "questionnaire_answers"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    response_id: Mapped[int] = mapped_column(
        ForeignKey("questionnaire_responses.id", ondelete="CASCADE"), index=True
    )
    participant_id: Mapped[str] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    item: Mapped[str] = mapped_column(String(64))
    value: Mapped[str] = mapped_column(Text)


class StudyEventRow(Base):
    """Audit log of a study: participants added, withdrawn or deleted (no personal data)."""

    __tablename__ = "study_events"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    at: Mapped[float] = mapped_column(Float)
    kind: Mapped[str] = mapped_column(String(16))
    """added, withdrawn (by the participant), deleted (by the researcher), link_reissued."""
    participant_label: Mapped[str | None] = mapped_column(String(64), nullable=True)
    detail: Mapped[dict[str, Any]] = mapped_column(JSON)


class DelayCalibrationRow(Base):
    """A reaction-delay calibration: its trial schedule, the raw client stamps and the estimate.

    Made by ``POST /api/sessions/{id}/calibration`` (status ``pending``) and completed by the
    trials' upload (``done``; ``failed`` when fewer than 5 trials were usable). The session
    (a study's practice, or a free session) and the participant are plain ids, like
    ``teaching_sessions.participant_id``.
    """

    __tablename__ = "delay_calibrations"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    session_id: Mapped[str] = mapped_column(String(32), index=True)
    """The session whose page ran it."""
    study_id: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)
    participant_id: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)
    created_at: Mapped[float] = mapped_column(Float)
    completed_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    status: Mapped[str] = mapped_column(String(16), default="pending")
    """pending, done (usable estimate) or failed (too few usable trials)."""
    seed: Mapped[int] = mapped_column(Integer)
    """Seed of the foreperiods."""
    foreperiods_ms: Mapped[list[Any]] = mapped_column(JSON)
    """Per trial, the wait from the trial's start to the stimulus [ms]."""
    trials: Mapped[list[Any]] = mapped_column(JSON)
    """Per trial as uploaded: client stamps [ms], frame counters, delay [s] and verdict."""
    frame_ms: Mapped[float | None] = mapped_column(Float, nullable=True)
    """Median interval between the page's animation frames during the calibration [ms]."""
    median_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    """Estimated median reaction delay [s]."""
    spread_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    """Its scaled MAD (robust standard deviation) [s]."""
    n_used: Mapped[int | None] = mapped_column(Integer, nullable=True)
    n_anticipations: Mapped[int | None] = mapped_column(Integer, nullable=True)
    n_misses: Mapped[int | None] = mapped_column(Integer, nullable=True)
    n_outliers: Mapped[int | None] = mapped_column(Integer, nullable=True)
    method: Mapped[str] = mapped_column(String(64))
    """Estimator name and version (``median-mad-v1``)."""


class UserRow(Base):
    """A researcher account: login name, argon2 password hash and role."""

    __tablename__ = "users"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    username: Mapped[str] = mapped_column(String(64), unique=True)
    password_hash: Mapped[str] = mapped_column(String(255))
    """argon2id hash in PHC string form (``$argon2id$v=19$...``)."""
    role: Mapped[str] = mapped_column(String(16))
    """admin (everything) or researcher (their own studies only)."""
    created_at: Mapped[float] = mapped_column(Float)


class LoginSessionRow(Base):
    """A browser login (the cookie's sha256 only); survives a server restart."""

    __tablename__ = "login_sessions"

    token_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    user_id: Mapped[str | None] = mapped_column(
        ForeignKey("users.id", ondelete="CASCADE"), nullable=True, index=True
    )
    """None for a login with the bootstrap admin token."""
    role: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[float] = mapped_column(Float)
    expires_at: Mapped[float] = mapped_column(Float, index=True)


class ApiTokenRow(Base):
    """A researcher's API token for scripts (its sha256 only; shown once when made)."""

    __tablename__ = "api_tokens"

    token_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    user_id: Mapped[str] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[float] = mapped_column(Float)


class StudyOwnerRow(Base):
    """Which researcher account made a study (studies made with the admin token have none)."""

    __tablename__ = "study_owners"

    study_id: Mapped[str] = mapped_column(
        ForeignKey("studies.id", ondelete="CASCADE"), primary_key=True
    )
    user_id: Mapped[str] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)


#: Insert order within a batch, so children never precede their session row.
TABLE_ORDER: tuple[type[Base], ...] = (
    TeachingSessionRow,
    EpisodeRow,
    FeedbackEventRow,
    ControlEventRow,
    StepSampleRow,
)
