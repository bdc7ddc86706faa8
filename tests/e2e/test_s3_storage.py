"""The service end to end on S3 storage, against a real S3 API server on localhost (moto's standalone
server): upload, processing by the in-process worker pool, downloads, the overlay, reprocessing from a
machine with an empty local folder, and deletion. Nothing of a scan stays on the API's disk."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from service.config import Settings, reset_settings_cache
from tests.conftest import auth, new_farm_key, wait_for_scan
from tests.s3server import S3_ENV_CLEARED, moto_server, new_bucket, raw_client, s3_env
from tests.scanfiles import multipart, write_files

PREFIX = "leafgrow/e2e"


@pytest.fixture(scope="module")
def s3_endpoint():
    with moto_server() as endpoint:
        yield endpoint


@pytest.fixture
def s3(s3_endpoint, monkeypatch):
    """The AWS variables pointing at the server, and a fresh bucket: (endpoint, bucket)."""
    for name in S3_ENV_CLEARED:
        monkeypatch.delenv(name, raising=False)
    for name, value in s3_env(s3_endpoint).items():
        monkeypatch.setenv(name, value)
    return s3_endpoint, new_bucket(s3_endpoint)


def _settings(tmp: Path, db_url: str, bucket: str, machine: str) -> Settings:
    """One machine's settings: its own local folders, the shared database and bucket."""
    return Settings(
        data_dir=tmp / machine / "data",
        database_url=db_url,
        storage_dir=tmp / machine / "local",
        storage_url=f"s3://{bucket}/{PREFIX}",
        upload_rate_per_minute=1000,
    )


def _objects(endpoint: str, bucket: str) -> dict[str, int]:
    listed = raw_client(endpoint).list_objects_v2(Bucket=bucket).get("Contents", [])
    return {o["Key"]: o["Size"] for o in listed}


def _durable_local_files(settings: Settings) -> list[Path]:
    """Files left in the local storage folder outside the scratch folders (there should be none)."""
    root = settings.resolved_storage_dir
    return [p for p in root.rglob("*") if p.is_file() and not {".incoming", ".downloads"} & set(p.parts)]


def test_upload_process_download_reprocess_delete_on_s3(s3, db_url, tmp_path, monkeypatch):
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    endpoint, bucket = s3
    api = _settings(tmp_path, db_url, bucket, "api")
    key = new_farm_key(db_url, "S3 farm")
    files = write_files(tmp_path / "upload")
    with TestClient(create_app(api)) as client:
        ready = client.get("/readyz")
        assert ready.status_code == 200 and ready.json()["checks"]["storage"] == "ok", ready.text

        plant = client.post("/api/v1/plants", json={"code": "P1"}, headers=auth(key)).json()["id"]
        mp, data = multipart(files, captured_at="2026-03-02T08:00:00Z")
        r = client.post(f"/api/v1/plants/{plant}/scans", files=mp, data=data, headers=auth(key))
        assert r.status_code == 202, r.text
        scan_id = r.json()["id"]
        body = wait_for_scan(client, key, scan_id)
        assert body["status"] == "done", body
        assert body["leaf_count"] == 2  # the two known leaves, measured from files read back from the bucket

        # The files are in the bucket under <prefix>/<farm>/<scan>/, and nowhere on the API's disk
        objects = _objects(endpoint, bucket)
        scan_prefix = next(k for k in objects if k.endswith(f"/{scan_id}/cloud.ply")).rsplit("/", 1)[0]
        assert scan_prefix.startswith(f"{PREFIX}/") and scan_prefix.endswith(f"/{scan_id}")
        kinds = {k.rsplit("/", 1)[1].split(".")[0] for k in objects if k.startswith(scan_prefix + "/")}
        assert kinds == {"cloud", "image", "masks", "camera", "labels"}
        assert _durable_local_files(api) == []
        assert list((api.resolved_storage_dir / ".incoming").iterdir()) == []
        assert list((api.resolved_storage_dir / ".downloads").iterdir()) == []  # temporary downloads removed

        # Downloads stream the stored bytes back
        for kind, path in files.items():
            got = client.get(f"/api/v1/scans/{scan_id}/files/{kind}", headers=auth(key))
            assert got.status_code == 200, (kind, got.text)
            assert got.content == path.read_bytes(), kind
        labels = client.get(f"/api/v1/scans/{scan_id}/files/labels", headers=auth(key))
        assert labels.status_code == 200 and labels.headers["content-type"] == "image/png"
        assert labels.content[:8] == b"\x89PNG\r\n\x1a\n"
        assert int(labels.headers["content-length"]) == objects[f"{scan_prefix}/labels.png"]
        overlay = client.get(f"/api/v1/scans/{scan_id}/overlay.png", headers=auth(key))
        assert overlay.status_code == 200 and overlay.headers["x-leafgrow-background"] == "image", (
            overlay.text
        )
        missing = client.get(f"/api/v1/scans/{scan_id}/files/depth", headers=auth(key))
        assert missing.status_code == 404

        # Reprocessing from another machine: an empty local folder, the same database and bucket
        other = _settings(tmp_path, db_url, bucket, "other")
        for name, value in {
            "LEAFGROW_DATABASE_URL": db_url,
            "LEAFGROW_STORAGE_DIR": str(other.storage_dir),
            "LEAFGROW_DATA_DIR": str(other.data_dir),
            "LEAFGROW_STORAGE_URL": other.storage_url,
        }.items():
            monkeypatch.setenv(name, value)
        monkeypatch.delenv("LEAFGROW_BROKER_URL", raising=False)
        reset_settings_cache()
        try:
            from service.commands import reprocess

            assert reprocess.run(argparse.Namespace(all=True, plant=None, since=None, wait=False)) == 0
        finally:
            reset_settings_cache()
        again = wait_for_scan(client, key, scan_id)
        assert again["status"] == "done" and again["leaf_count"] == 2, again
        assert _durable_local_files(other) == []
        assert list((other.resolved_storage_dir / ".downloads").iterdir()) == []

        # Deleting the scan deletes its objects, and nothing else in the bucket
        raw_client(endpoint).put_object(Bucket=bucket, Key=f"{PREFIX}/unrelated/keep.bin", Body=b"x")
        gone = client.delete(f"/api/v1/scans/{scan_id}", headers=auth(key))
        assert gone.status_code == 204, gone.text
        left = _objects(endpoint, bucket)
        assert not [k for k in left if k.startswith(scan_prefix + "/")]
        assert f"{PREFIX}/unrelated/keep.bin" in left
        assert client.get(f"/api/v1/scans/{scan_id}/files/cloud", headers=auth(key)).status_code == 404


