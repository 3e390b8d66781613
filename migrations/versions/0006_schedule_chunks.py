"""Schedule chunks: the schedule search's episodes shared out over the cluster's workers (issue 21).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-17 13:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('schedule_chunks',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('job_id', sa.Integer(), nullable=False),
    sa.Column('digest', sa.String(length=64), nullable=False),
    sa.Column('spec', sa.JSON(), nullable=False),
    sa.Column('claimed_by', sa.String(length=120), nullable=True),
    sa.Column('renewed_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('records', sa.JSON(), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id'),
    sa.UniqueConstraint('job_id', 'digest', name='uq_schedule_chunks_job_digest')
    )
    with op.batch_alter_table('schedule_chunks', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_schedule_chunks_job_id'), ['job_id'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('schedule_chunks', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_schedule_chunks_job_id'))
    op.drop_table('schedule_chunks')
