"""The periodic jobs, run now from this process: the sweeper (no scan is ever stuck), overdue-scan
alerts, the weekly digest. Every API process (embedded or with a broker) and every worker process runs
the light sweeper in a thread (:class:`Sweeper`); the command line calls these; the Celery beat schedule
sends the overdue and digest tasks by name (:mod:`service.usecases.tasks`). The use cases themselves are
in :mod:`service.usecases.housekeeping`."""

from __future__ import annotations

import logging
import threading

from service.config import Settings
from service.usecases.housekeeping import MAX_ATTEMPTS, digest, give_up_if_exhausted, overdue, requeue_stuck
from service.usecases.jobs import JobBuffer
from service.usecases.tasks import get_dispatcher

__all__ = ["MAX_ATTEMPTS", "Sweeper", "digest", "give_up_if_exhausted", "overdue", "sweep"]

log = logging.getLogger("leafgrow.maintenance")


def sweep(*, settings: Settings, older_than_s: float | None = None) -> list[str]:
    """Re-send the scans whose worker died and the queued scans without a live message
    (:func:`housekeeping.requeue_stuck`) to this process's dispatcher. Returns their ids."""
    jobs = JobBuffer()
    ids = requeue_stuck(settings=settings, jobs=jobs, older_than_s=older_than_s)
    jobs.flush(get_dispatcher(settings))
    return ids


class Sweeper:
    """The light sweeper as a daemon thread: at start, then every ``settings.sweep_interval_s``.

    ``first_older_than_s``: the first sweep's ``older_than_s`` (0 in the embedded service: its queue was
    in memory, so every queued scan is sent again at start)."""

    def __init__(self, settings: Settings, *, first_older_than_s: float | None = None, name: str = "sweeper") -> None:
        self.settings = settings
        self.first_older_than_s = first_older_than_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name=name)

    def start(self) -> Sweeper:
        self._thread.start()
        return self

    def _loop(self) -> None:
        older: float | None = self.first_older_than_s
        while not self._stop.is_set():
            try:
                sweep(settings=self.settings, older_than_s=older)
            except Exception:  # noqa: BLE001 - the database is away: the next sweep tries again
                log.exception("sweeper failed")
            older = None
            self._stop.wait(self.settings.sweep_interval_s)

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
