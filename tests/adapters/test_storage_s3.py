"""The storage contract on both backends (local files and S3 through a real S3 API server on localhost),
then what only the bucket has: multipart uploads, prefixes, presigned URLs, errors of an unreachable or
missing bucket, and the factory that reads ``LEAFGROW_STORAGE_URL``."""

from __future__ import annotations

import hashlib
import multiprocessing
import socket
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from service.adapters.storage import (
    LocalStorage,
    NotFound,
    S3Storage,
    Storage,
    StorageError,
    TempUpload,
    make_storage,
    parse_storage_url,
)
from service.config import Settings
from tests.s3server import S3_ENV_CLEARED, moto_server, new_bucket, raw_client, s3_env

MiB = 1024 * 1024


@pytest.fixture(scope="module")
def s3_endpoint():
    with moto_server() as endpoint:
        yield endpoint


@pytest.fixture
def aws_env(s3_endpoint, monkeypatch):
    for name in S3_ENV_CLEARED:
        monkeypatch.delenv(name, raising=False)
    for name, value in s3_env(s3_endpoint).items():
        monkeypatch.setenv(name, value)
    return s3_endpoint


@pytest.fixture
def bucket(aws_env):
    return new_bucket(aws_env)


@pytest.fixture(params=["local", "s3"])
def store(request, tmp_path) -> Storage:
    """Each backend as the factory makes it from the settings."""
    if request.param == "local":
        return make_storage(Settings(data_dir=tmp_path / "data", storage_dir=tmp_path / "scans"))
    bucket = request.getfixturevalue("bucket")
    return make_storage(
        Settings(
            data_dir=tmp_path / "data", storage_dir=tmp_path / "scratch", storage_url=f"s3://{bucket}/lg/t"
        )
    )


def _random_bytes(n: int, seed: int = 0) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


def _upload(store: Storage, data: bytes, field: str = "cloud") -> TempUpload:
    upload = store.new_upload(field, limit_bytes=len(data) + 1)
    for i in range(0, len(data), 65536):  # as the multipart receiver writes it: chunk by chunk
        upload.write(data[i : i + 65536])
    upload.finish()
    return upload


def _incoming(store: Storage) -> list[Path]:
    return list((store.root / ".incoming").iterdir())


# -- the contract, on both backends ------------------------------------------------------------------------


def test_both_backends_implement_the_protocol(store):
    assert isinstance(store, Storage)
    assert isinstance(store, LocalStorage | S3Storage)


def test_a_committed_upload_reads_back_byte_for_byte(store):
    data = _random_bytes(300_000)
    upload = _upload(store, data)
    assert upload.sha256 == hashlib.sha256(data).hexdigest()
    key = "farm-a/scan-1/cloud.ply"
    assert not store.exists(key)
    store.commit(upload, key)
    assert not upload.path.exists() and _incoming(store) == []  # the temporary file is gone
    assert store.exists(key) and store.size(key) == len(data)
    assert store.get_bytes(key) == data
    download = store.stream(key, chunk_bytes=65536)
    assert download.size == len(data)
    chunks = list(download)
    assert b"".join(chunks) == data and len(chunks) == 5  # 300 000 B in 64 KiB chunks, never all at once
    assert max(len(c) for c in chunks) <= 65536
    with store.open_local(key) as path:
        assert path.name == "cloud.ply"  # readers that look at the suffix see the key's
        assert hashlib.sha256(path.read_bytes()).hexdigest() == upload.sha256


def test_put_bytes_writes_and_overwrites(store):
    key = "farm-a/scan-1/labels.png"
    store.put_bytes(key, b"first")
    assert store.get_bytes(key) == b"first"
    store.put_bytes(key, b"second, longer")
    assert store.get_bytes(key) == b"second, longer" and store.size(key) == 14
    store.put_bytes("farm-a/scan-1/empty.bin", b"")
    assert store.exists("farm-a/scan-1/empty.bin") and store.get_bytes("farm-a/scan-1/empty.bin") == b""


def test_a_missing_key_is_not_found_everywhere(store):
    key = "farm-a/scan-404/cloud.ply"
    assert not store.exists(key)
    for read in (store.get_bytes, store.size, store.stream):
        with pytest.raises(NotFound):
            read(key)
    with pytest.raises(FileNotFoundError), store.open_local(key):  # NotFound is a FileNotFoundError too
        pass
    assert list((store.root / ".downloads").iterdir() if (store.root / ".downloads").exists() else []) == []
    assert issubclass(NotFound, StorageError)  # retried like any storage failure by the workers


def test_delete_prefix_removes_one_scan_and_nothing_beside_it(store):
    for key in ("f/scan1/a.png", "f/scan1/b.png", "f/scan1/sub/c.bin", "f/scan10/a.png", "f/scan2/a.png"):
        store.put_bytes(key, key.encode())
    store.delete_prefix("f/scan1")
    assert [store.exists(k) for k in ("f/scan1/a.png", "f/scan1/b.png", "f/scan1/sub/c.bin")] == [False] * 3
    assert store.get_bytes("f/scan10/a.png") == b"f/scan10/a.png"  # a longer name with the same start stays
    assert store.get_bytes("f/scan2/a.png") == b"f/scan2/a.png"
    store.delete_prefix("f/scan1")  # again: nothing left, no error
    store.delete_prefix("f/scan2/a.png")  # one file
    assert not store.exists("f/scan2/a.png") and store.exists("f/scan10/a.png")


