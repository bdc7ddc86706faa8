"""The task registry: every background job by name, run by the Celery workers (``workers/tasks.py``) and,
with no broker configured, by the in-process pool (:class:`InProcessDispatcher`), so the embedded default
and the scaled-out deployment execute the same code, guards included.

A task entry point (:func:`run_task`) gives its use case a :class:`~service.usecases.jobs.JobBuffer`; the use
case commits its own short units of work and buffers the jobs they raise (webhook deliveries, re-queued
scans); the entry point sends them once the use case has returned, and drops them when it raised.
"""

from __future__ import annotations

import functools
import logging
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from service.config import Settings
from service.usecases import housekeeping, process_scan, webhooks
from service.usecases.jobs import (
    DELIVER_WEBHOOK,
    DIGEST,
    OVERDUE,
    PROCESS_SCAN,
    QUEUES,
    SWEEP,
    CeleryDispatcher,
    Dispatcher,
    JobBuffer,
    is_transient,
    reset_unsent_after_fork,
)

log = logging.getLogger("leafgrow.dispatch")


def _process(scan_id: str, force: bool = False, *, settings: Settings, jobs: JobBuffer) -> str:
    """Process a scan, unless its worker already died ``settings.max_lost_attempts`` times on it (killed by
    the kernel or the memory ceiling, a segfault, the hard time limit): ``reject_on_worker_lost`` and the
    sweeper would send such a scan again and again, taking every worker down in turn, so it is failed
    instead. The in-process pool goes through the same guard (a crash loop there spans restarts of the
    service: the sweeper re-sends the scan)."""
    if housekeeping.give_up_if_exhausted(scan_id, settings=settings):
        return "failed"
    return process_scan.run(scan_id, force, settings=settings, jobs=jobs)


def _deliver(delivery_id: str, *, settings: Settings, jobs: JobBuffer) -> str:
    return webhooks.deliver(delivery_id, settings=settings)


def _sweep(*, settings: Settings, jobs: JobBuffer) -> list[str]:
    return housekeeping.requeue_stuck(settings=settings, jobs=jobs)


def _overdue(*, settings: Settings, jobs: JobBuffer) -> int:
    return housekeeping.overdue(settings=settings)


def _digest(*, settings: Settings, jobs: JobBuffer) -> list[dict[str, object]]:
    return housekeeping.digest(settings=settings)


REGISTRY: dict[str, Callable[..., Any]] = {
    PROCESS_SCAN: _process,
    DELIVER_WEBHOOK: _deliver,
    SWEEP: _sweep,
    OVERDUE: _overdue,
    DIGEST: _digest,
}
"""Task name -> use-case step ``fn(*args, settings=..., jobs=...)``; one per name in ``jobs.QUEUES``."""
if set(REGISTRY) != set(QUEUES):  # not an assert: kept under python -O
    raise RuntimeError(f"task registry and queues disagree: {sorted(set(REGISTRY) ^ set(QUEUES))}")


def run_task(name: str, *args: Any, settings: Settings, dispatcher: Dispatcher | None = None) -> Any:
    """Run task ``name`` with ``args`` and send the jobs it raised to ``dispatcher`` (default: this process's
    dispatcher for ``settings``, :func:`get_dispatcher`) once it has returned. An exception propagates (the
    caller retries transient ones, :func:`service.usecases.jobs.is_transient`) and its jobs are dropped."""
    jobs = JobBuffer()
    result = REGISTRY[name](*args, settings=settings, jobs=jobs)
    jobs.flush(dispatcher if dispatcher is not None else get_dispatcher(settings))
    return result


TASKS: dict[str, Callable[..., Any]] = {name: functools.partial(run_task, name) for name in REGISTRY}
"""Task name -> entry point ``fn(*args, settings=..., dispatcher=None)`` that runs it here, now (:func:`run_task`)."""


class InProcessDispatcher:
    """Runs tasks in a background thread pool, with the same retry policy as the workers."""

    def __init__(self, settings: Settings, *, max_retries: int = 5) -> None:
        self.settings = settings
        self.max_retries = max_retries
        self._pool = ThreadPoolExecutor(max_workers=settings.inprocess_workers, thread_name_prefix="leafgrow-task")
        # webhook deliveries get their own thread, as they get their own queue with Celery: a slow
        # receiver must not hold up scan processing
        self._hooks = ThreadPoolExecutor(max_workers=2, thread_name_prefix="leafgrow-webhook")
        self._lock = threading.Lock()
        self._closed = False

    def send(self, name: str, *args: Any, queue: str | None = None) -> None:
        self._submit(name, args, 0)

    def _submit(self, name: str, args: tuple[Any, ...], attempt: int) -> None:
        with self._lock:
            if self._closed:
                log.warning("dispatcher closed; dropping %s%s (the sweeper will pick it up)", name, args)
                return
            pool = self._hooks if QUEUES.get(name) == "webhooks" else self._pool
            pool.submit(self._run, name, args, attempt)

    def _run(self, name: str, args: tuple[Any, ...], attempt: int) -> None:
        try:
            run_task(name, *args, settings=self.settings, dispatcher=self)
        except Exception as exc:  # noqa: BLE001
            if is_transient(exc) and attempt < self.max_retries and not self._closed:
                # Retry later on a timer: the pool thread is free for other scans meanwhile.
                delay = min(2.0**attempt, 30.0)
                log.warning("%s%s failed (%s); retry in %.0fs", name, args, exc, delay)
                timer = threading.Timer(delay, self._submit, args=(name, args, attempt + 1))
                timer.daemon = True
                timer.start()
                return
            log.exception("task %s%s failed", name, args)

    def shutdown(self) -> None:
        with self._lock:
            self._closed = True
        self._pool.shutdown(wait=True, cancel_futures=False)
        self._hooks.shutdown(wait=True, cancel_futures=False)


_dispatchers: dict[int, tuple[Settings, Dispatcher]] = {}
_dlock = threading.Lock()


def get_dispatcher(settings: Settings) -> Dispatcher:
    """This process's dispatcher for ``settings``: Celery when a broker is configured, else the in-process
    pool (one per Settings object, created on first use)."""
    with _dlock:
        key = id(settings)
        entry = _dispatchers.get(key)
        # The entry keeps its Settings alive, so an id is never reused by another Settings while cached;
        # the identity check guards the cache anyway (a dispatcher with another broker would misroute jobs).
        if entry is None or entry[0] is not settings:
            entry = (settings, CeleryDispatcher(settings) if settings.broker_url else InProcessDispatcher(settings))
            _dispatchers[key] = entry
        return entry[1]


def forget_dispatchers_after_fork() -> None:
    """In a forked worker child: drop the dispatchers inherited from the parent (their broker connections
    are the parent's, used by its sweeper thread) and the lock, which that thread may have held at the fork."""
    global _dlock
    _dlock = threading.Lock()
    _dispatchers.clear()
    reset_unsent_after_fork()


def shutdown_dispatcher(settings: Settings) -> None:
    with _dlock:
        entry = _dispatchers.pop(id(settings), None)
    if entry is not None and entry[0] is settings:
        entry[1].shutdown()


__all__ = ["REGISTRY", "TASKS", "InProcessDispatcher", "get_dispatcher", "is_transient", "run_task",
           "shutdown_dispatcher"]  # fmt: skip
