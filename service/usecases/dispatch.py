"""Sending background jobs: to Celery (Redis) when a broker is configured, else to an in-process pool.

Both run the very same functions (``service.usecases.tasks.TASKS``); the Celery tasks in ``workers/`` are
thin wrappers around them. Jobs raised during a request are buffered and sent only after the database
commit (dropped on rollback), so a worker never sees a scan row that does not exist yet.
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

from service.config import Settings

log = logging.getLogger("leafgrow.dispatch")

QUEUES = {
    "scans.process": "scans",
    "webhooks.deliver": "webhooks",
    "maintenance.sweep": "scans",
    "maintenance.overdue": "scans",
    "maintenance.digest": "scans",
}


class Dispatcher(Protocol):
    def send(self, name: str, *args: Any, queue: str | None = None) -> None: ...

    def shutdown(self) -> None: ...


class TransientError(Exception):
    """Retry later (database or storage unavailable)."""


class InProcessDispatcher:
    """Runs task functions in a background thread pool, with the same retry policy as the workers."""

    def __init__(self, settings: Settings, *, max_retries: int = 5) -> None:
        self.settings = settings
        self.max_retries = max_retries
        self._pool = ThreadPoolExecutor(max_workers=settings.inprocess_workers, thread_name_prefix="leafgrow-task")
        # webhook deliveries get their own thread, as they get their own queue with Celery: a slow
        # receiver must not hold up scan processing
        self._hooks = ThreadPoolExecutor(max_workers=2, thread_name_prefix="leafgrow-webhook")
        self._lock = threading.Lock()
        self._closed = False
        self._inflight: set[tuple[str, tuple[Any, ...]]] = set()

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
        from service.usecases.tasks import TASKS, is_transient

        try:
            TASKS[name](*args, settings=self.settings)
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


class CeleryDispatcher:
    """Sends tasks by name; does not import the worker module or its heavy dependencies."""

    def __init__(self, settings: Settings) -> None:
        from celery import Celery

        # set_as_current=False: inside a worker process (persist, sweeper) this client must not replace the
        # worker's own app as celery's current_app.
        self.app = Celery("leafgrow-client", broker=settings.broker_url, set_as_current=False)
        self.app.conf.broker_transport_options = {"visibility_timeout": settings.visibility_timeout_s}
        self.app.conf.broker_connection_retry_on_startup = True

    def send(self, name: str, *args: Any, queue: str | None = None) -> None:
        self.app.send_task(name, args=list(args), queue=queue or QUEUES.get(name, "scans"))

    def shutdown(self) -> None:
        self.app.close()


_dispatchers: dict[int, tuple[Settings, Dispatcher]] = {}
_dlock = threading.Lock()


def get_dispatcher(settings: Settings) -> Dispatcher:
    with _dlock:
        key = id(settings)
        entry = _dispatchers.get(key)
        # The entry keeps its Settings alive, so an id is never reused by another Settings while cached;
        # the identity check guards the cache anyway (a dispatcher with another broker would misroute jobs).
        if entry is None or entry[0] is not settings:
            entry = (settings, CeleryDispatcher(settings) if settings.broker_url else InProcessDispatcher(settings))
            _dispatchers[key] = entry
        return entry[1]


def shutdown_dispatcher(settings: Settings) -> None:
    with _dlock:
        entry = _dispatchers.pop(id(settings), None)
    if entry is not None and entry[0] is settings:
        entry[1].shutdown()


@dataclass
class JobBuffer:
    """Jobs queued during a unit of work; flushed after commit."""

    jobs: list[tuple[str, tuple[Any, ...]]] = field(default_factory=list)

    def add(self, name: str, *args: Any) -> None:
        self.jobs.append((name, args))

    def flush(self, dispatcher: Dispatcher) -> None:
        jobs, self.jobs = self.jobs, []
        for name, args in jobs:
            try:
                dispatcher.send(name, *args)
            except Exception:  # noqa: BLE001 - the row is committed; the sweeper re-enqueues it
                log.exception("could not enqueue %s%s; the sweeper will retry", name, args)

    def clear(self) -> None:
        self.jobs.clear()
