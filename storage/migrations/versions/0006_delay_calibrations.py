"""Delay calibrations: per-participant reaction delay (issue 14).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-17 04:17:34.904795
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Apply this revision."""
    op.create_table(
        "delay_calibrations",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("session_id", sa.String(length=32), nullable=False),
        sa.Column("study_id", sa.String(length=32), nullable=True),
        sa.Column("participant_id", sa.String(length=32), nullable=True),
        sa.Column("created_at", sa.Float(), nullable=False),
        sa.Column("completed_at", sa.Float(), nullable=True),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("seed", sa.Integer(), nullable=False),
        sa.Column("foreperiods_ms", sa.JSON(), nullable=False),
        sa.Column("trials", sa.JSON(), nullable=False),
        sa.Column("frame_ms", sa.Float(), nullable=True),
        sa.Column("median_s", sa.Float(), nullable=True),
        sa.Column("spread_s", sa.Float(), nullable=True),
        sa.Column("n_used", sa.Integer(), nullable=True),
        sa.Column("n_anticipations", sa.Integer(), nullable=True),
        sa.Column("n_misses", sa.Integer(), nullable=True),
        sa.Column("n_outliers", sa.Integer(), nullable=True),
        sa.Column("method", sa.String(length=64), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("delay_calibrations", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_delay_calibrations_participant_id"), ["participant_id"], unique=False
        )
        batch_op.create_index(
            batch_op.f("ix_delay_calibrations_session_id"), ["session_id"], unique=False
        )
        batch_op.create_index(
            batch_op.f("ix_delay_calibrations_study_id"), ["study_id"], unique=False
        )


def downgrade() -> None:
    """Undo this revision."""
    with op.batch_alter_table("delay_calibrations", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_delay_calibrations_study_id"))
        batch_op.drop_index(batch_op.f("ix_delay_calibrations_session_id"))
        batch_op.drop_index(batch_op.f("ix_delay_calibrations_participant_id"))

    op.drop_table("delay_calibrations")
