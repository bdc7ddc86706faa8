"""Sending background jobs: to Celery (Redis) when a broker is configured, else to an in-process pool.

The names live where they are defined: the job buffer, the task names and queues, the dispatcher protocol
and the Celery sender in :mod:`service.usecases.jobs`; the task registry, the in-process pool and the
per-process dispatcher in :mod:`service.usecases.tasks`. This module gathers them for the API's unit of
work and the command line.
"""

from __future__ import annotations

from service.usecases.jobs import QUEUES, CeleryDispatcher, Dispatcher, JobBuffer
from service.usecases.tasks import InProcessDispatcher, get_dispatcher, shutdown_dispatcher

__all__ = ["QUEUES", "CeleryDispatcher", "Dispatcher", "InProcessDispatcher", "JobBuffer", "get_dispatcher",
           "shutdown_dispatcher"]  # fmt: skip
