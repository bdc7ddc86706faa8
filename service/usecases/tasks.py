"""The task functions, by name. Celery tasks (workers/tasks.py) and the in-process pool call these."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from service.config import Settings


def _process(scan_id: str, force: bool = False, *, settings: Settings) -> Any:
    from service.usecases import process_scan

    return process_scan.run(scan_id, force, settings=settings)


def _deliver(delivery_id: str, *, settings: Settings) -> Any:
    from service.usecases import webhooks

    return webhooks.deliver(delivery_id, settings=settings)


def _sweep(*, settings: Settings) -> Any:
    from service.usecases import maintenance

    return maintenance.sweep(settings=settings)


def _overdue(*, settings: Settings) -> Any:
    from service.usecases import maintenance

    return maintenance.overdue(settings=settings)


def _digest(*, settings: Settings) -> Any:
    from service.usecases import maintenance

    return maintenance.digest(settings=settings)


TASKS: dict[str, Callable[..., Any]] = {
    "scans.process": _process,
    "webhooks.deliver": _deliver,
    "maintenance.sweep": _sweep,
    "maintenance.overdue": _overdue,
    "maintenance.digest": _digest,
}


def is_transient(exc: BaseException) -> bool:
    from service.usecases.process_scan import is_transient as pipeline_transient

    return pipeline_transient(exc)
