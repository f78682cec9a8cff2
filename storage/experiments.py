"""Headless experiments and simulated teachers in the database: tables and their store.

Tables (on the shared declarative :class:`~coachlab.storage.models.Base`, created by
:func:`create_tables`, so the session-log schema is untouched):

- ``experiments``: one row per experiment submitted over HTTP: its spec, status, progress and,
  once done, its results (curves as the exact ``curves.csv`` text the CLI writes plus the same
  rows as JSON, ``summary.json``'s content, the teacher's cost).
- ``experiment_blocks``: each finished block's curves (compressed npz), the checkpoint an
  interrupted experiment resumes from after a server restart.
- ``experiment_plots``: the PNG plots of a finished experiment.
- ``simulated_teachers``: live teaching sessions driven by ``coachlab teacher`` (eq. 12-13 over
  the websocket) rather than a person, with the teacher's parameters; exports join on it.

Everything here is synchronous; the server calls it from worker threads.
"""

from __future__ import annotations

import io
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from sqlalchemy import (
    JSON,
    Engine,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    delete,
    select,
    update,
)
from sqlalchemy.orm import Mapped, Session, mapped_column

from coachlab.storage.models import Base
from coachlab.teaching.agents import Curves
from coachlab.teaching.experiments.report import Outputs

#: Statuses of an experiment. queued -> running -> done | failed | cancelled; a server that
#: stops mid-run leaves it "interrupted" (resumed at the next start unless disabled).
STATUSES = ("queued", "running", "done", "failed", "cancelled", "interrupted")
ACTIVE = ("queued", "running")
UNFINISHED = ("queued", "running", "interrupted")


class ExperimentRow(Base):
    """An experiment submitted through the API."""

    __tablename__ = "experiments"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    created_at: Mapped[float] = mapped_column(Float)
    started_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    """When it last started running (a resume restarts the clock)."""
    finished_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    status: Mapped[str] = mapped_column(String(16), index=True)
    spec: Mapped[dict[str, Any]] = mapped_column(JSON)
    """``dataclasses.asdict`` of the ``ExperimentSpec`` (older rows: the old field names)."""
    spec_key: Mapped[str] = mapped_column(String(16))
    executor: Mapped[str] = mapped_column(String(16))
    """local (the server's worker processes) or ray."""
    executor_address: Mapped[str | None] = mapped_column(String(200), nullable=True)
    code_version: Mapped[str] = mapped_column(String(64))
    done: Mapped[int] = mapped_column(Integer, default=0)
    """Rollouts (runs x rollouts) in finished blocks."""
    total: Mapped[int] = mapped_column(Integer)
    """Rollouts of the whole experiment."""
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    """Why it failed, was cancelled or interrupted."""
    n_resumes: Mapped[int] = mapped_column(Integer, default=0)
    """How often it was resumed after a server restart."""
    wall_time: Mapped[float | None] = mapped_column(Float, nullable=True)
    """Compute time of the last (resumed) run [s]."""
    teacher_cost: Mapped[float | None] = mapped_column(Float, nullable=True)
    summary: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    curves_csv: Mapped[str | None] = mapped_column(Text, nullable=True, deferred=True)
    curves_json: Mapped[str | None] = mapped_column(Text, nullable=True, deferred=True)


class ExperimentOwnerRow(Base):
    """Which researcher account queued an experiment (queued with the admin token: none)."""

    __tablename__ = "experiment_owners"

    experiment_id: Mapped[str] = mapped_column(
        ForeignKey("experiments.id", ondelete="CASCADE"), primary_key=True
    )
    user_id: Mapped[str] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)


