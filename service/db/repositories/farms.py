"""Queries on farms."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.db.models import Farm


def every(s: Session) -> list[Farm]:
    """All farms (the periodic jobs go through them one by one)."""
    return list(s.scalars(select(Farm)))
