"""Queries on scans: a scan's place in its plant's sequence, stuck scans, scan lists and a scan's leaves."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.core.alerts import visit_index
from service.db.base import utcnow
from service.db.models import Leaf, LeafObservation, Plant, Scan


def scan_index(s: Session, plant_id: str, captured_at: datetime, visit_minutes: float = 0.0) -> int:
    """0-based index of a scan in its plant's chronological sequence: the number of its scans before it, or
    with ``visit_minutes`` > 0 (``AlertRules.visit_minutes``) the index of its visit (scans within that many
    minutes of a visit's first scan are one visit, :func:`service.core.alerts.visit_index`)."""
    if visit_minutes <= 0:
        return int(
            s.scalar(select(func.count()).select_from(Scan).where(Scan.plant_id == plant_id,
                                                                  Scan.captured_at < captured_at)) or 0
        )  # fmt: skip
    return visit_index([*scan_times_before(s, plant_id, captured_at), captured_at], visit_minutes)[-1]


def latest_scan_index(s: Session, plant_id: str, visit_minutes: float = 0.0) -> int:
    """:func:`scan_index` of the plant's latest scan (-1 without scans; scans dated in the future do not
    count)."""
    if visit_minutes <= 0:
        return scan_index(s, plant_id, utcnow()) - 1
    times = scan_times_before(s, plant_id, utcnow())
    return visit_index(times, visit_minutes)[-1] if times else -1


def scan_times_before(s: Session, plant_id: str, before: datetime) -> list[datetime]:
    """captured_at of the plant's scans before ``before``, oldest first."""
    return list(s.scalars(select(Scan.captured_at).where(Scan.plant_id == plant_id, Scan.captured_at < before)
                          .order_by(Scan.captured_at)))  # fmt: skip


def stuck_scans(s: Session, updated_before: datetime, limit: int = 500) -> list[Scan]:
    """Scans still queued or processing that were last updated before ``updated_before``."""
    return list(s.scalars(select(Scan).where(Scan.status.in_(("queued", "processing")),
                                             Scan.updated_at < updated_before).limit(limit)))  # fmt: skip


def last_capture_by_plant(s: Session, farm_id: str) -> list[tuple[str, datetime]]:
    """(plant id, latest captured_at) of each plant of the farm that has scans."""
    rows = s.execute(
        select(Plant.id, func.max(Scan.captured_at)).join(Scan, Scan.plant_id == Plant.id)
        .where(Plant.farm_id == farm_id).group_by(Plant.id)
    ).tuples().all()  # fmt: skip
    return list(rows)


def plant_scans(s: Session, plant_id: str) -> list[Scan]:
    """The plant's scans, latest capture first."""
    return list(s.scalars(select(Scan).where(Scan.plant_id == plant_id).order_by(Scan.captured_at.desc())))


def recent_scans(s: Session, farm_id: str, *, active: bool, limit: int) -> list[tuple[Scan, str]]:
    """(scan, plant code) of the farm's newest scans over all plants (latest capture first); ``active``: only
    scans still queued or processing."""
    q = (
        select(Scan, Plant.code)
        .join(Plant, Plant.id == Scan.plant_id)
        .where(Scan.farm_id == farm_id)
        .order_by(Scan.captured_at.desc(), Scan.created_at.desc())
        .limit(limit)
    )
    if active:
        q = q.where(Scan.status.in_(("queued", "processing")))
    return list(s.execute(q).tuples().all())


def scan_observations(s: Session, scan_id: str) -> list[tuple[LeafObservation, int | None]]:
    """(observation, its leaf's number or None) of each leaf measured in the scan, by mask label."""
    rows = s.execute(
        select(LeafObservation, Leaf.number)
        .outerjoin(Leaf, Leaf.id == LeafObservation.leaf_id)
        .where(LeafObservation.scan_id == scan_id)
        .order_by(LeafObservation.label)
    ).tuples().all()
    return list(rows)


def leaf_names(s: Session, scan_id: str, farm_id: str) -> dict[int, tuple[str, int | None]]:
    """Mask label -> (name, leaf number) of the scan's measured leaves: ``L<number>`` for a tracked leaf,
    ``#<label>`` for an untracked mask. Only rows of ``farm_id``."""
    rows = s.execute(
        select(LeafObservation.label, Leaf.number)
        .outerjoin(Leaf, Leaf.id == LeafObservation.leaf_id)
        .where(LeafObservation.scan_id == scan_id, LeafObservation.farm_id == farm_id)
    ).tuples().all()
    return {int(label): (f"L{number}" if number is not None else f"#{label}", number) for label, number in rows}


def count_since(s: Session, farm_id: str, since: datetime, *, status: str | None = None) -> int:
    """The farm's scans created since ``since`` (only those with ``status`` when given)."""
    q = select(func.count()).select_from(Scan).where(Scan.farm_id == farm_id, Scan.created_at >= since)
    if status is not None:
        q = q.where(Scan.status == status)
    return int(s.scalar(q) or 0)
