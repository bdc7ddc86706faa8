"""Queries on alerts: the farm's list, the open alert of a dedupe key, reported disappearances."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.db.models import Alert


def get(s: Session, farm_id: str, alert_id: str) -> Alert | None:
    """The alert, or None when there is none of that id in the farm."""
    a = s.get(Alert, alert_id)
    return a if a is not None and a.farm_id == farm_id else None


def of_farm(s: Session, farm_id: str, *, status: str | None = None, plant_id: str | None = None,
            kind: str | None = None, limit: int = 200) -> list[Alert]:
    """The farm's alerts, newest first, optionally of one status, plant or kind."""
    q = select(Alert).where(Alert.farm_id == farm_id).order_by(Alert.created_at.desc()).limit(limit)
    if status:
        q = q.where(Alert.status == status)
    if plant_id:
        q = q.where(Alert.plant_id == plant_id)
    if kind:
        q = q.where(Alert.kind == kind)
    return list(s.scalars(q))


def open_id(s: Session, farm_id: str, dedupe_key: str) -> str | None:
    """The id of the farm's open alert with that dedupe key, if there is one."""
    return s.scalar(select(Alert.id).where(Alert.farm_id == farm_id, Alert.dedupe_key == dedupe_key,
                                           Alert.status == "open"))  # fmt: skip


def add(s: Session, alert: Alert) -> Alert:
    """Store a new alert (flushed: it has its id; the partial unique index on open dedupe keys checks it)."""
    s.add(alert)
    s.flush()
    return alert


def last_disappearance(s: Session, plant_id: str) -> dict[str | None, datetime]:
    """Leaf id -> when a ``leaf_disappeared`` alert was last raised for it (any status)."""
    rows = s.execute(select(Alert.leaf_id, func.max(Alert.created_at)).where(
        Alert.plant_id == plant_id, Alert.kind == "leaf_disappeared").group_by(Alert.leaf_id)).tuples()
    return dict(rows.all())


def count_open(s: Session, farm_id: str) -> int:
    return int(s.scalar(select(func.count()).select_from(Alert).where(Alert.farm_id == farm_id,
                                                                      Alert.status == "open")) or 0)
