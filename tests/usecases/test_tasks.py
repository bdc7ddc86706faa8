"""The task registry is the same for Celery and the in-process pool: the poison-scan guard holds in both
(the Celery side is exercised with real workers in tests/workers)."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.db.models import Scan
from service.db.session import session_scope
from service.usecases.housekeeping import MAX_ATTEMPTS
from service.usecases.jobs import PROCESS_SCAN, QUEUES
from service.usecases.tasks import REGISTRY, TASKS, get_dispatcher
from tests.conftest import auth, wait_for_scan
from tests.scanfiles import multipart, write_files


def _done_scan(client, key: str, tmp: Path) -> str:
    plant = client.post("/api/v1/plants", json={"code": "P1"}, headers=auth(key)).json()["id"]
    files, data = multipart(write_files(tmp), captured_at="2026-03-02T08:00:00Z")
    r = client.post(f"/api/v1/plants/{plant}/scans", files=files, data=data, headers=auth(key))
    assert r.status_code == 202, r.text
    assert wait_for_scan(client, key, r.json()["id"])["status"] == "done"
    return r.json()["id"]


def _abandoned(url: str, scan_id: str, attempts: int) -> None:
    """The scan as a worker that was killed mid-scan leaves it: 'processing', ``attempts`` attempts."""
    with session_scope(url) as s:
        scan = s.get(Scan, scan_id)
        assert scan is not None
        scan.status, scan.stage, scan.attempts = "processing", "measuring", attempts


def test_every_task_name_has_a_queue_and_an_entry_point():
    assert set(REGISTRY) == set(QUEUES) == set(TASKS)
    assert QUEUES["webhooks.deliver"] == "webhooks" and QUEUES[PROCESS_SCAN] == "scans"


@pytest.mark.parametrize("attempts", [MAX_ATTEMPTS, MAX_ATTEMPTS - 1])
def test_the_in_process_pool_fails_a_poison_scan_as_the_workers_do(client, settings, farm_key, tmp_path, attempts):
    """A scan found 'processing' after MAX_ATTEMPTS attempts lost its worker that many times: the in-process
    pool fails it instead of running it again, like a Celery worker; one attempt fewer is still run."""
    scan_id = _done_scan(client, farm_key, tmp_path / "s")
    _abandoned(settings.resolved_database_url, scan_id, attempts)
    get_dispatcher(settings).send(PROCESS_SCAN, scan_id)  # the embedded app's own pool
    body = wait_for_scan(client, farm_key, scan_id)
    if attempts >= MAX_ATTEMPTS:
        assert body["status"] == "failed", body
        assert body["error"].startswith("worker died twice processing this scan (memory?)"), body["error"]
        assert body["attempts"] == MAX_ATTEMPTS  # not started again
    else:
        assert body["status"] == "done", body
        assert body["attempts"] == attempts + 1 and body["leaf_count"] == 2


def test_running_a_task_here_goes_through_the_same_guard(client, settings, farm_key, tmp_path):
    """``leafgrow reprocess`` without a broker runs the entry point in its own process: same guard."""
    scan_id = _done_scan(client, farm_key, tmp_path / "s")
    _abandoned(settings.resolved_database_url, scan_id, MAX_ATTEMPTS)
    assert TASKS[PROCESS_SCAN](scan_id, settings=settings) == "failed"
    with session_scope(settings.resolved_database_url) as s:
        scan = s.get(Scan, scan_id)
        assert scan is not None and scan.status == "failed" and scan.attempts == MAX_ATTEMPTS
    # a fresh run (reprocess resets the attempts) processes it again
    with session_scope(settings.resolved_database_url) as s:
        scan = s.get(Scan, scan_id)
        assert scan is not None
        scan.status, scan.attempts = "queued", 0
    assert TASKS[PROCESS_SCAN](scan_id, True, settings=settings) == "done"
