"""API keys: salted HMAC hashes, a random lookup id, expiry; no prefix taken from a chosen key.

Rows made before this keep their sha256 (`scheme` sha256) and keep working: the service checks
them as before and rewrites each to the salted scheme on its first successful use (the plain key
is needed for that, so this migration cannot do it). The prefix of a key whose value an operator
chose (the bootstrap key, or any key not made by the service) was its first 8 characters; it is
replaced by a random one here. Only ADD COLUMN and CREATE INDEX on the way up, so SQLite does not
rebuild the table (a rebuild would drop the idempotency records that reference it).

Downgrade: the salted rows cannot be turned back into sha256, so they are revoked (an older
service would not recognise them anyway); the bootstrap key is created again at the next start.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-20 09:00:00
"""

from __future__ import annotations

import base64
import secrets

import sqlalchemy as sa
from alembic import op

revision = '0004'
down_revision = '0003'
branch_labels = None
depends_on = None

api_keys = sa.table('api_keys', sa.column('id', sa.Integer), sa.column('prefix', sa.String),
                    sa.column('label', sa.String), sa.column('scheme', sa.String), sa.column('revoked', sa.Boolean))


def _random_prefix() -> str:
    """The shape app/registry/keys.py gives a chosen key's prefix (copied: migrations do not import the app)."""
    return "op_" + base64.b32encode(secrets.token_bytes(5)).decode().lower()


def upgrade() -> None:
    with op.batch_alter_table('api_keys', schema=None) as batch_op:
        batch_op.add_column(sa.Column('salt', sa.String(length=32), nullable=True))
        batch_op.add_column(sa.Column('scheme', sa.String(length=16), server_default='sha256', nullable=False))
        batch_op.add_column(sa.Column('lookup_id', sa.String(length=16), nullable=True))
        batch_op.add_column(sa.Column('expires_at', sa.DateTime(timezone=True), nullable=True))
        batch_op.create_index(batch_op.f('ix_api_keys_lookup_id'), ['lookup_id'], unique=True)
    conn = op.get_bind()
    # keys the service made start "rk_" and their prefix is 5 of 43 random characters; any other
    # prefix (the bootstrap key's above all) was the start of a secret an operator chose
    chosen = conn.execute(sa.select(api_keys.c.id).where(
        sa.or_(api_keys.c.label == 'bootstrap', sa.not_(api_keys.c.prefix.startswith('rk_'))))).scalars().all()
    for key_id in chosen:
        conn.execute(api_keys.update().where(api_keys.c.id == key_id).values(prefix=_random_prefix()))


def downgrade() -> None:
    op.get_bind().execute(api_keys.update().where(api_keys.c.scheme != 'sha256').values(revoked=True))
    with op.batch_alter_table('api_keys', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_api_keys_lookup_id'))
        batch_op.drop_column('expires_at')
        batch_op.drop_column('lookup_id')
        batch_op.drop_column('scheme')
        batch_op.drop_column('salt')
