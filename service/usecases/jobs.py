"""Background jobs: their names and queues, the buffer a unit of work fills, and how a job is sent to Celery.

A use case never sends a job itself: it adds it to the :class:`JobBuffer` it was given, and whoever ran the
unit of work (the API's request dependency, a task entry point in :mod:`service.usecases.tasks`) flushes
the buffer to a :class:`Dispatcher` after the commit, or clears it on rollback. A worker therefore never
sees a row that does not exist yet, and a rolled-back request sends nothing.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Any, Protocol

from sqlalchemy.exc import IntegrityError, OperationalError

from service.adapters.storage import StorageError
from service.config import Settings

log = logging.getLogger("leafgrow.dispatch")

PROCESS_SCAN = "scans.process"
DELIVER_WEBHOOK = "webhooks.deliver"
SWEEP = "maintenance.sweep"
OVERDUE = "maintenance.overdue"
DIGEST = "maintenance.digest"

QUEUES = {  # task name -> queue (Celery queue; in-process: the webhooks queue has its own threads)
    PROCESS_SCAN: "scans",
    DELIVER_WEBHOOK: "webhooks",
    SWEEP: "scans",
    OVERDUE: "scans",
    DIGEST: "scans",
}


class Dispatcher(Protocol):
    """Sends a job by name: to Celery (Redis) or to the in-process pool (:mod:`service.usecases.tasks`)."""

    def send(self, name: str, *args: Any, queue: str | None = None) -> None: ...

    def shutdown(self) -> None: ...


@dataclass
class JobBuffer:
    """Jobs queued during a unit of work; flushed after commit."""

    jobs: list[tuple[str, tuple[Any, ...]]] = field(default_factory=list)

    def add(self, name: str, *args: Any) -> None:
        if name not in QUEUES:
            raise ValueError(f"unknown task {name!r} (known: {', '.join(sorted(QUEUES))})")
        self.jobs.append((name, args))

    def extend(self, other: JobBuffer) -> None:
        """Take over the jobs of ``other`` (a nested unit of work that has committed)."""
        self.jobs.extend(other.jobs)
        other.jobs = []

    def flush(self, dispatcher: Dispatcher) -> None:
        jobs, self.jobs = self.jobs, []
        for name, args in jobs:
            try:
                dispatcher.send(name, *args)
            except Exception as exc:  # noqa: BLE001 - the row is committed; the sweeper re-enqueues it
                log.error("could not enqueue %s%s (%s: %s); the sweeper will send it", name, args,
                          type(exc).__name__, exc)  # fmt: skip
                if name == PROCESS_SCAN and args:
                    with _unsent_lock:
                        UNSENT.add(str(args[0]))

    def clear(self) -> None:
        self.jobs.clear()


UNSENT: set[str] = set()
"""Scans whose 'scans.process' message this process failed to send (broker down): this process's sweeper
marks them due at its next run, so they are sent as soon as the broker is back."""
_unsent_lock = threading.Lock()


def reset_unsent_after_fork() -> None:
    """In a forked child: the parent's list is the parent's to send, and its lock may have been held."""
    global _unsent_lock
    _unsent_lock = threading.Lock()
    UNSENT.clear()


def drain_unsent() -> list[str]:
    with _unsent_lock:
        ids = sorted(UNSENT)
        UNSENT.clear()
    return ids


class CeleryDispatcher:
    """Sends jobs by name to the Redis broker; does not import the worker module or its heavy dependencies."""

    def __init__(self, settings: Settings) -> None:
        from celery import Celery  # only with a broker: embedded mode never loads celery

        # set_as_current=False: inside a worker process (task entry points, the sweeper) this client must not
        # replace the worker's own app as celery's current_app.
        self.app = Celery("leafgrow-client", broker=settings.broker_url, set_as_current=False)
        self.app.conf.broker_transport_options = {"visibility_timeout": settings.visibility_timeout_s}
        self.app.conf.broker_connection_retry_on_startup = True

    def send(self, name: str, *args: Any, queue: str | None = None) -> None:
        self.app.send_task(name, args=list(args), queue=queue or QUEUES.get(name, "scans"))

    def shutdown(self) -> None:
        self.app.close()


def is_transient(exc: BaseException) -> bool:
    """Worth retrying: the database or storage was unavailable, a receiver was unreachable, or a concurrent
    writer won a uniqueness race (every task is idempotent, so running it again is safe)."""
    return isinstance(exc, OperationalError | IntegrityError | StorageError | ConnectionError | TimeoutError)
