"""Study flow: the study file's source, recruitment-platform ids, time budgets, unique indices.

Every new column is nullable (rows from before keep NULL). The participant index becomes unique
per study; a database where a race gave two participants one index (the reason for the unique
index) is refused with the participants to fix, rather than silently renumbered.

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    """Add the columns; check, then make the participant indices unique."""
    duplicates = op.get_bind().execute(sa.text(
        "SELECT study_id, i_participant, COUNT(*) FROM participants "
        "GROUP BY study_id, i_participant HAVING COUNT(*) > 1"
    )).all()  # fmt: skip
    if duplicates:
        raise RuntimeError(
            "participants share an index within a study (study_id, i_participant, count): "
            f"{duplicates}; give each a distinct i_participant, then upgrade again"
        )
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.add_column(sa.Column("step_started_at", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("external_id", sa.String(length=128), nullable=True))
        batch_op.add_column(sa.Column("external_study_id", sa.String(length=128), nullable=True))
        batch_op.add_column(sa.Column("external_session_id", sa.String(length=128), nullable=True))
        batch_op.add_column(sa.Column("completion_code", sa.String(length=64), nullable=True))
        batch_op.drop_index(batch_op.f("ix_participants_study_index"))
        batch_op.create_index(
            "ix_participants_study_index", ["study_id", "i_participant"], unique=True
        )
        batch_op.create_index(
            "ix_participants_study_external", ["study_id", "external_id"], unique=True
        )

    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("source", sa.Text(), nullable=True))

    with op.batch_alter_table("study_runs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("running_s", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("budget_reached_at", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("budget_frame_id", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("budget_i_episode", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("budget_step", sa.Integer(), nullable=True))


def downgrade() -> None:
    """Undo this revision (the new columns' data is dropped)."""
    with op.batch_alter_table("study_runs", schema=None) as batch_op:
        batch_op.drop_column("budget_step")
        batch_op.drop_column("budget_i_episode")
        batch_op.drop_column("budget_frame_id")
        batch_op.drop_column("budget_reached_at")
        batch_op.drop_column("running_s")

    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.drop_column("source")

    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.drop_index("ix_participants_study_external")
        batch_op.drop_index("ix_participants_study_index")
        batch_op.create_index(
            batch_op.f("ix_participants_study_index"), ["study_id", "i_participant"], unique=False
        )
        batch_op.drop_column("completion_code")
        batch_op.drop_column("external_session_id")
        batch_op.drop_column("external_study_id")
        batch_op.drop_column("external_id")
        batch_op.drop_column("step_started_at")
