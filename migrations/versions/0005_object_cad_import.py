"""Objects: the import report of the CAD file an object was read from (null for JSON geometry).

Only ADD COLUMN on the way up, so SQLite does not rebuild the table.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-27 09:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('objects', schema=None) as batch_op:
        batch_op.add_column(sa.Column('cad_import', sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('objects', schema=None) as batch_op:
        batch_op.drop_column('cad_import')
