"""scans: the worker's lease (lease_owner, lease_expires_at) and the outbox of its message (last_sent_at,
send_count)

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-25 14:10:00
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
    with op.batch_alter_table("scans") as batch:
        batch.add_column(sa.Column("lease_owner", sa.String(length=200), nullable=True))
        batch.add_column(sa.Column("lease_expires_at", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("last_sent_at", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("send_count", sa.Integer(), server_default=sa.text("0"), nullable=False))


def downgrade() -> None:
    with op.batch_alter_table("scans") as batch:
        batch.drop_column("send_count")
        batch.drop_column("last_sent_at")
        batch.drop_column("lease_expires_at")
        batch.drop_column("lease_owner")
