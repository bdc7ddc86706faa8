"""Leases and the light sweeper, on SQLite and PostgreSQL, without worker processes: taking a scan is
conditional (two takers never both get it), a finished scan stays finished, a dead owner's lease is taken
over, the sweeper sends each due scan once however many sweep at once, backs off, and sends at its next
run a scan whose enqueue failed; a scan whose worker died twice is failed with the reason."""

from __future__ import annotations

import os
import subprocess
import sys
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest

from service.db.base import utcnow
from service.db.models import Scan
from service.db.repositories import scans as scans_repo
from service.db.session import session_scope
from service.usecases import housekeeping, leases
from service.usecases.jobs import PROCESS_SCAN, JobBuffer, drain_unsent
from tests.conftest import auth, wait_for_scan
from tests.scanfiles import multipart, write_files


def _queued_scan(settings: Any, farm_key: str, tmp: Path) -> str:
    """A scan row as an upload leaves it (queued), processed by nobody: the app's pool is gone."""
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    with TestClient(create_app(settings)) as client:
        plant = client.post("/api/v1/plants", json={"code": "L1"}, headers=auth(farm_key)).json()["id"]
        files, data = multipart(write_files(tmp), captured_at="2026-03-02T08:00:00Z")
        r = client.post(f"/api/v1/plants/{plant}/scans", files=files, data=data, headers=auth(farm_key))
        assert r.status_code == 202, r.text
        sid = r.json()["id"]
        wait_for_scan(client, farm_key, sid)
    with session_scope(settings.resolved_database_url) as s:
        scan = s.get(Scan, sid)
        assert scan is not None
        scan.status, scan.stage, scan.attempts = "queued", "queued", 0
        scan.lease_owner = scan.lease_expires_at = scan.last_sent_at = None
        scan.send_count = 0
    return str(sid)


def _row(url: str, sid: str) -> Scan:
    with session_scope(url) as s:
        scan = s.get(Scan, sid)
        assert scan is not None
        s.expunge(scan)
        return scan


def _take(url: str, sid: str, owner: str, *, lease_s: float = 30, dead: str | None = None) -> bool:
    now = utcnow()
    with session_scope(url) as s:
        return scans_repo.take_lease(s, sid, owner, now, now + timedelta(seconds=lease_s), dead_owner=dead)


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_scan_is_taken_once_and_a_finished_scan_stays_finished(settings, farm_key, tmp_path):
    url = settings.resolved_database_url
    sid = _queued_scan(settings, farm_key, tmp_path)
    assert _take(url, sid, "m/1/a")
    assert not _take(url, sid, "m/2/b")  # a live lease: the second taker gets nothing
    row = _row(url, sid)
    assert (row.status, row.lease_owner, row.attempts) == ("processing", "m/1/a", 1)
    with session_scope(url) as s:  # the lease ran out: the holder died
        s.get(Scan, sid).lease_expires_at = utcnow() - timedelta(seconds=1)  # type: ignore[union-attr]
    assert _take(url, sid, "m/2/b")
    assert not _take(url, sid, "m/1/a")
    with session_scope(url) as s:
        assert not scans_repo.renew_lease(s, sid, "m/1/a", utcnow() + timedelta(seconds=30))  # not its lease
        assert scans_repo.renew_lease(s, sid, "m/2/b", utcnow() + timedelta(seconds=30))
        s.get(Scan, sid).status = "done"  # type: ignore[union-attr]
    row = _row(url, sid)
    assert row.attempts == 2
    with session_scope(url) as s:
        s.get(Scan, sid).lease_expires_at = utcnow() - timedelta(seconds=1)  # type: ignore[union-attr]
    assert not _take(url, sid, "m/3/c")  # a stale redelivery of a finished scan is a no-op
    assert _row(url, sid).attempts == 2


