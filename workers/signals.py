"""Prefork children must not share the parent's database connections; they should share its imports."""

from __future__ import annotations

import importlib
import logging

from celery.signals import worker_init, worker_process_init, worker_shutting_down

from service.db.session import dispose_engines

log = logging.getLogger("leafgrow.worker")

# Imported once in the parent before the pool forks, so every child (the first ones, and each replacement
# of a child that was killed or crashed) starts warm instead of paying seconds of imports on its first scan.
# No torch here: the Mask R-CNN detector is imported on first use, only by workers configured for it.
PRELOAD = (
    "service.usecases.process_scan",
    "service.usecases.persist",
    "service.adapters.scan_io",
    "service.adapters.fitters",
    "service.adapters.detectors",
)


@worker_init.connect
def _preload_pipeline(**_: object) -> None:
    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError as exc:  # the task reports it properly when a scan needs the module
            log.warning("could not preload %s: %s", name, exc)


@worker_process_init.connect
def _dispose_after_fork(**_: object) -> None:
    dispose_engines()


@worker_shutting_down.connect
def _log_shutdown(sig: str | None = None, **_: object) -> None:
    logging.getLogger("leafgrow.worker").info("worker shutting down (%s): finishing the current task", sig)
