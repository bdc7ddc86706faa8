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

# A scan found still 'processing' at the start of its N-th attempt was abandoned N-1 times without finishing
# (its worker process was killed: segfault, OOM kill, hard time limit; or the broker redelivered it). With
# ``task_reject_on_worker_lost`` such a "poison" message would be redelivered forever; past this many attempts
# it is failed instead (by the worker before running it, and by the sweeper instead of re-enqueueing it).
MAX_ATTEMPTS = 10


def _give_up(scan: Scan) -> None:
    scan.status = "failed"
    scan.stage = "failed"
    scan.error = (
        f"gave up after {scan.attempts} attempts: the worker processing this scan was lost every time "
        "(crash, out-of-memory kill or time limit); reprocess it once the cause is fixed"
    )
    scan.finished_at = utcnow()


def give_up_if_exhausted(scan_id: str, *, settings: Settings, max_attempts: int = MAX_ATTEMPTS) -> bool:
    """Before an attempt: True (and the scan failed) when it is 'processing' after ``max_attempts`` attempts."""
    with session_scope(settings.resolved_database_url) as s:
        scan = s.get(Scan, scan_id)
        if scan is None or scan.status != "processing" or scan.attempts < max_attempts:
            return False
        _give_up(scan)
    log.error("scan %s failed: %d attempts lost their worker", scan_id, max_attempts)
    return True


def sweep(*, settings: Settings, older_than_s: float | None = None) -> list[str]:
    """Re-enqueue scans stuck in queued/processing past the deadline (lost message, dead worker, Redis
    restart). Safe with duplicates: processing is idempotent."""
    deadline = utcnow() - timedelta(seconds=settings.sweep_stuck_after_s if older_than_s is None else older_than_s)
    jobs = JobBuffer()
    with session_scope(settings.resolved_database_url) as s:
        stuck = list(s.scalars(select(Scan).where(Scan.status.in_(("queued", "processing")),
                                                  Scan.updated_at < deadline).limit(500)))
        ids = []
        for scan in stuck:
            if scan.status == "processing" and scan.attempts >= MAX_ATTEMPTS:
                _give_up(scan)  # a crash loop across restarts (embedded mode, or workers that keep dying)
                log.error("scan %s failed by the sweeper: %d attempts never finished", scan.id, scan.attempts)
                continue
            scan.updated_at = utcnow()  # don't re-send on every sweep while it waits in the queue
            jobs.add("scans.process", scan.id)
            ids.append(scan.id)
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
