"""Job leases (the pipeline's claim on a job) and at most one controller per job.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13 03:45:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('lease_owner', sa.String(length=120), nullable=True))
        batch_op.add_column(sa.Column('lease_expires_at', sa.DateTime(timezone=True), nullable=True))
    with op.batch_alter_table('controllers', schema=None) as batch_op:
        batch_op.create_unique_constraint(batch_op.f('uq_controllers_parent_job_id'), ['parent_job_id'])


def downgrade() -> None:
    with op.batch_alter_table('controllers', schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f('uq_controllers_parent_job_id'), type_='unique')
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_column('lease_expires_at')
        batch_op.drop_column('lease_owner')
