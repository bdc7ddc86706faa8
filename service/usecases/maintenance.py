"""The periodic jobs, run now from this process: the sweeper (no scan is ever stuck), overdue-scan
alerts, the weekly digest. The embedded service's sweeper thread and the command line call these; the
Celery beat schedule sends the same tasks by name (:mod:`service.usecases.tasks`). The use cases
themselves are in :mod:`service.usecases.housekeeping`."""

from __future__ import annotations

from service.config import Settings
from service.usecases.housekeeping import MAX_ATTEMPTS, digest, give_up_if_exhausted, overdue, requeue_stuck
from service.usecases.jobs import JobBuffer
from service.usecases.tasks import get_dispatcher

__all__ = ["MAX_ATTEMPTS", "digest", "give_up_if_exhausted", "overdue", "sweep"]


def sweep(*, settings: Settings, older_than_s: float | None = None) -> list[str]:
    """Re-enqueue scans stuck in queued/processing past the deadline (:func:`housekeeping.requeue_stuck`)
    and send them to this process's dispatcher. Returns their ids."""
    jobs = JobBuffer()
    ids = requeue_stuck(settings=settings, jobs=jobs, older_than_s=older_than_s)
    jobs.flush(get_dispatcher(settings))
    return ids
