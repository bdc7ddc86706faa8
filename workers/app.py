"""The Celery app: Redis broker from settings, queues ``scans``, ``webhooks`` and ``gpu``, beat schedule.

Delivery is at-least-once done right: ``acks_late`` + ``task_reject_on_worker_lost`` (a killed worker's
task goes back to the queue), prefetch 1, time limits below the Redis visibility timeout. Every task is
idempotent (see service/usecases/process_scan.py), so a redelivery is harmless; a scan is taken with a
lease, so a duplicate never runs beside a live worker. Recovery does not depend on beat: every worker
process runs the light sweeper (workers/signals.py), and each pool child has the memory ceiling
(``LEAFGROW_WORKER_MAX_MEMORY_MB``: an address-space limit, and a child grown past half of it is replaced
after its task).
"""

from __future__ import annotations

from celery import Celery
from celery.schedules import crontab
from kombu import Queue

from service.adapters.storage import make_storage
from service.config import get_settings
from service.usecases.jobs import DIGEST, OVERDUE, QUEUES

settings = get_settings()
if not settings.broker_url:
    raise RuntimeError("LEAFGROW_BROKER_URL is not set: Celery workers need a Redis broker "
                       "(without one, `leafgrow serve` runs tasks in-process)")

make_storage(settings)  # a wrong LEAFGROW_STORAGE_URL stops the worker at start, not every scan it takes

app = Celery("leafgrow", broker=settings.broker_url, include=["workers.tasks"])
app.conf.update(
    task_acks_late=True,
    task_reject_on_worker_lost=True,
    task_acks_on_failure_or_timeout=True,
    worker_prefetch_multiplier=1,
    # KiB; checked after each task: a child that kept more than half the ceiling is replaced
    worker_max_memory_per_child=(settings.worker_max_memory_mb * 1024 // 2) or None,
    task_soft_time_limit=settings.task_soft_time_limit_s,
    task_time_limit=settings.task_time_limit_s,
    broker_transport_options={"visibility_timeout": settings.visibility_timeout_s},
    broker_connection_retry_on_startup=True,
    task_ignore_result=True,
    task_default_queue="scans",
    task_queues=(Queue("scans"), Queue("webhooks"), Queue("gpu")),
    task_routes={name: {"queue": queue} for name, queue in QUEUES.items()},
    worker_cancel_long_running_tasks_on_connection_loss=False,
    timezone="UTC",
    beat_schedule={
        "overdue-scan-check": {"task": OVERDUE, "schedule": crontab(minute=0, hour=6)},
        "weekly-digest": {"task": DIGEST, "schedule": crontab(minute=0, hour=7, day_of_week=1)},
    },
)
if settings.task_time_limit_s >= settings.visibility_timeout_s:  # not an assert: kept under python -O
    raise RuntimeError("LEAFGROW_TASK_TIME_LIMIT_S must be below LEAFGROW_VISIBILITY_TIMEOUT_S "
                       "(else Redis redelivers a task that is still running)")

from workers import signals  # noqa: E402,F401  (engine disposal in prefork children)