def test_the_lease_of_a_dead_process_on_this_machine_is_taken_over_at_once(settings, farm_key, tmp_path):
    url = settings.resolved_database_url
    sid = _queued_scan(settings, farm_key, tmp_path)
    machine = leases.this_machine(settings)
    gone = f"{machine}/{_dead_pid()}/x"
    alive = f"{machine}/{os.getppid()}/y"
    elsewhere = f"another-host/{_dead_pid()}/z"
    assert leases.dead_local_owner(gone, settings)
    assert not leases.dead_local_owner(alive, settings)
    assert not leases.dead_local_owner(elsewhere, settings)  # another machine's pid means nothing here
    assert not leases.dead_local_owner(leases.new_owner(settings), settings)  # this very process
    assert _take(url, sid, gone, lease_s=300)
    assert not _take(url, sid, "m/1/a", dead=alive)
    assert _take(url, sid, "m/1/a", dead=gone)  # its lease has 5 minutes left, its process is gone
    assert _row(url, sid).lease_owner == "m/1/a"


def test_the_sweeper_sends_a_due_scan_once_and_backs_off(settings, farm_key, tmp_path):
    url = settings.resolved_database_url
    sid = _queued_scan(settings, farm_key, tmp_path)
    assert housekeeping.requeue_stuck(settings=settings, jobs=JobBuffer()) == []  # uploaded just now
    with session_scope(url) as s:
        s.get(Scan, sid).updated_at = utcnow() - timedelta(seconds=61)  # type: ignore[union-attr]
    jobs = [JobBuffer() for _ in range(3)]
    sent = [housekeeping.requeue_stuck(settings=settings, jobs=j) for j in jobs]  # three sweeping processes
    assert sent == [[sid], [], []]
    assert jobs[0].jobs == [(PROCESS_SCAN, (sid,))] and not jobs[1].jobs
    row = _row(url, sid)
    assert row.send_count == 1 and row.last_sent_at is not None
    with session_scope(url) as s:  # 61 s after the first send, no worker took it: sent again
        s.get(Scan, sid).last_sent_at = utcnow() - timedelta(seconds=61)  # type: ignore[union-attr]
    assert housekeeping.requeue_stuck(settings=settings, jobs=JobBuffer()) == [sid]
    with session_scope(url) as s:  # the second re-send waits twice as long
        s.get(Scan, sid).last_sent_at = utcnow() - timedelta(seconds=61)  # type: ignore[union-attr]
    assert housekeeping.requeue_stuck(settings=settings, jobs=JobBuffer()) == []
    with session_scope(url) as s:
        s.get(Scan, sid).last_sent_at = utcnow() - timedelta(seconds=121)  # type: ignore[union-attr]
    assert housekeeping.requeue_stuck(settings=settings, jobs=JobBuffer()) == [sid]
    assert _take(url, sid, "m/1/a")  # a worker took it: the counter starts again
    row = _row(url, sid)
    assert (row.send_count, row.last_sent_at) == (0, None)
    assert housekeeping.requeue_stuck(settings=settings, jobs=JobBuffer()) == []  # a live lease


def test_processes_sweeping_at_once_send_one_message(settings, farm_key, tmp_path):
    """Eight sweepers at the same moment (threads, each with its own sessions) over ten due scans."""
    from concurrent.futures import ThreadPoolExecutor

    url = settings.resolved_database_url
    sids = [_queued_scan(settings, farm_key, tmp_path / "s0")]
    with session_scope(url) as s:
        base = s.get(Scan, sids[0])
        assert base is not None
        for i in range(9):  # more queued scans of the same plant (rows only: nobody processes them)
            clone = Scan(farm_id=base.farm_id, plant_id=base.plant_id, captured_at=base.captured_at
                         + timedelta(days=i + 1), content_sha256=f"{i:064d}", status="queued")  # fmt: skip
            s.add(clone)
            s.flush()
            sids.append(clone.id)
        for sid in sids:
            s.get(Scan, sid).updated_at = utcnow() - timedelta(seconds=61)  # type: ignore[union-attr]
    with ThreadPoolExecutor(8) as pool:
        sent = list(
            pool.map(lambda _: housekeeping.requeue_stuck(settings=settings, jobs=JobBuffer()), range(8))
        )
    assert sorted(sid for ids in sent for sid in ids) == sorted(sids)  # each once, over all sweepers
    assert all(_row(url, sid).send_count == 1 for sid in sids)


