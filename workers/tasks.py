"""Thin Celery tasks: they take ids, call the use case, and classify errors for retry."""

from __future__ import annotations

from typing import Any

from service.config import get_settings
from service.usecases.tasks import TASKS, is_transient
from workers.app import app

RETRY = {"max_retries": 8}


def _process_guarded(scan_id: str, force: bool = False, *, settings: Any) -> Any:
    """reject_on_worker_lost requeues a task whose process died: a scan that kills its worker every time
    (segfault, OOM kill) would loop forever. Fail it after maintenance.MAX_ATTEMPTS lost attempts instead."""
    from service.usecases.maintenance import give_up_if_exhausted

    if give_up_if_exhausted(scan_id, settings=settings):
        return "failed"
    return TASKS["scans.process"](scan_id, force, settings=settings)


_FUNCS = {"scans.process": _process_guarded}


def _call(task: Any, name: str, *args: Any) -> Any:
    try:
        return _FUNCS.get(name, TASKS[name])(*args, settings=get_settings())
    except Exception as exc:
        if is_transient(exc):
            delay = min(2**task.request.retries * 5, 300)
            # A retry waits in the worker, unacknowledged: countdown + run time must stay below Redis's
            # visibility timeout, or the message is redelivered to another worker meanwhile (a duplicate).
            st = get_settings()
            delay = max(1, min(delay, st.visibility_timeout_s - st.task_time_limit_s - 5))
            raise task.retry(exc=exc, countdown=delay) from exc
        raise


@app.task(name="scans.process", bind=True, acks_late=True, reject_on_worker_lost=True, **RETRY)
def process_scan(self: Any, scan_id: str, force: bool = False) -> Any:
    return _call(self, "scans.process", scan_id, force)


@app.task(name="webhooks.deliver", bind=True, acks_late=True, reject_on_worker_lost=True, **RETRY)
def deliver_webhook(self: Any, delivery_id: str) -> Any:
    return _call(self, "webhooks.deliver", delivery_id)


@app.task(name="maintenance.sweep", bind=True)
def sweep(self: Any) -> Any:
    return _call(self, "maintenance.sweep")


@app.task(name="maintenance.overdue", bind=True)
def overdue(self: Any) -> Any:
    return _call(self, "maintenance.overdue")


@app.task(name="maintenance.digest", bind=True)
def digest(self: Any) -> Any:
    return _call(self, "maintenance.digest")
