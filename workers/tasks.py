"""Thin Celery tasks: they take ids, run the task's entry point from the registry, and classify errors for
retry. The registry (``service.usecases.tasks``) is the one the in-process pool runs, guards included."""

from __future__ import annotations

from typing import Any

from service.config import get_settings
from service.usecases.jobs import DELIVER_WEBHOOK, DIGEST, OVERDUE, PROCESS_SCAN, SWEEP, is_transient
from service.usecases.tasks import get_dispatcher, run_task
from workers.app import app

RETRY = {"max_retries": 8}


def _call(task: Any, name: str, *args: Any) -> Any:
    st = get_settings()
    try:
        # the jobs the task raised (webhook deliveries, re-queued scans) go to the broker after its commits
        return run_task(name, *args, settings=st, dispatcher=get_dispatcher(st))
    except Exception as exc:
        if is_transient(exc):
            delay = min(2**task.request.retries * 5, 300)
            # A retry waits in the worker, unacknowledged: countdown + run time must stay below Redis's
            # visibility timeout, or the message is redelivered to another worker meanwhile (a duplicate).
            delay = max(1, min(delay, st.visibility_timeout_s - st.task_time_limit_s - 5))
            raise task.retry(exc=exc, countdown=delay) from exc
        raise


@app.task(name=PROCESS_SCAN, bind=True, acks_late=True, reject_on_worker_lost=True, **RETRY)
def process_scan(self: Any, scan_id: str, force: bool = False) -> Any:
    return _call(self, PROCESS_SCAN, scan_id, force)


@app.task(name=DELIVER_WEBHOOK, bind=True, acks_late=True, reject_on_worker_lost=True, **RETRY)
def deliver_webhook(self: Any, delivery_id: str) -> Any:
    return _call(self, DELIVER_WEBHOOK, delivery_id)


@app.task(name=SWEEP, bind=True)
def sweep(self: Any) -> Any:
    return _call(self, SWEEP)


@app.task(name=OVERDUE, bind=True)
def overdue(self: Any) -> Any:
    return _call(self, OVERDUE)


@app.task(name=DIGEST, bind=True)
def digest(self: Any) -> Any:
    return _call(self, DIGEST)
