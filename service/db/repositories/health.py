"""The readiness probe's database check."""

from __future__ import annotations

from sqlalchemy import text

from service.db.session import get_engine


def ping(url: str) -> None:
    """Run ``SELECT 1`` on a pooled connection; raises when the database is unreachable."""
    with get_engine(url).connect() as conn:
        conn.execute(text("SELECT 1"))