@pytest.mark.redis
@pytest.mark.slow
def test_a_celery_worker_with_its_own_local_folder_processes_from_the_bucket(s3, db_url, tmp_path):
    """The scaled-out shape: API and `leafgrow worker` processes with different local folders, sharing only
    the database, a Redis broker and the bucket."""
    import shutil

    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from tests.workers.harness import Env, RedisServer, start_worker

    if shutil.which("redis-server") is None:
        pytest.skip("redis-server not installed")
    endpoint, bucket = s3
    storage_url = f"s3://{bucket}/{PREFIX}"
    redis_server = RedisServer(tmp_path)
    redis_server.start()
    worker = None
    try:
        s3_vars = {**s3_env(endpoint), "LEAFGROW_STORAGE_URL": storage_url}
        api_env = Env(
            redis_server.url, db_url, tmp_path / "api" / "local", tmp_path / "api" / "data", s3_vars
        )
        worker_env = Env(
            redis_server.url, db_url, tmp_path / "worker" / "local", tmp_path / "worker" / "data", s3_vars
        )
        worker = start_worker(worker_env, tmp_path, "s3w")
        api = api_env.settings(storage_url=storage_url)
        key = new_farm_key(db_url, "S3 worker farm")
        files = write_files(tmp_path / "upload")
        with TestClient(create_app(api)) as client:
            plant = client.post("/api/v1/plants", json={"code": "P1"}, headers=auth(key)).json()["id"]
            mp, data = multipart(files, captured_at="2026-03-02T08:00:00Z")
            r = client.post(f"/api/v1/plants/{plant}/scans", files=mp, data=data, headers=auth(key))
            assert r.status_code == 202, r.text
            scan_id = r.json()["id"]
            body = wait_for_scan(client, key, scan_id, timeout_s=90)
            assert body["status"] == "done" and body["leaf_count"] == 2, (body, worker.text()[-3000:])
            labels = client.get(f"/api/v1/scans/{scan_id}/files/labels", headers=auth(key))
            assert labels.status_code == 200 and labels.content[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"{PREFIX}/" in next(k for k in _objects(endpoint, bucket) if k.endswith("/labels.png"))
        worker_local = tmp_path / "worker" / "local"
        assert [p for p in worker_local.rglob("*") if p.is_file()] == []  # read by download, then removed
        assert _durable_local_files(api) == []
    finally:
        if worker is not None:
            worker.stop()
        redis_server.stop()