class ExperimentBlockRow(Base):
    """A finished block's curves (the resume checkpoint)."""

    __tablename__ = "experiment_blocks"
    __table_args__ = (Index("ix_experiment_blocks_name", "experiment_id", "name", unique=True),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    experiment_id: Mapped[str] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    name: Mapped[str] = mapped_column(String(120))
    finished_at: Mapped[float] = mapped_column(Float)
    data: Mapped[bytes] = mapped_column(LargeBinary)
    """``np.savez_compressed`` of cost, policy_cost, n_feedback ``(n_runs, n_rollouts)``."""


class ExperimentPlotRow(Base):
    """One PNG plot of a finished experiment."""

    __tablename__ = "experiment_plots"
    __table_args__ = (Index("ix_experiment_plots_name", "experiment_id", "name", unique=True),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    experiment_id: Mapped[str] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    name: Mapped[str] = mapped_column(String(120))
    """File stem, e.g. ``curves_eta0.2_policy``."""
    png: Mapped[bytes] = mapped_column(LargeBinary)


class SimulatedTeacherRow(Base):
    """A simulated teacher attached to a live teaching session (the session is simulated)."""

    __tablename__ = "simulated_teachers"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(
        ForeignKey("teaching_sessions.id", ondelete="CASCADE"), index=True
    )
    created_at: Mapped[float] = mapped_column(Float)
    client: Mapped[str] = mapped_column(String(64))
    """What drove it, e.g. ``coachlab-teacher/0.1.0``."""
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    """The teacher's parameters (eta, epsilon0, delay, rate, teacher policy, seed)."""


TABLES = (ExperimentRow, ExperimentBlockRow, ExperimentPlotRow, SimulatedTeacherRow)


def create_tables(engine: Engine) -> None:
    """Create this module's tables if missing (idempotent; other tables are left alone)."""
    Base.metadata.create_all(engine, tables=[t.__table__ for t in TABLES])  # type: ignore[misc]


def curves_to_bytes(curves: Curves) -> bytes:
    """Serialise a block's curves (compressed npz)."""
    buf = io.BytesIO()
    np.savez_compressed(
        buf, cost=curves.cost, policy_cost=curves.policy_cost, n_feedback=curves.n_feedback
    )
    return buf.getvalue()


def curves_from_bytes(data: bytes) -> Curves:
    """Inverse of :func:`curves_to_bytes`."""
    with np.load(io.BytesIO(data)) as npz:
        return Curves(npz["cost"], npz["policy_cost"], npz["n_feedback"])


class ExperimentStore:
    """Reads and writes experiments (every method opens its own short transaction)."""

    def __init__(self, engine: Engine) -> None:
        """Use ``engine`` (call :func:`create_tables` once before)."""
        self.engine = engine

    def add(self, row: ExperimentRow) -> None:
        """Insert a new experiment."""
        with Session(self.engine, expire_on_commit=False) as db:
            db.add(row)
            db.commit()

    def get(self, experiment_id: str) -> ExperimentRow | None:
        """An experiment (without its curves text) or None."""
        with Session(self.engine, expire_on_commit=False) as db:
            return db.get(ExperimentRow, experiment_id)

    def recent(self, limit: int = 100, owner: str | None = None) -> list[ExperimentRow]:
        """The newest experiments first; with ``owner`` (a user id), only that user's."""
        with Session(self.engine, expire_on_commit=False) as db:
            query = select(ExperimentRow)
            if owner is not None:
                query = query.join(
                    ExperimentOwnerRow, ExperimentOwnerRow.experiment_id == ExperimentRow.id
                ).where(ExperimentOwnerRow.user_id == owner)
            query = query.order_by(ExperimentRow.created_at.desc()).limit(limit)
            return list(db.scalars(query))

    def ids_with_status(self, statuses: tuple[str, ...]) -> list[str]:
        """Ids of experiments in any of ``statuses``, oldest first."""
        with Session(self.engine) as db:
            query = (
                select(ExperimentRow.id)
                .where(ExperimentRow.status.in_(statuses))
                .order_by(ExperimentRow.created_at)
            )
            return list(db.scalars(query))

    def set(self, experiment_id: str, **values: Any) -> None:
        """Update columns of an experiment."""
        with Session(self.engine) as db:
            db.execute(
                update(ExperimentRow).where(ExperimentRow.id == experiment_id).values(**values)
            )
            db.commit()

    def count_active(self) -> int:
        """Experiments queued or running."""
        return len(self.ids_with_status(ACTIVE))

    def save_block(self, experiment_id: str, name: str, curves: Curves, n_done: int) -> None:
        """Store a finished block and the experiment's rollouts done so far (one transaction)."""
        with Session(self.engine) as db:
            db.execute(
                delete(ExperimentBlockRow).where(
                    ExperimentBlockRow.experiment_id == experiment_id,
                    ExperimentBlockRow.name == name,
                )
            )
            db.add(
                ExperimentBlockRow(
                    experiment_id=experiment_id,
                    name=name,
                    finished_at=time.time(),
                    data=curves_to_bytes(curves),
                )
            )
            db.execute(
                update(ExperimentRow).where(ExperimentRow.id == experiment_id).values(done=n_done)
            )
            db.commit()

    def load_blocks(self, experiment_id: str) -> dict[str, Curves]:
        """Every stored block of an experiment by block name."""
        with Session(self.engine) as db:
            rows = db.execute(
                select(ExperimentBlockRow.name, ExperimentBlockRow.data).where(
                    ExperimentBlockRow.experiment_id == experiment_id
                )
            )
            return {name: curves_from_bytes(data) for name, data in rows}

    def save_results(self, experiment_id: str, results: Outputs) -> None:
        """Store a finished experiment's outputs and mark it done."""
        with Session(self.engine) as db:
            db.execute(
                delete(ExperimentPlotRow).where(ExperimentPlotRow.experiment_id == experiment_id)
            )
            for name, png in sorted(results.plots.items()):
                db.add(ExperimentPlotRow(experiment_id=experiment_id, name=name, png=png))
            db.execute(
                update(ExperimentRow)
                .where(ExperimentRow.id == experiment_id)
                .values(
                    status="done",
                    finished_at=time.time(),
                    curves_csv=results.curves_csv,
                    curves_json=results.curves_json,
                    summary=results.summary,
                    teacher_cost=results.summary["teacher_cost"],
                    wall_time=results.summary["wall_time_s"],
                    error=None,
                )
            )
            db.commit()

    def curves(self, experiment_id: str, fmt: str) -> str | None:
        """The stored curves as ``csv`` or ``json`` text (None if not stored)."""
        column = ExperimentRow.curves_csv if fmt == "csv" else ExperimentRow.curves_json
        with Session(self.engine) as db:
            return db.scalar(select(column).where(ExperimentRow.id == experiment_id))

    def plot_names(self, experiment_id: str) -> list[str]:
        """Names of an experiment's plots, sorted."""
        with Session(self.engine) as db:
            query = (
                select(ExperimentPlotRow.name)
                .where(ExperimentPlotRow.experiment_id == experiment_id)
                .order_by(ExperimentPlotRow.name)
            )
            return list(db.scalars(query))

    def plot(self, experiment_id: str, name: str) -> bytes | None:
        """A plot's PNG bytes or None."""
        with Session(self.engine) as db:
            return db.scalar(
                select(ExperimentPlotRow.png).where(
                    ExperimentPlotRow.experiment_id == experiment_id,
                    ExperimentPlotRow.name == name,
                )
            )

    # ------------------------------------------------------------------ simulated teachers

    def mark_simulated(self, session_id: str, client: str, config: Mapping[str, Any]) -> float:
        """Record that a simulated teacher drives a session; returns the time stamped."""
        now = time.time()
        with Session(self.engine) as db:
            db.add(
                SimulatedTeacherRow(
                    session_id=session_id, created_at=now, client=client, config=dict(config)
                )
            )
            db.commit()
        return now

    def simulated_teachers(self, session_id: str) -> list[SimulatedTeacherRow]:
        """The simulated teachers recorded for a session, oldest first (empty: a person)."""
        with Session(self.engine, expire_on_commit=False) as db:
            query = (
                select(SimulatedTeacherRow)
                .where(SimulatedTeacherRow.session_id == session_id)
                .order_by(SimulatedTeacherRow.created_at)
            )
            return list(db.scalars(query))


def simulated_session_ids(engine: Engine) -> set[str]:
    """Ids of every session a simulated teacher drove (for logs and exports)."""
    with Session(engine) as db:
        return set(db.scalars(select(SimulatedTeacherRow.session_id).distinct()))