class _BrokerDown:
    def send(self, name: str, *args: Any, queue: str | None = None) -> None:
        raise ConnectionError("Error 111 connecting to 127.0.0.1:1. Connection refused.")

    def shutdown(self) -> None:
        pass


def test_an_upload_whose_enqueue_failed_is_sent_at_the_next_sweep(settings, farm_key, tmp_path):
    sid = _queued_scan(settings, farm_key, tmp_path)
    drain_unsent()
    failed = JobBuffer()
    failed.add(PROCESS_SCAN, sid)
    failed.flush(_BrokerDown())  # the API's send after the commit, with Redis down: logged, remembered
    jobs = JobBuffer()
    assert housekeeping.requeue_stuck(settings=settings, jobs=jobs) == [sid]  # not 60 s later: now
    jobs.flush(_BrokerDown())  # still down: the sweeper's own send fails too
    assert housekeeping.requeue_stuck(settings=settings, jobs=JobBuffer()) == [sid]  # and again next time
    assert housekeeping.requeue_stuck(settings=settings, jobs=JobBuffer()) == []  # sent: wait for it


def test_an_expired_lease_is_sent_again_then_failed_after_two_lost_workers(settings, farm_key, tmp_path):
    url = settings.resolved_database_url
    sid = _queued_scan(settings, farm_key, tmp_path)
    for attempt in (1, 2):
        assert _take(url, sid, f"m/{attempt}/a", lease_s=30)
        assert housekeeping.requeue_stuck(settings=settings, jobs=JobBuffer()) == []  # alive
        with session_scope(url) as s:  # the worker died: its lease ran out
            s.get(Scan, sid).lease_expires_at = utcnow() - timedelta(seconds=1)  # type: ignore[union-attr]
        sent = housekeeping.requeue_stuck(settings=settings, jobs=JobBuffer())
        if attempt == 1:
            assert sent == [sid]
    assert sent == []
    row = _row(url, sid)
    assert (row.status, row.attempts) == ("failed", 2), row.error
    assert row.error and row.error.startswith("worker died twice processing this scan (memory?)")


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_a_scan_over_the_memory_ceiling_fails_once_and_its_sibling_is_done(db_url, tmp_path):
    """The in-process pool: the estimate from the headers refuses the big scan before any work."""
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.config import Settings
    from tests.conftest import new_farm_key
    from tests.workers.bigscan import big_scan_files

    settings = Settings(data_dir=tmp_path / "d", database_url=db_url, storage_dir=tmp_path / "s",
                        upload_rate_per_minute=1000, worker_max_memory_mb=2048)  # fmt: skip
    key = new_farm_key(db_url, "Ceiling")
    with TestClient(create_app(settings)) as client:
        plant = client.post("/api/v1/plants", json={"code": "C1"}, headers=auth(key)).json()["id"]
        ids = []
        for files in (big_scan_files(tmp_path / "big", 2000), None):
            mp, data = multipart(files or write_files(tmp_path / "ok"), captured_at="2026-03-02T08:00:00Z")
            r = client.post(f"/api/v1/plants/{plant}/scans", files=mp, data=data, headers=auth(key))
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        big, ok = (wait_for_scan(client, key, i) for i in ids)
    assert big["status"] == "failed" and big["attempts"] == 1, big
    assert big["error"].startswith(
        "too large to process: a 2000x2000 grid and 1,000 points would need about 2,539 MB"
    ), big["error"]
    assert "LEAFGROW_WORKER_MAX_MEMORY_MB" in big["error"]
    assert ok["status"] == "done" and ok["leaf_count"] == 2, ok