@pytest.mark.parametrize(
    "bad", ["", "../x", "/etc/passwd", "a//b", "a/./b", "a/../../b", "a/b/..", "a\\b", "a/\nb"]
)
def test_keys_that_could_leave_the_root_are_refused(store, bad):
    with pytest.raises(ValueError, match="invalid storage key"):
        store.put_bytes(bad, b"x")
    with pytest.raises(ValueError, match="invalid storage key"):
        store.exists(bad)
    with pytest.raises(ValueError, match="invalid storage key"):
        store.delete_prefix(bad)
    upload = _upload(store, b"data")
    with pytest.raises(ValueError, match="invalid storage key"):
        store.commit(upload, bad)
    upload.discard()


def test_the_storage_is_writable(store):
    store.check_writable()
    assert _incoming(store) == []  # the probe leaves nothing behind


def test_concurrent_writers_and_readers(store):
    errors: list[BaseException] = []

    def work(i: int) -> None:
        try:
            for j in range(5):
                key = f"f/scan{i}/part{j}.bin"
                data = _random_bytes(20_000 + j, seed=100 * i + j)
                store.put_bytes(key, data)
                assert store.get_bytes(key) == data
        except BaseException as exc:  # noqa: BLE001 (reported below)
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []


def test_presigned_urls_are_for_the_bucket_only(store):
    store.put_bytes("f/s/image.png", b"\x89PNG fake")
    url = store.presigned_url("f/s/image.png", filename="image.png", content_type="image/png")
    if isinstance(store, LocalStorage):
        assert url is None  # the API serves local files itself
        return
    r = httpx.get(url)
    assert r.status_code == 200 and r.content == b"\x89PNG fake"
    assert r.headers["content-type"] == "image/png"
    assert r.headers["content-disposition"] == 'attachment; filename="image.png"'


# -- what only the bucket has -----------------------------------------------------------------------------


def test_a_large_upload_goes_in_parts_and_keeps_its_sha256(bucket, aws_env, tmp_path):
    store = S3Storage(bucket, "scans", scratch=tmp_path, part_bytes=5 * MiB)
    data = _random_bytes(12 * MiB, seed=7)
    upload = _upload(store, data)
    store.commit(upload, "f/s/cloud.ply")
    head = raw_client(aws_env).head_object(Bucket=bucket, Key="scans/f/s/cloud.ply")
    assert head["ETag"].strip('"').endswith("-3")  # a multipart upload of 5 + 5 + 2 MiB
    assert head["ContentLength"] == len(data)
    assert store.sha256("f/s/cloud.ply") == hashlib.sha256(data).hexdigest()
    with store.open_local("f/s/cloud.ply") as path:  # downloaded in ranged parts
        assert path.stat().st_size == len(data)
        assert hashlib.sha256(path.read_bytes()).hexdigest() == upload.sha256
        assert store.root / ".downloads" in path.parents
    assert not path.exists() and list((store.root / ".downloads").iterdir()) == []


def test_objects_live_under_the_prefix_and_prefixes_do_not_mix(bucket, aws_env, tmp_path):
    a = make_storage(Settings(storage_dir=tmp_path / "a", storage_url=f"s3://{bucket}/site-a/"))
    b = make_storage(Settings(storage_dir=tmp_path / "b", storage_url=f"s3://{bucket}/site-b"))
    whole = make_storage(Settings(storage_dir=tmp_path / "c", storage_url=f"s3://{bucket}"))
    a.put_bytes("f/s/x.bin", b"from a")
    b.put_bytes("f/s/x.bin", b"from b")
    assert a.get_bytes("f/s/x.bin") == b"from a" and b.get_bytes("f/s/x.bin") == b"from b"
    assert whole.get_bytes("site-a/f/s/x.bin") == b"from a"  # no prefix: keys are the bucket's keys
    a.delete_prefix("f/s")
    assert not a.exists("f/s/x.bin") and b.get_bytes("f/s/x.bin") == b"from b"
    listed = raw_client(aws_env).list_objects_v2(Bucket=bucket).get("Contents", [])
    assert [o["Key"] for o in listed] == ["site-b/f/s/x.bin"]


