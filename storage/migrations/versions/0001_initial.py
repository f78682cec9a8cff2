"""Initial schema: the tables of release 0.1 (which made them with ``create_all``).

Revision ID: 0001
Revises:
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:  # noqa: C901 - one branch per table
    """Create release 0.1's tables; on a database release 0.1 made, only the missing ones.

    Release 0.1 built its schema with ``create_all`` and no revision, and created the
    experiment tables only once the experiment service started: such a database already has
    some or all of these tables (with this very shape), so each is created only if absent.
    """
    existing = set(sa.inspect(op.get_bind()).get_table_names())
    if "experiments" not in existing:
        op.create_table(
            "experiments",
            sa.Column("id", sa.String(length=32), nullable=False),
            sa.Column("created_at", sa.Float(), nullable=False),
            sa.Column("started_at", sa.Float(), nullable=True),
            sa.Column("finished_at", sa.Float(), nullable=True),
            sa.Column("status", sa.String(length=16), nullable=False),
            sa.Column("spec", sa.JSON(), nullable=False),
            sa.Column("spec_key", sa.String(length=16), nullable=False),
            sa.Column("executor", sa.String(length=16), nullable=False),
            sa.Column("executor_address", sa.String(length=200), nullable=True),
            sa.Column("code_version", sa.String(length=64), nullable=False),
            sa.Column("done", sa.Integer(), nullable=False),
            sa.Column("total", sa.Integer(), nullable=False),
            sa.Column("error", sa.Text(), nullable=True),
            sa.Column("n_resumes", sa.Integer(), nullable=False),
            sa.Column("wall_time", sa.Float(), nullable=True),
            sa.Column("teacher_cost", sa.Float(), nullable=True),
            sa.Column("summary", sa.JSON(), nullable=True),
            sa.Column("curves_csv", sa.Text(), nullable=True),
            sa.Column("curves_json", sa.Text(), nullable=True),
            sa.PrimaryKeyConstraint("id"),
        )
        with op.batch_alter_table("experiments", schema=None) as batch_op:
            batch_op.create_index(batch_op.f("ix_experiments_status"), ["status"], unique=False)
    if "schema_info" not in existing:
        op.create_table(
            "schema_info",
            sa.Column("id", sa.Integer(), nullable=False),
            sa.Column("version", sa.Integer(), nullable=False),
            sa.PrimaryKeyConstraint("id"),
        )
    if "studies" not in existing:
        op.create_table(
            "studies",
            sa.Column("id", sa.String(length=32), nullable=False),
            sa.Column("name", sa.String(length=120), nullable=False),
            sa.Column("created_at", sa.Float(), nullable=False),
            sa.Column("updated_at", sa.Float(), nullable=False),
            sa.Column("status", sa.String(length=16), nullable=False),
            sa.Column("seed", sa.Integer(), nullable=False),
            sa.Column("definition", sa.JSON(), nullable=False),
            sa.Column("code_version", sa.String(length=64), nullable=False),
            sa.PrimaryKeyConstraint("id"),
            sa.UniqueConstraint("name"),
        )
    if "teaching_sessions" not in existing:
        op.create_table(
            "teaching_sessions",
            sa.Column("id", sa.String(length=32), nullable=False),
            sa.Column("created_at", sa.Float(), nullable=False),
            sa.Column("task", sa.String(length=32), nullable=False),
            sa.Column("agent", sa.String(length=32), nullable=False),
            sa.Column("mode", sa.String(length=16), nullable=False),
            sa.Column("seed", sa.Integer(), nullable=False),
            sa.Column("config", sa.JSON(), nullable=False),
            sa.Column("code_version", sa.String(length=64), nullable=False),
            sa.Column("status", sa.String(length=16), nullable=False),
            sa.Column("ended_at", sa.Float(), nullable=True),
            sa.Column("n_episodes", sa.Integer(), nullable=False),
            sa.Column("study_id", sa.String(length=32), nullable=True),
            sa.Column("condition", sa.String(length=64), nullable=True),
            sa.Column("participant_id", sa.String(length=32), nullable=True),
            sa.PrimaryKeyConstraint("id"),
        )
        with op.batch_alter_table("teaching_sessions", schema=None) as batch_op:
            batch_op.create_index(
                batch_op.f("ix_teaching_sessions_participant_id"), ["participant_id"], unique=False
            )
            batch_op.create_index(
                batch_op.f("ix_teaching_sessions_study_id"), ["study_id"], unique=False
            )
    if "control_events" not in existing:
        op.create_table(
            "control_events",
            sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
            sa.Column("session_id", sa.String(length=32), nullable=False),
            sa.Column("seq", sa.Integer(), nullable=False),
            sa.Column("frame_id", sa.Integer(), nullable=False),
            sa.Column("i_episode", sa.Integer(), nullable=False),
            sa.Column("step", sa.Integer(), nullable=False),
            sa.Column("action", sa.String(length=16), nullable=False),
            sa.Column("value", sa.Text(), nullable=True),
            sa.Column("source", sa.String(length=8), nullable=False),
            sa.Column("server_time", sa.Float(), nullable=True),
            sa.ForeignKeyConstraint(["session_id"], ["teaching_sessions.id"], ondelete="CASCADE"),
            sa.PrimaryKeyConstraint("id"),
        )
        with op.batch_alter_table("control_events", schema=None) as batch_op:
            batch_op.create_index("ix_control_session_seq", ["session_id", "seq"], unique=False)
    if "episodes" not in existing:
        op.create_table(
            "episodes",
            sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
            sa.Column("session_id", sa.String(length=32), nullable=False),
            sa.Column("i_episode", sa.Integer(), nullable=False),
            sa.Column("cost", sa.Float(), nullable=False),
            sa.Column("n_steps", sa.Integer(), nullable=False),
            sa.Column("reason", sa.String(length=16), nullable=False),
            sa.Column("mode", sa.String(length=16), nullable=False),
            sa.Column("phase", sa.String(length=16), nullable=False),
            sa.Column("n_feedback", sa.Integer(), nullable=False),
            sa.Column("frame_id", sa.Integer(), nullable=False),
            sa.Column("ended_at", sa.Float(), nullable=False),
            sa.Column("theta", sa.JSON(), nullable=False),
            sa.ForeignKeyConstraint(["session_id"], ["teaching_sessions.id"], ondelete="CASCADE"),
            sa.PrimaryKeyConstraint("id"),
        )
        with op.batch_alter_table("episodes", schema=None) as batch_op:
            batch_op.create_index(
                "ix_episodes_session_episode", ["session_id", "i_episode"], unique=True
            )
    if "experiment_blocks" not in existing:
        op.create_table(
            "experiment_blocks",
            sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
            sa.Column("experiment_id", sa.String(length=32), nullable=False),
            sa.Column("name", sa.String(length=120), nullable=False),
            sa.Column("finished_at", sa.Float(), nullable=False),
            sa.Column("data", sa.LargeBinary(), nullable=False),
            sa.ForeignKeyConstraint(["experiment_id"], ["experiments.id"], ondelete="CASCADE"),
            sa.PrimaryKeyConstraint("id"),
        )
        with op.batch_alter_table("experiment_blocks", schema=None) as batch_op:
            batch_op.create_index(
                "ix_experiment_blocks_name", ["experiment_id", "name"], unique=True
            )
    if "experiment_plots" not in existing:
        op.create_table(
            "experiment_plots",
            sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
            sa.Column("experiment_id", sa.String(length=32), nullable=False),
            sa.Column("name", sa.String(length=120), nullable=False),
            sa.Column("png", sa.LargeBinary(), nullable=False),
            sa.ForeignKeyConstraint(["experiment_id"], ["experiments.id"], ondelete="CASCADE"),
            sa.PrimaryKeyConstraint("id"),
        )
        with op.batch_alter_table("experiment_plots", schema=None) as batch_op:
            batch_op.create_index(
                "ix_experiment_plots_name", ["experiment_id", "name"], unique=True
            )
    if "feedback_events" not in existing:
        op.create_table(
            "feedback_events",
            sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
            sa.Column("session_id", sa.String(length=32), nullable=False),
            sa.Column("seq", sa.Integer(), nullable=False),
            sa.Column("frame_id", sa.Integer(), nullable=False),
            sa.Column("i_episode", sa.Integer(), nullable=False),
            sa.Column("step", sa.Integer(), nullable=False),
            sa.Column("server_time", sa.Float(), nullable=True),
            sa.Column("client_time", sa.Float(), nullable=True),
            sa.Column("seen_frame_id", sa.Integer(), nullable=True),
            sa.Column("key", sa.String(length=32), nullable=False),
            sa.Column("kind", sa.String(length=8), nullable=False),
            sa.Column("h", sa.JSON(), nullable=False),
            sa.Column("is_applied", sa.Boolean(), nullable=False),
            sa.Column("reason", sa.String(length=16), nullable=True),
            sa.ForeignKeyConstraint(["session_id"], ["teaching_sessions.id"], ondelete="CASCADE"),
            sa.PrimaryKeyConstraint("id"),
        )
        with op.batch_alter_table("feedback_events", schema=None) as batch_op:
            batch_op.create_index("ix_feedback_session_seq", ["session_id", "seq"], unique=False)
    if "participants" not in existing:
        op.create_table(
            "participants",
            sa.Column("id", sa.String(length=32), nullable=False),
            sa.Column("study_id", sa.String(length=32), nullable=False),
            sa.Column("i_participant", sa.Integer(), nullable=False),
            sa.Column("label", sa.String(length=64), nullable=False),
            sa.Column("token_hash", sa.String(length=64), nullable=False),
            sa.Column("created_at", sa.Float(), nullable=False),
            sa.Column("expires_at", sa.Float(), nullable=True),
            sa.Column("order", sa.JSON(), nullable=False),
            sa.Column("seed", sa.Integer(), nullable=False),
            sa.Column("status", sa.String(length=16), nullable=False),
            sa.Column("i_step", sa.Integer(), nullable=False),
            sa.Column("consented_at", sa.Float(), nullable=True),
            sa.Column("completed_at", sa.Float(), nullable=True),
            sa.ForeignKeyConstraint(["study_id"], ["studies.id"], ondelete="CASCADE"),
            sa.PrimaryKeyConstraint("id"),
            sa.UniqueConstraint("token_hash"),
        )
        with op.batch_alter_table("participants", schema=None) as batch_op:
            batch_op.create_index(
                "ix_participants_study_index", ["study_id", "i_participant"], unique=False
            )
    if "simulated_teachers" not in existing:
        op.create_table(
            "simulated_teachers",
            sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
            sa.Column("session_id", sa.String(length=32), nullable=False),
            sa.Column("created_at", sa.Float(), nullable=False),
            sa.Column("client", sa.String(length=64), nullable=False),
            sa.Column("config", sa.JSON(), nullable=False),
            sa.ForeignKeyConstraint(["session_id"], ["teaching_sessions.id"], ondelete="CASCADE"),
            sa.PrimaryKeyConstraint("id"),
        )
        with op.batch_alter_table("simulated_teachers", schema=None) as batch_op:
            batch_op.create_index(
                batch_op.f("ix_simulated_teachers_session_id"), ["session_id"], unique=False
            )
    if "step_samples" not in existing:
        op.create_table(
            "step_samples",
            sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
            sa.Column("session_id", sa.String(length=32), nullable=False),
            sa.Column("frame_id", sa.Integer(), nullable=False),
            sa.Column("i_episode", sa.Integer(), nullable=False),
            sa.Column("step", sa.Integer(), nullable=False),
            sa.Column("state", sa.JSON(), nullable=False),
            sa.Column("action", sa.JSON(), nullable=False),
            sa.Column("h", sa.JSON(), nullable=False),
            sa.Column("cost_so_far", sa.Float(), nullable=False),
            sa.ForeignKeyConstraint(["session_id"], ["teaching_sessions.id"], ondelete="CASCADE"),
            sa.PrimaryKeyConstraint("id"),
        )
        with op.batch_alter_table("step_samples", schema=None) as batch_op:
            batch_op.create_index(
                "ix_samples_session_frame", ["session_id", "frame_id"], unique=False
            )
    if "study_events" not in existing:
        op.create_table(
            "study_events",
            sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
            sa.Column("study_id", sa.String(length=32), nullable=False),
            sa.Column("at", sa.Float(), nullable=False),
            sa.Column("kind", sa.String(length=16), nullable=False),
            sa.Column("participant_label", sa.String(length=64), nullable=True),
            sa.Column("detail", sa.JSON(), nullable=False),
            sa.ForeignKeyConstraint(["study_id"], ["studies.id"], ondelete="CASCADE"),
            sa.PrimaryKeyConstraint("id"),
        )
    if "questionnaire_responses" not in existing:
        op.create_table(
            "questionnaire_responses",
            sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
            sa.Column("study_id", sa.String(length=32), nullable=False),
            sa.Column("participant_id", sa.String(length=32), nullable=False),
            sa.Column("questionnaire", sa.String(length=64), nullable=False),
            sa.Column("kind", sa.String(length=16), nullable=False),
            sa.Column("condition", sa.String(length=64), nullable=True),
            sa.Column("i_step", sa.Integer(), nullable=False),
            sa.Column("score", sa.Float(), nullable=True),
            sa.Column("submitted_at", sa.Float(), nullable=False),
            sa.ForeignKeyConstraint(["participant_id"], ["participants.id"], ondelete="CASCADE"),
            sa.ForeignKeyConstraint(["study_id"], ["studies.id"], ondelete="CASCADE"),
            sa.PrimaryKeyConstraint("id"),
        )
        with op.batch_alter_table("questionnaire_responses", schema=None) as batch_op:
            batch_op.create_index(
                batch_op.f("ix_questionnaire_responses_participant_id"),
                ["participant_id"],
                unique=False,
            )
    if "study_runs" not in existing:
        op.create_table(
            "study_runs",
            sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
            sa.Column("study_id", sa.String(length=32), nullable=False),
            sa.Column("participant_id", sa.String(length=32), nullable=False),
            sa.Column("session_id", sa.String(length=32), nullable=False),
            sa.Column("condition", sa.String(length=64), nullable=False),
            sa.Column("i_step", sa.Integer(), nullable=False),
            sa.Column("position", sa.Integer(), nullable=False),
            sa.Column("is_practice", sa.Boolean(), nullable=False),
            sa.Column("seed", sa.Integer(), nullable=False),
            sa.Column("started_at", sa.Float(), nullable=False),
            sa.Column("ended_at", sa.Float(), nullable=True),
            sa.Column("status", sa.String(length=16), nullable=False),
            sa.ForeignKeyConstraint(["participant_id"], ["participants.id"], ondelete="CASCADE"),
            sa.ForeignKeyConstraint(["study_id"], ["studies.id"], ondelete="CASCADE"),
            sa.PrimaryKeyConstraint("id"),
            sa.UniqueConstraint("session_id"),
        )
        with op.batch_alter_table("study_runs", schema=None) as batch_op:
            batch_op.create_index(
                batch_op.f("ix_study_runs_participant_id"), ["participant_id"], unique=False
            )
    if "questionnaire_answers" not in existing:
        op.create_table(
            "questionnaire_answers",
            sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
            sa.Column("response_id", sa.Integer(), nullable=False),
            sa.Column("participant_id", sa.String(length=32), nullable=False),
            sa.Column("item", sa.String(length=64), nullable=False),
            sa.Column("value", sa.Text(), nullable=False),
            sa.ForeignKeyConstraint(["participant_id"], ["participants.id"], ondelete="CASCADE"),
            sa.ForeignKeyConstraint(
                ["response_id"], ["questionnaire_responses.id"], ondelete="CASCADE"
            ),
            sa.PrimaryKeyConstraint("id"),
        )
        with op.batch_alter_table("questionnaire_answers", schema=None) as batch_op:
            batch_op.create_index(
                batch_op.f("ix_questionnaire_answers_participant_id"),
                ["participant_id"],
                unique=False,
            )
            batch_op.create_index(
                batch_op.f("ix_questionnaire_answers_response_id"), ["response_id"], unique=False
            )
    info = sa.table("schema_info", sa.column("id", sa.Integer), sa.column("version", sa.Integer))
    if op.get_bind().execute(sa.select(sa.func.count()).select_from(info)).scalar() == 0:
        op.bulk_insert(info, [{"id": 1, "version": 1}])


def downgrade() -> None:
    """Undo this revision."""
    with op.batch_alter_table("questionnaire_answers", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_questionnaire_answers_response_id"))
        batch_op.drop_index(batch_op.f("ix_questionnaire_answers_participant_id"))

    op.drop_table("questionnaire_answers")
    with op.batch_alter_table("study_runs", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_study_runs_participant_id"))

    op.drop_table("study_runs")
    with op.batch_alter_table("questionnaire_responses", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_questionnaire_responses_participant_id"))

    op.drop_table("questionnaire_responses")
    op.drop_table("study_events")
    with op.batch_alter_table("step_samples", schema=None) as batch_op:
        batch_op.drop_index("ix_samples_session_frame")

    op.drop_table("step_samples")
    with op.batch_alter_table("simulated_teachers", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_simulated_teachers_session_id"))

    op.drop_table("simulated_teachers")
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.drop_index("ix_participants_study_index")

    op.drop_table("participants")
    with op.batch_alter_table("feedback_events", schema=None) as batch_op:
        batch_op.drop_index("ix_feedback_session_seq")

    op.drop_table("feedback_events")
    with op.batch_alter_table("experiment_plots", schema=None) as batch_op:
        batch_op.drop_index("ix_experiment_plots_name")

    op.drop_table("experiment_plots")
    with op.batch_alter_table("experiment_blocks", schema=None) as batch_op:
        batch_op.drop_index("ix_experiment_blocks_name")

    op.drop_table("experiment_blocks")
    with op.batch_alter_table("episodes", schema=None) as batch_op:
        batch_op.drop_index("ix_episodes_session_episode")

    op.drop_table("episodes")
    with op.batch_alter_table("control_events", schema=None) as batch_op:
        batch_op.drop_index("ix_control_session_seq")

    op.drop_table("control_events")
    with op.batch_alter_table("teaching_sessions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_teaching_sessions_study_id"))
        batch_op.drop_index(batch_op.f("ix_teaching_sessions_participant_id"))

    op.drop_table("teaching_sessions")
    op.drop_table("studies")
    op.drop_table("schema_info")
    with op.batch_alter_table("experiments", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_experiments_status"))

    op.drop_table("experiments")
