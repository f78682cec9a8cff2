"""Inputs logged once: (session_id, seq) unique in feedback_events and control_events.

A batch the writer re-sent after a writer death could log an input twice before this; such
duplicates (same session and seq, so the same input) are dropped, the first row kept, before
the unique indexes are built.

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

TABLES = (
    ("feedback_events", "ix_feedback_session_seq"),
    ("control_events", "ix_control_session_seq"),
)


def upgrade() -> None:
    """Drop duplicated inputs, then make the (session_id, seq) indexes unique."""
    for table, index in TABLES:
        op.execute(
            sa.text(
                f"DELETE FROM {table} WHERE id NOT IN "
                f"(SELECT MIN(id) FROM {table} GROUP BY session_id, seq)"
            )
        )
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.drop_index(index)
            batch_op.create_index(index, ["session_id", "seq"], unique=True)


def downgrade() -> None:
    """Make the indexes plain again (dropped duplicates are not restored)."""
    for table, index in TABLES:
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.drop_index(index)
            batch_op.create_index(index, ["session_id", "seq"], unique=False)
