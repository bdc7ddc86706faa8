"""The periodic jobs' use cases: no scan is ever stuck (the sweeper, the poison-scan guard), overdue-scan
alerts, the weekly digest. Entry points (with a dispatcher): :mod:`service.usecases.maintenance` and the
task registry :mod:`service.usecases.tasks`."""

from __future__ import annotations

import logging
from datetime import timedelta

from service.config import Settings
from service.core import alerts as alert_rules
from service.db.base import utcnow
from service.db.models import Scan
from service.db.repositories import alerts as alerts_repo
from service.db.repositories import farms as farms_repo
from service.db.repositories import observations as observations_repo
from service.db.repositories import scans as scans_repo
from service.db.session import session_scope
from service.usecases.alerting import open_alert
from service.usecases.jobs import PROCESS_SCAN, JobBuffer

log = logging.getLogger("leafgrow.maintenance")

# A scan found still 'processing' at the start of its N-th attempt was abandoned N-1 times without finishing
# (its worker process was killed: segfault, OOM kill, hard time limit; or the broker redelivered it). With
# ``task_reject_on_worker_lost`` such a "poison" message would be redelivered forever; past this many attempts
# it is failed instead (by the task before running it, and by the sweeper instead of re-enqueueing it).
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


def requeue_stuck(*, settings: Settings, jobs: JobBuffer, older_than_s: float | None = None) -> list[str]:
    """Queue again (into ``jobs``) the scans stuck in queued/processing past the deadline (lost message,
    dead worker, Redis restart); fail those that used up their attempts. Safe with duplicates: processing
    is idempotent. Returns the ids queued."""
    deadline = utcnow() - timedelta(seconds=settings.sweep_stuck_after_s if older_than_s is None else older_than_s)
    ids = []
    found = JobBuffer()  # handed to ``jobs`` only once committed
    with session_scope(settings.resolved_database_url) as s:
        for scan in scans_repo.stuck_scans(s, deadline):
            if scan.status == "processing" and scan.attempts >= MAX_ATTEMPTS:
                _give_up(scan)  # a crash loop across restarts (embedded mode, or workers that keep dying)
                log.error("scan %s failed by the sweeper: %d attempts never finished", scan.id, scan.attempts)
                continue
            scan.updated_at = utcnow()  # don't re-send on every sweep while it waits in the queue
            found.add(PROCESS_SCAN, scan.id)
            ids.append(scan.id)
    if ids:
        log.warning("sweeper re-enqueued %d stuck scan(s)", len(ids))
    jobs.extend(found)
    return ids


def overdue(*, settings: Settings) -> int:
    """Open an 'overdue_scan' alert for each plant with no scan for N days (farm rule, default 8)."""
    now = utcnow()
    n = 0
    with session_scope(settings.resolved_database_url) as s:
        for farm in farms_repo.every(s):
            rules = alert_rules.AlertRules.from_dict(farm.alert_rules or {})
            for plant_id, last in scans_repo.last_capture_by_plant(s, farm.id):
                for cand in alert_rules.evaluate_overdue(last, now, rules):
                    if open_alert(s, farm_id=farm.id, plant_id=plant_id, leaf_id=None, scan_id=None, cand=cand):
                        n += 1
    return n


def digest(*, settings: Settings) -> list[dict[str, object]]:
    """Weekly per-farm summary (logged; also returned for the API/CLI)."""
    since = utcnow() - timedelta(days=7)
    out = []
    with session_scope(settings.resolved_database_url) as s:
        for farm in farms_repo.every(s):
            item = {"farm_id": farm.id, "farm": farm.name, "scans_7d": scans_repo.count_since(s, farm.id, since),
                    "failed_7d": scans_repo.count_since(s, farm.id, since, status="failed"),
                    "leaf_observations_7d": observations_repo.count_since(s, farm.id, since),
                    "open_alerts": alerts_repo.count_open(s, farm.id)}  # fmt: skip
            log.info("weekly digest: %s", item)
            out.append(item)
    return out
