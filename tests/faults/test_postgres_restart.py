"""PostgreSQL restarting under the embedded service (in-process tasks), on a throwaway server of our own
(initdb + pg_ctl with the system's binaries, a free port, a temp dir), so the shared test server is never
touched.

A scan is uploaded and PostgreSQL is stopped (``pg_ctl stop -m fast``) right after the 202, while the scan
is queued, processing or just finished. While it is down: /readyz answers 503 naming the database error,
an upload answers a clean 5xx (no traceback, no server path). PostgreSQL is started again and then: /readyz
is 200 again, the scan finishes (the in-process retry with backoff, else the sweeper re-enqueues it),
with exactly one set of observations (two leaves), and a new upload is processed normally.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from sqlalchemy import func, select

from service.config import Settings
from tests.conftest import IN_CI, auth, new_farm_key, wait_for_scan
from tests.scanfiles import multipart, write_files

log = logging.getLogger("tests.faults")


def _pg_bin() -> Path | None:
    bins = sorted(
        Path("/usr/lib/postgresql").glob("*/bin"),
        key=lambda p: [int(x) for x in p.parent.name.split(".") if x.isdigit()],
    )
    found = [b for b in bins if (b / "initdb").exists() and (b / "pg_ctl").exists()]
    return found[-1] if found else None


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


@dataclass
class OwnPostgres:
    bin: Path
    dir: Path
    port: int

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def _run(self, cmd: str, timeout: float = 90) -> None:
        full = ["su", "postgres", "-s", "/bin/bash", "-c", cmd] if os.geteuid() == 0 else ["bash", "-c", cmd]
        subprocess.run(full, check=True, timeout=timeout, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def initdb(self) -> None:
        self._run(
            f"'{self.bin}/initdb' -D '{self.dir}/pg' -A trust -U postgres -E UTF8 >'{self.dir}/initdb.log' 2>&1"
        )

    def start(self) -> None:
        opts = (
            f"-p {self.port} -k '{self.dir}' -c listen_addresses=127.0.0.1 -c fsync=off "
            "-c max_connections=50 -c shared_buffers=16MB"
        )
        self._run(
            f"'{self.bin}/pg_ctl' -D '{self.dir}/pg' -w -t 60 -l '{self.dir}/pg.log' -o \"{opts}\" start"
        )

    def stop(self, mode: str = "fast") -> None:
        self._run(f"'{self.bin}/pg_ctl' -D '{self.dir}/pg' -w -t 60 -m {mode} stop")


@pytest.fixture
def own_pg() -> Iterator[OwnPostgres]:
    pgbin = _pg_bin()
    if pgbin is None:
        msg = "PostgreSQL binaries not found under /usr/lib/postgresql/*/bin (scripts/services.sh installs them)"
        if IN_CI:
            pytest.fail(msg)
        pytest.skip(msg)
    # not under pytest's tmp_path: /tmp/pytest-of-root is 0700 and the server runs as 'postgres'
    d = Path(tempfile.mkdtemp(prefix="lg-pgrestart-"))
    (d / "pg").mkdir()
    if os.geteuid() == 0:
        shutil.chown(d, "postgres", "postgres")
        shutil.chown(d / "pg", "postgres", "postgres")
    (d / "pg").chmod(0o700)
    pg = OwnPostgres(pgbin, d, _free_port())
    pg.initdb()
    pg.start()
    try:
        yield pg
    finally:
        from service.db.session import dispose_engines

        dispose_engines()
        with contextlib.suppress(subprocess.CalledProcessError):  # already stopped
            pg.stop("immediate")
        shutil.rmtree(d, ignore_errors=True)


def observations(settings: Settings, scan_id: str) -> int:
    from service.db.models import LeafObservation
    from service.db.session import session_scope

    with session_scope(settings.resolved_database_url) as s:
        return int(
            s.scalar(
                select(func.count()).select_from(LeafObservation).where(LeafObservation.scan_id == scan_id)
            )
            or 0
        )


def wait_status(client, key: str, scan_id: str, timeout_s: float) -> str:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    status = "?"
    while time.monotonic() < deadline:
        r = client.get(f"/api/v1/scans/{scan_id}", headers=auth(key))
        if r.status_code == 200:
            status = r.json()["status"]
            if status in ("done", "failed"):
                return str(status)
        time.sleep(0.1)
    return status


@pytest.mark.postgres
def test_postgres_restart_recovers_the_scan_and_readiness(
    own_pg: OwnPostgres, tmp_path: Path, caplog: pytest.LogCaptureFixture
):
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.db.migrate import upgrade
    from service.usecases import maintenance

    upgrade(own_pg.url)
    settings = Settings(
        data_dir=tmp_path / "data",
        database_url=own_pg.url,
        storage_dir=tmp_path / "scans",
        upload_rate_per_minute=1000,
    )
    key = new_farm_key(settings.resolved_database_url, "Restart farm")
    files, data = multipart(write_files(tmp_path / "scan"), captured_at="2026-03-02T08:00:00Z")
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        r = client.post("/api/v1/plants", json={"code": "PG-1"}, headers=auth(key))
        assert r.status_code == 201, r.text
        url = f"/api/v1/plants/{r.json()['id']}/scans"
        r = client.post(url, files=files, data=data, headers=auth(key))
        assert r.status_code == 202, r.text
        scan_id = r.json()["id"]
        own_pg.stop("fast")

        # down: readiness says so, and an upload gets a clean 5xx
        r = client.get("/readyz")
        assert r.status_code == 503, r.text
        assert r.json()["status"] == "unavailable" and r.json()["checks"]["database"].startswith("error: ")
        assert r.json()["checks"]["storage"] == "ok"
        r = client.post(url, files=files, data=data, headers=auth(key))
        down_status = r.status_code
        assert r.status_code == 503 and r.headers["retry-after"] == "30", r.text
        assert r.json()["detail"] == "database unavailable, try again later"
        assert "Traceback" not in r.text and str(settings.resolved_storage_dir) not in r.text
        assert "psycopg" not in r.text and "sqlalchemy" not in r.text.lower()
        log.warning("upload while PostgreSQL is down: HTTP %s %r", down_status, r.text[:200])

        t0 = time.monotonic()
        own_pg.start()
        t_started = time.monotonic() - t0
        deadline = time.monotonic() + 30
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, "readyz not back to 200 within 30 s of the restart"
            time.sleep(0.05)
        t_ready = time.monotonic() - t0
        status = wait_status(client, key, scan_id, timeout_s=35)  # retries: 1+2+4+8+16 s after the failure
        retried = any(
            "retry in" in rec.getMessage() and scan_id in rec.getMessage() for rec in caplog.records
        )
        path = "in-process retry" if retried else "finished before the stop"
        if status != "done":
            path = "sweeper"
            assert maintenance.sweep(settings=settings, older_than_s=0) == [scan_id], status
            status = wait_status(client, key, scan_id, timeout_s=30)
        t_done = time.monotonic() - t0
        assert status == "done"
        assert observations(settings, scan_id) == 2
        r = client.get(f"/api/v1/scans/{scan_id}/leaves", headers=auth(key))
        assert r.status_code == 200 and len(r.json()["items"]) == 2, r.text
        log.warning(
            "PostgreSQL restart: pg_ctl start %.2fs, readyz 200 after %.2fs, scan done after %.2fs (%s)",
            t_started,
            t_ready,
            t_done,
            path,
        )
        # and business as usual afterwards
        r = client.post(url, files=files, data={"captured_at": "2026-03-09T08:00:00Z"}, headers=auth(key))
        assert r.status_code == 202, r.text
        assert wait_for_scan(client, key, r.json()["id"], timeout_s=30)["status"] == "done"
        assert observations(settings, scan_id) == 2
