"""Queries on scans: a scan's place in its plant's sequence, leases and the outbox of their messages (the
sweeper), scan lists and a scan's leaves."""

from __future__ import annotations

from collections.abc import Iterable
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import ColumnElement, and_, func, or_, select, update
from sqlalchemy.orm import Session

from service.core.alerts import visit_index
from service.core.types import PIPELINE_VERSION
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


FAR_PAST = datetime(2000, 1, 1, tzinfo=UTC)
"""``last_sent_at`` of a scan whose message could not be sent: due for the next sweep."""


def _lease_gone(now: datetime, dead_owner: str | None = None) -> ColumnElement[bool]:
    """A 'processing' scan nobody holds: no lease, an expired one, or ``dead_owner``'s (a process known dead)."""
    gone = or_(Scan.lease_expires_at.is_(None), Scan.lease_expires_at < now)
    return or_(gone, Scan.lease_owner == dead_owner) if dead_owner else gone


def take_lease(s: Session, scan_id: str, owner: str, now: datetime, expires_at: datetime, *, force: bool = False,
               dead_owner: str | None = None) -> bool:  # fmt: skip
    """Take the scan for processing, in one conditional UPDATE: only when it is queued, 'processing' with
    its lease gone (:func:`_lease_gone`), done at an older pipeline version, or with ``force`` done or
    failed. True when this caller got it (two callers never both do); its attempt is counted."""
    takeable = or_(
        Scan.status == "queued",
        and_(Scan.status == "processing", _lease_gone(now, dead_owner)),
        and_(Scan.status == "done", or_(Scan.pipeline_version.is_(None), Scan.pipeline_version != PIPELINE_VERSION)),
    )
    if force:
        takeable = or_(takeable, Scan.status.in_(("done", "failed")))
    res: Any = s.execute(
        update(Scan).where(Scan.id == scan_id, takeable)
        .values(status="processing", stage="reading", progress=5.0, error=None, attempts=Scan.attempts + 1,
                started_at=now, updated_at=now, lease_owner=owner, lease_expires_at=expires_at,
                last_sent_at=None, send_count=0)
    )  # fmt: skip
    return int(res.rowcount) == 1


def renew_lease(s: Session, scan_id: str, owner: str, expires_at: datetime) -> bool:
    """Extend ``owner``'s lease; False when it no longer holds it (taken over, finished, deleted)."""
    res: Any = s.execute(
        update(Scan).where(Scan.id == scan_id, Scan.lease_owner == owner, Scan.status == "processing")
        .values(lease_expires_at=expires_at)
    )  # fmt: skip
    return int(res.rowcount) == 1


def release_lease(s: Session, scan_id: str, owner: str) -> None:
    s.execute(update(Scan).where(Scan.id == scan_id, Scan.lease_owner == owner)
              .values(lease_owner=None, lease_expires_at=None))  # fmt: skip


def fail_abandoned(s: Session, scan_id: str, now: datetime, *, max_attempts: int, message: str,
                   dead_owner: str | None = None) -> bool:  # fmt: skip
    """Fail a 'processing' scan nobody holds whose worker was lost on ``max_attempts`` attempts or more."""
    res: Any = s.execute(
        update(Scan).where(Scan.id == scan_id, Scan.status == "processing", _lease_gone(now, dead_owner),
                           Scan.attempts >= max_attempts)
        .values(status="failed", stage="failed", error=message, finished_at=now, updated_at=now,
                lease_owner=None, lease_expires_at=None)
    )  # fmt: skip
    return int(res.rowcount) == 1


def abandoned_scans(s: Session, now: datetime, limit: int = 1000) -> list[Scan]:
    """Scans 'processing' that nobody holds (their worker died, or they predate leases)."""
    q = select(Scan).where(Scan.status == "processing", _lease_gone(now)).order_by(Scan.updated_at).limit(limit)
    return list(s.scalars(q))


def leased_scans(s: Session, now: datetime, limit: int = 1000) -> list[Scan]:
    """Scans 'processing' whose lease is still running (the sweeper checks owners on its own machine)."""
    q = select(Scan).where(Scan.status == "processing", Scan.lease_expires_at >= now).limit(limit)
    return list(s.scalars(q))


def unsent_queued(s: Session, sent_before: datetime, limit: int = 1000) -> list[Scan]:
    """Queued scans last sent (or, never sent by the sweeper, last updated) before ``sent_before``."""
    ref = func.coalesce(Scan.last_sent_at, Scan.updated_at)
    q = select(Scan).where(Scan.status == "queued", ref < sent_before).order_by(ref).limit(limit)
    return list(s.scalars(q))


def claim_send(s: Session, scan_id: str, send_count: int, now: datetime) -> bool:
    """Compare-and-set before a sweeper sends a scan's message: only the one sweeper that still sees
    ``send_count`` sends, so several processes sweeping at once send one message."""
    res: Any = s.execute(
        update(Scan).where(Scan.id == scan_id, Scan.send_count == send_count,
                           or_(Scan.status == "queued", and_(Scan.status == "processing", _lease_gone(now))))
        .values(last_sent_at=now, send_count=send_count + 1)
    )  # fmt: skip
    return int(res.rowcount) == 1


def mark_unsent(s: Session, scan_ids: Iterable[str], *, send_count: int | None = None) -> int:
    """The message of these scans could not be sent (broker down): due again at the next sweep."""
    ids = list(scan_ids)
    if not ids:
        return 0
    q = update(Scan).where(Scan.id.in_(ids), Scan.status.in_(("queued", "processing")))
    if send_count is not None:  # the sweeper's own failed send: undo its claim
        q = q.where(Scan.send_count == send_count + 1).values(last_sent_at=FAR_PAST, send_count=send_count)
    else:
        q = q.values(last_sent_at=FAR_PAST)
    res: Any = s.execute(q.execution_options(synchronize_session=False))
    return int(res.rowcount)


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
