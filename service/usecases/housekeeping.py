"""The periodic jobs' use cases: no scan is ever stuck (the light sweeper, the poison-scan guard), overdue-scan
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
from service.usecases import leases
from service.usecases.alerting import open_alert
from service.usecases.jobs import PROCESS_SCAN, JobBuffer, drain_unsent

log = logging.getLogger("leafgrow.maintenance")

MAX_ATTEMPTS = 2
"""Default of ``Settings.max_lost_attempts``: a scan whose worker died this many times is failed."""

RESEND_CAP_S = 3600.0


def lost_message(attempts: int) -> str:
    times = {1: "once", 2: "twice"}.get(attempts, f"{attempts} times")
    return (f"worker died {times} processing this scan (memory?): its worker process was lost on each of "
            f"{attempts} attempt(s) (killed by the kernel or the memory ceiling, a crash, or the hard time "
            "limit); reprocess it once the cause is fixed")  # fmt: skip


def give_up_if_exhausted(scan_id: str, *, settings: Settings, max_attempts: int | None = None) -> bool:
    """Before an attempt: True (and the scan failed) when it is 'processing', nobody holds its lease and its
    worker was lost on ``max_attempts`` attempts (default ``settings.max_lost_attempts``)."""
    limit = settings.max_lost_attempts if max_attempts is None else max_attempts
    with session_scope(settings.resolved_database_url) as s:
        scan = s.get(Scan, scan_id)
        if scan is None or scan.status != "processing" or scan.attempts < limit:
            return False
        dead = scan.lease_owner if leases.dead_local_owner(scan.lease_owner, settings) else None
        if not scans_repo.fail_abandoned(s, scan_id, utcnow(), max_attempts=limit,
                                         message=lost_message(scan.attempts), dead_owner=dead):  # fmt: skip
            return False
    log.error("scan %s failed: %d attempts lost their worker", scan_id, limit)
    return True


def _resend_interval(send_count: int, resend_after_s: float) -> float:
    return min(resend_after_s * 2.0 ** max(send_count - 1, 0), RESEND_CAP_S)


def requeue_stuck(*, settings: Settings, jobs: JobBuffer, older_than_s: float | None = None) -> list[str]:
    """The light sweeper: queue again (into ``jobs``) the scans whose worker died (lease run out, or its
    process gone on this machine) and the queued scans no worker took ``resend_after_s`` after their last
    send (a lost message, an enqueue that failed while the broker was down: the scan row is the outbox);
    fail those whose worker died ``settings.max_lost_attempts`` times. Each send is claimed first by a
    compare-and-set on the row's ``send_count`` (several processes sweeping at once send one message), and
    the interval doubles with each send since a worker last took the scan (up to an hour), so a backlog
    waiting in a slow queue is not flooded with duplicates. ``older_than_s`` replaces ``resend_after_s``
    (0: everything queued is due, as after a restart of the embedded service, whose queue was in memory).
    Returns the ids queued."""
    now = utcnow()
    resend = float(settings.resend_after_s if older_than_s is None else older_than_s)
    limit = settings.max_lost_attempts
    url = settings.resolved_database_url
    ids: list[str] = []
    with session_scope(url) as s:
        scans_repo.mark_unsent(s, drain_unsent())  # this process's failed enqueues: due now
    with session_scope(url) as s:
        dead = [sc for sc in scans_repo.leased_scans(s, now) if leases.dead_local_owner(sc.lease_owner, settings)]
        candidates = [*scans_repo.abandoned_scans(s, now), *dead]
        queued = scans_repo.unsent_queued(s, now - timedelta(seconds=resend))
        rows = [(sc.id, sc.status, sc.attempts, sc.lease_owner, sc.send_count, sc.last_sent_at, sc.updated_at)
                for sc in [*candidates, *queued]]  # fmt: skip
    failed = 0
    for sid, status, attempts, owner, count, last_sent, updated in rows:
        with session_scope(url) as s:
            if status == "processing":
                dead_owner = owner if leases.dead_local_owner(owner, settings) else None
                if attempts >= limit:
                    if scans_repo.fail_abandoned(s, sid, now, max_attempts=limit, message=lost_message(attempts),
                                                 dead_owner=dead_owner):  # fmt: skip
                        failed += 1
                        log.error("scan %s failed by the sweeper: its worker died %d times", sid, attempts)
                    continue
                if dead_owner:  # its process is gone: the lease need not run out first
                    scans_repo.release_lease(s, sid, dead_owner)
                ref = last_sent
            else:
                ref = last_sent or updated
            if ref is not None and ref > now - timedelta(seconds=_resend_interval(count, resend)):
                continue
            if not scans_repo.claim_send(s, sid, count, now):
                continue  # another sweeper sent it, or a worker took it meanwhile
        jobs.add(PROCESS_SCAN, sid)
        ids.append(sid)
    if ids or failed:
        log.warning("sweeper re-sent %d scan(s), failed %d", len(ids), failed)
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
