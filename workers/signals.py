"""Prefork children must not share the parent's database connections."""

from __future__ import annotations

from celery.signals import worker_process_init, worker_shutting_down

from service.db.session import dispose_engines


@worker_process_init.connect
def _dispose_after_fork(**_: object) -> None:
    dispose_engines()


@worker_shutting_down.connect
def _log_shutdown(sig: str | None = None, **_: object) -> None:
    import logging

    logging.getLogger("leafgrow.worker").info("worker shutting down (%s): finishing the current task", sig)
