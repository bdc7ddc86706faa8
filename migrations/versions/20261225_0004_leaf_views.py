"""leaf_views: the leaf tracks a scan could not see (out of the image, or hidden behind a nearer surface)

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-25 15:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

import service.db.base

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "leaf_views",
        sa.Column("id", sa.String(length=32), primary_key=True),
        sa.Column(
            "farm_id", sa.String(length=32), sa.ForeignKey("farms.id", ondelete="CASCADE"), nullable=False
        ),
        sa.Column(
            "plant_id", sa.String(length=32), sa.ForeignKey("plants.id", ondelete="CASCADE"), nullable=False
        ),
        sa.Column(
            "scan_id", sa.String(length=32), sa.ForeignKey("scans.id", ondelete="CASCADE"), nullable=False
        ),
        sa.Column(
            "leaf_id", sa.String(length=32), sa.ForeignKey("leaves.id", ondelete="CASCADE"), nullable=False
        ),
        sa.Column("captured_at", service.db.base.UTCDateTime(timezone=True), nullable=False),
        sa.Column("view", sa.String(length=16), nullable=False),
        sa.UniqueConstraint("scan_id", "leaf_id"),
    )
    op.create_index("ix_leaf_views_farm_id", "leaf_views", ["farm_id"])
    op.create_index("ix_leaf_views_leaf_captured", "leaf_views", ["leaf_id", "captured_at"])


def downgrade() -> None:
    op.drop_index("ix_leaf_views_leaf_captured", table_name="leaf_views")
    op.drop_index("ix_leaf_views_farm_id", table_name="leaf_views")
    op.drop_table("leaf_views")
