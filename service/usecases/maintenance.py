"""Periodic jobs: the sweeper (no scan is ever stuck), overdue-scan alerts, the weekly digest."""

from __future__ import annotations

import logging
from datetime import timedelta

from sqlalchemy import func, or_, select

from service.config import Settings
from service.core import alerts as alert_rules
from service.db.base import utcnow
from service.db.models import Alert, Farm, LeafObservation, Plant, Scan
from service.db.session import session_scope
from service.usecases.dispatch import JobBuffer, get_dispatcher

log = logging.getLogger("leafgrow.maintenance")


def sweep(*, settings: Settings, older_than_s: float | None = None) -> list[str]:
    """Re-enqueue scans stuck in queued/processing past the deadline (lost message, dead worker, Redis
    restart). Safe with duplicates: processing is idempotent."""
    deadline = utcnow() - timedelta(seconds=settings.sweep_stuck_after_s if older_than_s is None else older_than_s)
    jobs = JobBuffer()
    with session_scope(settings.resolved_database_url) as s:
        stuck = list(s.scalars(select(Scan).where(Scan.status.in_(("queued", "processing")),
                                                  Scan.updated_at < deadline).limit(500)))
        for scan in stuck:
            scan.updated_at = utcnow()  # don't re-send on every sweep while it waits in the queue
            jobs.add("scans.process", scan.id)
        ids = [s_.id for s_ in stuck]
    if ids:
        log.warning("sweeper re-enqueued %d stuck scan(s)", len(ids))
    jobs.flush(get_dispatcher(settings))
    return ids


def overdue(*, settings: Settings) -> int:
    """Open an 'overdue_scan' alert for each plant with no scan for N days (farm rule, default 8)."""
    from service.usecases.persist import open_alert

    now = utcnow()
    n = 0
    with session_scope(settings.resolved_database_url) as s:
        for farm in s.scalars(select(Farm)):
            rules = alert_rules.AlertRules.from_dict(farm.alert_rules or {})
            rows = s.execute(
                select(Plant.id, func.max(Scan.captured_at)).join(Scan, Scan.plant_id == Plant.id)
                .where(Plant.farm_id == farm.id).group_by(Plant.id)
            ).all()
            for plant_id, last in rows:
                for cand in alert_rules.evaluate_overdue(last, now, rules):
                    if open_alert(s, farm_id=farm.id, plant_id=plant_id, leaf_id=None, scan_id=None, cand=cand):
                        n += 1
    return n


def digest(*, settings: Settings) -> list[dict[str, object]]:
    """Weekly per-farm summary (logged; also returned for the API/CLI)."""
    since = utcnow() - timedelta(days=7)
    out = []
    with session_scope(settings.resolved_database_url) as s:
        for farm in s.scalars(select(Farm)):
            scans = s.scalar(select(func.count()).select_from(Scan).where(Scan.farm_id == farm.id,
                                                                          Scan.created_at >= since)) or 0
            failed = s.scalar(select(func.count()).select_from(Scan).where(
                Scan.farm_id == farm.id, Scan.created_at >= since, Scan.status == "failed")) or 0
            obs = s.scalar(select(func.count()).select_from(LeafObservation).where(
                LeafObservation.farm_id == farm.id, LeafObservation.created_at >= since)) or 0
            open_alerts = s.scalar(select(func.count()).select_from(Alert).where(
                Alert.farm_id == farm.id, or_(Alert.status == "open"))) or 0
            item = {"farm_id": farm.id, "farm": farm.name, "scans_7d": scans, "failed_7d": failed,
                    "leaf_observations_7d": obs, "open_alerts": open_alerts}
            log.info("weekly digest: %s", item)
            out.append(item)
    return out
