"""Storage failing mid-upload: a write past RLIMIT_FSIZE fails with EFBIG, the way a full disk fails with
ENOSPC, without mounting anything (and regardless of root, who ignores file permissions).

The soft RLIMIT_FSIZE of the test process is lowered to 64 KiB (SIGXFSZ ignored, so the write returns the
error instead of killing the process) while one upload streams in: the small PNGs fit, the 288 KB cloud
does not. The database is PostgreSQL (another process), so only the storage writes are limited. Expected:
503 with "storage unavailable" and a Retry-After, no server path in the answer, nothing left under the
storage root (not even a half-written temp file in .incoming), no scan row. Once the limit is lifted,
the very same upload is accepted and processed.
"""

from __future__ import annotations

import resource
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from service.config import Settings
from tests.api.test_bad_uploads import leftovers, scan_rows
from tests.conftest import auth, new_farm_key, wait_for_scan
from tests.scanfiles import multipart, write_files

LIMIT = 64 * 1024


@contextmanager
def file_size_limit(limit: int) -> Iterator[None]:
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old_handler)


@pytest.fixture
def pg_settings(pg_template: str, tmp_path: Path) -> Iterator[Settings]:
    from tests.conftest import drop_pg_database, fresh_pg_database

    url = fresh_pg_database(pg_template)
    yield Settings(
        data_dir=tmp_path / "data",
        database_url=url,
        storage_dir=tmp_path / "scans",
        upload_rate_per_minute=1000,
    )
    drop_pg_database(url)


@pytest.mark.postgres
def test_upload_while_storage_is_full_is_503_and_leaves_nothing(pg_settings: Settings, tmp_path: Path):
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    settings = pg_settings
    key = new_farm_key(settings.resolved_database_url, "Full farm")
    paths = write_files(tmp_path / "scan")
    assert paths["cloud"].stat().st_size > 2 * LIMIT  # the cloud cannot fit; the PNGs can
    files, data = multipart(paths, captured_at="2026-03-02T08:00:00Z")
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        r = client.post("/api/v1/plants", json={"code": "FULL-1"}, headers=auth(key))
        assert r.status_code == 201, r.text
        url = f"/api/v1/plants/{r.json()['id']}/scans"
        with file_size_limit(LIMIT):
            r = client.post(url, files=files, data=data, headers=auth(key))
        assert r.status_code == 503, r.text
        assert r.json() == {"detail": "storage unavailable, try again later"}
        assert r.headers.get("retry-after") == "30"
        assert str(settings.resolved_storage_dir) not in r.text and "Traceback" not in r.text
        assert leftovers(settings) == []
        assert scan_rows(settings) == 0
        # the condition cleared: the same upload succeeds and is processed
        r = client.post(url, files=files, data=data, headers=auth(key))
        assert r.status_code == 202, r.text
        assert wait_for_scan(client, key, r.json()["id"], timeout_s=30)["status"] == "done"
        assert client.get("/readyz").status_code == 200
