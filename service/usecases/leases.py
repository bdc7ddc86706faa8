"""A worker's lease on the scan it processes, and the heartbeat that renews it.

Taking a scan is one conditional UPDATE (:func:`service.db.repositories.scans.take_lease`): queued, or
'processing' with its lease gone, so two workers never both run it. While it computes, a daemon thread
renews the lease every ``lease_s / 3`` seconds in a tiny session of its own (no session is held during the
compute itself). A worker that dies stops renewing; once the lease has run out the sweeper
(:mod:`service.usecases.housekeeping`) sends the scan again.

An owner is ``<machine>/<pid>/<token>``. On its own machine a process can tell that an owner's process is
gone (a prefork child killed by the kernel, a worker restarted after ``kill -9``) and take the scan over at
once instead of waiting for the lease to run out.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from datetime import timedelta
from functools import lru_cache

from service.config import Settings
from service.db.base import utcnow
from service.db.repositories import scans as scans_repo
from service.db.session import session_scope

log = logging.getLogger("leafgrow.lease")


@lru_cache(maxsize=4)
def _default_machine() -> str:
    boot = ""
    try:
        with open("/proc/sys/kernel/random/boot_id") as fh:  # differs between machines sharing a hostname
            boot = fh.read().strip().replace("-", "")[:8]
    except OSError:
        pass
    return f"{socket.gethostname()}~{boot}" if boot else socket.gethostname()


def this_machine(settings: Settings) -> str:
    """The machine part of this process's lease owners (``LEAFGROW_LEASE_HOST``, default hostname + boot id)."""
    return (settings.lease_host or _default_machine()).replace("/", "_")


def new_owner(settings: Settings) -> str:
    return f"{this_machine(settings)}/{os.getpid()}/{uuid.uuid4().hex[:8]}"


def pid_alive(pid: int) -> bool:
    """The process exists and is not a zombie (on this machine)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


_RELINQUISHED: set[str] = set()
_relinquished_lock = threading.Lock()


def relinquish(owner: str) -> None:
    """This process gave up ``owner``'s lease without being able to release it in the database (a transient
    error with the database away): its own next attempt, or its sweeper, may take it over at once."""
    with _relinquished_lock:
        _RELINQUISHED.add(owner)


def dead_local_owner(owner: str | None, settings: Settings) -> bool:
    """``owner`` is a process of this machine that no longer runs, or a lease this process relinquished
    (its lease can be taken over now)."""
    if not owner:
        return False
    with _relinquished_lock:
        if owner in _RELINQUISHED:
            return True
    parts = owner.rsplit("/", 2)
    if len(parts) != 3 or parts[0] != this_machine(settings):
        return False
    try:
        pid = int(parts[1])
    except ValueError:
        return False
    return pid != os.getpid() and not pid_alive(pid)


class Heartbeat:
    """Renews ``owner``'s lease on ``scan_id`` every ``lease_s / 3`` seconds until :meth:`stop`.

    ``lost`` turns true when the renewal finds the lease gone (another worker took the scan over after the
    lease ran out, or the scan was deleted)."""

    def __init__(self, settings: Settings, scan_id: str, owner: str) -> None:
        self.url = settings.resolved_database_url
        self.scan_id = scan_id
        self.owner = owner
        self.lease_s = float(settings.lease_s)
        self.lost = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name=f"lease-{scan_id[:8]}")

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.stop()

    def _loop(self) -> None:
        while not self._stop.wait(self.lease_s / 3):
            try:
                with session_scope(self.url) as s:
                    held = scans_repo.renew_lease(s, self.scan_id, self.owner,
                                                  utcnow() + timedelta(seconds=self.lease_s))  # fmt: skip
            except Exception as exc:  # noqa: BLE001 - the database is away: try again at the next beat
                log.warning("scan %s: lease renewal failed (%s)", self.scan_id, exc)
                continue
            if not held:
                self.lost = True
                log.warning("scan %s: lease lost (taken over or finished elsewhere)", self.scan_id)
                return

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(5.0)
