"""Worker process hooks: prefork children share the parent's imports but not its database connections,
and each has the memory ceiling; the parent runs the light sweeper."""

from __future__ import annotations

import importlib
import logging
import resource
from typing import Any

from celery.signals import (
    worker_init,
    worker_process_init,
    worker_ready,
    worker_shutdown,
    worker_shutting_down,
)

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
    from service.usecases.tasks import forget_dispatchers_after_fork

    dispose_engines()
    forget_dispatchers_after_fork()
    _memory_ceiling()


def _vm_size_bytes() -> int:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _memory_ceiling() -> None:
    """The address-space limit of this pool child (``LEAFGROW_WORKER_MAX_MEMORY_MB``): an allocation past
    it is a ``MemoryError``, which fails the scan once with a clear message, instead of the child growing
    until the kernel kills it (or the machine). Never below what the child already maps plus 1 GiB."""
    from service.config import get_settings

    mb = get_settings().worker_max_memory_mb
    if mb <= 0:
        return
    limit = max(mb * 1024 * 1024, _vm_size_bytes() + (1 << 30))
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    try:
        resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    except (ValueError, OSError) as exc:
        log.warning("could not set the memory ceiling (%s)", exc)
        return
    log.info("memory ceiling of this pool process: %d MB of address space", limit // (1024 * 1024))


_sweeper: Any = None


@worker_ready.connect
def _start_sweeper(**_: object) -> None:
    """The parent runs the light sweeper (at start, then every LEAFGROW_SWEEP_INTERVAL_S): a scan whose
    worker died, on this machine or another, is sent again without beat."""
    global _sweeper
    from service.config import get_settings
    from service.usecases.maintenance import Sweeper

    _sweeper = Sweeper(get_settings(), name="leafgrow-sweeper").start()


@worker_shutdown.connect
def _stop_sweeper(**_: object) -> None:
    if _sweeper is not None:
        _sweeper.stop()


@worker_shutting_down.connect
def _log_shutdown(sig: str | None = None, **_: object) -> None:
    logging.getLogger("leafgrow.worker").info("worker shutting down (%s): finishing the current task", sig)
