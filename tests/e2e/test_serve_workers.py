"""`leafgrow serve --workers N`: several API processes on PostgreSQL with a Redis broker, sharing one upload
rate limit per key; refused (clearly) in the embedded mode, whose tasks run inside one API process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from tests.conftest import PG_URL, REDIS_URL, drop_pg_database, fresh_pg_database, need_server
from tests.e2e.test_serve import ROOT, _cli, _free_port, wait_until_up
from tests.scanfiles import multipart, write_files

pytestmark = [pytest.mark.postgres, pytest.mark.redis]


def test_workers_need_a_broker(tmp_path: Path):
    env = dict(os.environ, LEAFGROW_DATA_DIR=str(tmp_path / "data"))
    env.pop("LEAFGROW_BROKER_URL", None)
    r = _cli("serve", "--workers", "2", "--port", str(_free_port()), env=env)
    assert r.returncode == 2 and "needs a Redis broker" in r.stderr


def test_two_api_processes_share_the_database_and_the_rate_limit(pg_template: str, tmp_path: Path):
    need_server("postgres", PG_URL)
    redis_url = need_server("redis", REDIS_URL).rsplit("/", 1)[0] + "/7"  # a db of its own: jobs stay queued
    import redis

    redis.Redis.from_url(redis_url).flushdb()
    db_url = fresh_pg_database(pg_template)
    env = dict(os.environ, LEAFGROW_DATA_DIR=str(tmp_path / "data"), LEAFGROW_DATABASE_URL=db_url,
               LEAFGROW_BROKER_URL=redis_url, LEAFGROW_UPLOAD_RATE_PER_MINUTE="3")  # fmt: skip
    proc = None
    try:
        created = _cli("farms", "create", "Workers farm", env=env)
        assert created.returncode == 0, created.stderr
        h = {"Authorization": f"Bearer {created.stdout.strip().splitlines()[-1]}"}
        port = _free_port()
        proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--workers", "2"],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        base = f"http://127.0.0.1:{port}"
        wait_until_up(proc, f"{base}/readyz", timeout_s=90)
        plant = httpx.post(f"{base}/api/v1/plants", json={"code": "W-1"}, headers=h).json()
        codes = []
        for i in range(5):  # fresh connections: the kernel spreads them over both processes
            files, data = multipart(
                write_files(tmp_path / f"s{i}", 1.0 + i / 10), captured_at=f"2026-05-0{i + 1}T08:00:00Z"
            )
            with httpx.Client(base_url=base, headers=h, timeout=60) as c:
                codes.append(
                    c.post(f"/api/v1/plants/{plant['id']}/scans", files=files, data=data).status_code
                )
        assert codes == [202, 202, 202, 429, 429], codes
        scans = httpx.get(f"{base}/api/v1/plants/{plant['id']}/scans", headers=h).json()["items"]
        assert len(scans) == 3 and {s["status"] for s in scans} == {
            "queued"
        }  # queued to Celery, no worker here
        assert redis.Redis.from_url(redis_url).llen("scans") == 3
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        redis.Redis.from_url(redis_url).flushdb()
        drop_pg_database(db_url)
