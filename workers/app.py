"""The Celery app: Redis broker from settings, queues ``scans``, ``webhooks`` and ``gpu``, beat schedule.

Delivery is at-least-once done right: ``acks_late`` + ``task_reject_on_worker_lost`` (a killed worker's
task goes back to the queue), prefetch 1, time limits below the Redis visibility timeout. Every task is
idempotent (see service/usecases/process_scan.py), so a redelivery is harmless.
"""

from __future__ import annotations

from celery import Celery
from celery.schedules import crontab
from kombu import Queue

from service.config import get_settings
from service.usecases.jobs import DIGEST, OVERDUE, QUEUES, SWEEP

settings = get_settings()
if not settings.broker_url:
    raise RuntimeError("LEAFGROW_BROKER_URL is not set: Celery workers need a Redis broker "
                       "(without one, `leafgrow serve` runs tasks in-process)")

SWEEP_INTERVAL_S = min(300.0, max(2.0, settings.sweep_stuck_after_s / 3))

app = Celery("leafgrow", broker=settings.broker_url, include=["workers.tasks"])
app.conf.update(
    task_acks_late=True,
    task_reject_on_worker_lost=True,
    task_acks_on_failure_or_timeout=True,
    worker_prefetch_multiplier=1,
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
        # every 5 min by default; more often when scans count as stuck sooner (LEAFGROW_SWEEP_STUCK_AFTER_S)
        "sweep-stuck-scans": {"task": SWEEP, "schedule": SWEEP_INTERVAL_S},
        "overdue-scan-check": {"task": OVERDUE, "schedule": crontab(minute=0, hour=6)},
        "weekly-digest": {"task": DIGEST, "schedule": crontab(minute=0, hour=7, day_of_week=1)},
    },
)
if settings.task_time_limit_s >= settings.visibility_timeout_s:  # not an assert: kept under python -O
    raise RuntimeError("LEAFGROW_TASK_TIME_LIMIT_S must be below LEAFGROW_VISIBILITY_TIMEOUT_S "
                       "(else Redis redelivers a task that is still running)")

from workers import signals  # noqa: E402,F401  (engine disposal in prefork children)
