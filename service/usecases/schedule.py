"""The periodic maintenance of a service without a broker: what ``leafgrow beat`` schedules for Celery (the
overdue-scan check, the weekly digest) run by ``leafgrow serve`` itself, in a thread, so a farm on SQLite
gets its overdue-scan alerts and their webhooks too. (The sweeper already runs in every API process.)"""

from __future__ import annotations

import logging
import threading
from datetime import datetime, timedelta

from service.config import Settings
from service.core import alerts as alert_rules
from service.db.base import utcnow
from service.db.repositories import farms as farms_repo
from service.db.repositories import scans as scans_repo
from service.db.session import session_scope
from service.usecases import housekeeping
from service.usecases.alerting import open_alert, queue_deliveries
from service.usecases.jobs import JobBuffer
from service.usecases.tasks import get_dispatcher

log = logging.getLogger("leafgrow.schedule")


def overdue_with_webhooks(*, settings: Settings, now: datetime | None = None) -> int:
    """Open an ``overdue_scan`` alert for each plant with no scan for the farm's ``overdue_days`` (one open
    alert per plant: a repeat opens nothing) and queue its webhook deliveries, sent after the commit through
    this process's dispatcher. Returns the number of alerts opened."""
    now = now or utcnow()
    jobs, n = JobBuffer(), 0
    with session_scope(settings.resolved_database_url) as s:
        for farm in farms_repo.every(s):
            rules = alert_rules.AlertRules.from_dict(farm.alert_rules or {})
            opened = []
            for plant_id, last in scans_repo.last_capture_by_plant(s, farm.id):
                for cand in alert_rules.evaluate_overdue(last, now, rules):
                    a = open_alert(
                        s, farm_id=farm.id, plant_id=plant_id, leaf_id=None, scan_id=None, cand=cand
                    )
                    if a is not None:
                        opened.append(a)
            queue_deliveries(s, farm.id, opened, jobs, rules)
            n += len(opened)
    jobs.flush(get_dispatcher(settings))
    return n


class EmbeddedSchedule:
    """The overdue check every ``interval_s`` (first at start) and the digest once a week (first a week after
    start), in a daemon thread. :meth:`run_once` runs what is due now (tests, and the thread's loop)."""

    def __init__(
        self, settings: Settings, *, interval_s: float = 3600.0, digest_every: timedelta = timedelta(days=7)
    ) -> None:
        self.settings, self.interval_s, self.digest_every = settings, interval_s, digest_every
        self._next_digest: datetime | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="schedule")

    def run_once(self, now: datetime | None = None) -> dict[str, object]:
        now = now or utcnow()
        out: dict[str, object] = {"overdue_opened": overdue_with_webhooks(settings=self.settings, now=now)}
        if self._next_digest is None:
            self._next_digest = now + self.digest_every
        elif now >= self._next_digest:
            out["digest"] = housekeeping.digest(settings=self.settings)
            self._next_digest = now + self.digest_every
        return out

    def start(self) -> EmbeddedSchedule:
        self._thread.start()
        return self

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.run_once()
            except Exception:  # noqa: BLE001 - the database is away: the next round tries again
                log.exception("scheduled maintenance failed")
            self._stop.wait(self.interval_s)

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