@pytest.mark.slow  # 1005 objects to put: about 20 s
def test_delete_prefix_pages_past_1000_objects(bucket, aws_env, tmp_path):
    store = S3Storage(bucket, "p", scratch=tmp_path)
    client = raw_client(aws_env)
    with ThreadPoolExecutor(8) as pool:  # the test's own client, 8 at a time: the same objects, sooner
        list(
            pool.map(
                lambda i: client.put_object(Bucket=bucket, Key=f"p/f/s/{i:04d}.bin", Body=b"x"), range(1005)
            )
        )
    store.put_bytes("f/other/keep.bin", b"keep")
    store.delete_prefix("f/s")
    left = [o["Key"] for o in client.list_objects_v2(Bucket=bucket).get("Contents", [])]
    assert left == ["p/f/other/keep.bin"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_endpoint_is_a_storage_error_without_secrets(aws_env, monkeypatch, tmp_path):
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{_free_port()}")  # nothing listens there
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
    store = make_storage(Settings(storage_dir=tmp_path, storage_url="s3://leafgrow/scans"))
    with pytest.raises(StorageError) as info:
        store.put_bytes("f/s/a.bin", b"x")
    assert not isinstance(info.value, NotFound)
    assert "leafgrow-test-secret" not in str(info.value)
    with pytest.raises(StorageError):
        store.check_writable()
    with pytest.raises(StorageError), store.open_local("f/s/a.bin"):
        pass
    upload = _upload(store, b"data")
    with pytest.raises(StorageError):
        store.commit(upload, "f/s/a.bin")
    assert upload.path.exists()  # left for the caller to discard
    upload.discard()


def test_a_missing_bucket_is_not_writable(aws_env, tmp_path):
    store = make_storage(Settings(storage_dir=tmp_path, storage_url="s3://no-such-bucket-leafgrow/x"))
    with pytest.raises(StorageError) as info:
        store.check_writable()
    assert not isinstance(info.value, NotFound) and "NoSuchBucket" in str(info.value)


def _child_round_trip(store: S3Storage, conn) -> None:  # noqa: ANN001
    try:
        store.put_bytes("f/child/a.bin", b"from the child")
        conn.send(store.get_bytes("f/child/a.bin"))
    except BaseException as exc:  # noqa: BLE001 (sent to the parent)
        conn.send(repr(exc))


def test_a_forked_worker_child_uses_a_client_of_its_own(bucket, tmp_path):
    """As under Celery's prefork pool: the parent used the client before the fork."""
    store = S3Storage(bucket, "fork", scratch=tmp_path)
    store.put_bytes("f/parent/a.bin", b"parent")
    ctx = multiprocessing.get_context("fork")
    parent_end, child_end = ctx.Pipe()
    child = ctx.Process(target=_child_round_trip, args=(store, child_end))
    child.start()
    got = parent_end.recv() if parent_end.poll(60) else "no answer"
    child.join(30)
    assert got == b"from the child"
    assert (
        store.get_bytes("f/child/a.bin") == b"from the child"
        and store.get_bytes("f/parent/a.bin") == b"parent"
    )


# -- the factory ------------------------------------------------------------------------------------------


def test_without_a_storage_url_files_stay_local(tmp_path, monkeypatch):
    monkeypatch.delenv("LEAFGROW_STORAGE_URL", raising=False)
    settings = Settings(data_dir=tmp_path / "data")
    store = make_storage(settings)
    assert isinstance(store, LocalStorage) and store.root == (tmp_path / "data" / "scans").resolve()


def test_the_storage_url_comes_from_the_environment(aws_env, monkeypatch, tmp_path):
    monkeypatch.setenv("LEAFGROW_STORAGE_URL", "s3://my-bucket/a/b/")
    monkeypatch.setenv("LEAFGROW_STORAGE_DIR", str(tmp_path / "scratch"))
    store = make_storage(Settings())
    assert isinstance(store, S3Storage)
    assert (store.bucket, store.prefix, store.endpoint_url) == ("my-bucket", "a/b", aws_env)
    assert store.addressing_style == "path"  # a custom endpoint (MinIO, Ceph): no wildcard DNS needed
    assert store.root == (tmp_path / "scratch").resolve() and (store.root / ".incoming").is_dir()


def test_aws_itself_gets_virtual_host_addressing(monkeypatch, tmp_path):
    for name in ("AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3"):
        monkeypatch.delenv(name, raising=False)
    store = make_storage(Settings(storage_dir=tmp_path, storage_url="s3://b"))
    assert isinstance(store, S3Storage) and store.endpoint_url is None and store.addressing_style == "auto"
    forced = make_storage(Settings(storage_dir=tmp_path, storage_url="s3://b/p?addressing_style=virtual"))
    assert isinstance(forced, S3Storage) and forced.addressing_style == "virtual"


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("gs://bucket/p", "only s3://"),
        ("/var/scans", "only s3://"),
        ("s3:///prefix", "no bucket"),
        ("s3://key:secret@bucket/p", "AWS_\\* variables"),
        ("s3://bucket/p?region=eu", "unknown option 'region'"),
        ("s3://bucket/p?addressing_style=sideways", "addressing_style must be"),
        ("s3://bucket/a/../b", "invalid storage key"),
    ],
)
def test_bad_storage_urls_stop_at_start(url, message, tmp_path):
    with pytest.raises(ValueError, match=message):
        make_storage(Settings(storage_dir=tmp_path, storage_url=url))


def test_parse_storage_url():
    assert parse_storage_url("s3://b") == ("b", "", {})
    assert parse_storage_url("s3://b/x/y/") == ("b", "x/y", {})
    assert parse_storage_url("s3://b/x?addressing_style=path") == ("b", "x", {"addressing_style": "path"})
