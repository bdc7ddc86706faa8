"""Request body limits (issue #33): every body is limited before anything reads or parses it.

JSON routes had no limit and FastAPI parses a JSON body before it authenticates: one unauthenticated
100 MB POST added ~570 MB to the API process and blocked the event loop. Now a Content-Length over
``max_json_bytes`` is a 413 before the application runs, a chunked body is cut with 413 at the limit, the
upload routes keep their larger per-file limit, and a multipart upload carries at most 50 text fields of
at most 64 KiB each.

The 100 MB test runs a real uvicorn server in a thread (the TestClient would read the client's whole
generator into memory first) and measures the process's allocations with tracemalloc.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.config import Settings
from tests.api.test_bad_uploads import leftovers, scan_rows
from tests.conftest import auth
from tests.scanfiles import multipart, write_files

CAPTURED = "2026-03-02T08:00:00Z"
MiB = 1024 * 1024


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LiveServer:
    """The app served by uvicorn in a thread of this process, on a loopback port."""

    def __init__(self, settings: Settings) -> None:
        import uvicorn

        from service.api.app import create_app

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(create_app(settings), host="127.0.0.1", port=self.port, log_level="warning",
                                lifespan="on")  # fmt: skip
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True, name="live-api")
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            assert time.monotonic() < deadline and self.thread.is_alive(), "server did not start"
            time.sleep(0.02)

    def close(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=20)


@pytest.fixture
def live(settings: Settings) -> Iterator[LiveServer]:
    server = LiveServer(settings)
    yield server
    server.close()


def asgi_request(
    app: Any, method: str, path: str, headers: dict[str, str], chunks: list[bytes]
) -> tuple[int, bytes, int]:
    """Call the ASGI app directly: (status, body, how many body messages the app pulled)."""
    pulled = 0
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        nonlocal pulled
        if pulled < len(chunks):
            pulled += 1
            return {"type": "http.request", "body": chunks[pulled - 1], "more_body": pulled < len(chunks)}
        return {"type": "http.disconnect"}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method,
             "scheme": "http", "path": path, "raw_path": path.encode(), "root_path": "", "query_string": b"",
             "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()],
             "client": ("127.0.0.1", 5000), "server": ("127.0.0.1", 80), "state": {}}  # fmt: skip
    asyncio.run(app(scope, receive, send))
    start = next(m for m in sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return int(start["status"]), body, pulled


# --- JSON routes ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("framing", ["chunked", "content-length"])
def test_unauthenticated_100mb_json_post_is_413_without_reading_it(live: LiveServer, framing: str):
    chunk = b" " * (64 * 1024)  # the same object each time: the client allocates nothing per chunk
    n_chunks = 1600  # 100 MiB
    pulled = 0

    def body() -> Iterator[bytes]:
        nonlocal pulled
        yield b'{"code": "'
        for _ in range(n_chunks):
            pulled += 1
            yield chunk
        yield b'"}'

    headers = {"Content-Type": "application/json"}
    if framing == "content-length":
        headers["Content-Length"] = str(n_chunks * len(chunk) + 12)
    tracemalloc.start()
    try:
        with httpx.Client(base_url=live.url, timeout=60) as c:
            r = c.post("/api/v1/plants", content=body(), headers=headers)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    print(f"{framing}: HTTP {r.status_code}, tracemalloc peak {peak / MiB:.1f} MiB, "
          f"client sent {pulled * len(chunk) / MiB:.0f} of {n_chunks * len(chunk) / MiB:.0f} MiB")  # fmt: skip
    assert r.status_code == 413, r.text
    assert r.json()["detail"] == "request body: larger than the limit of 1 MiB for this route"
    assert peak < 20 * MiB, f"{peak / MiB:.1f} MiB"
    assert pulled < n_chunks // 2, "the server stopped reading long before the end"


@pytest.fixture
def small_json(settings: Settings) -> Settings:
    return settings.model_copy(update={"max_json_bytes": 2048})


@pytest.fixture
def small_client(small_json: Settings) -> Iterator[Any]:
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    with TestClient(create_app(small_json)) as c:
        yield c


def test_json_limit_comes_before_authentication_and_parsing(small_client, farm_key):
    big = b'{"code": "P-1", "cultivar": "' + b"x" * 3000 + b'"}'
    for headers in ({}, auth(farm_key)):
        r = small_client.post(
            "/api/v1/plants", content=big, headers={"Content-Type": "application/json", **headers}
        )
        assert r.status_code == 413, r.text
        assert r.json()["detail"] == "request body: larger than the limit of 2 KiB for this route"
        # chunked: no Content-Length, counted while it streams
        r = small_client.post("/api/v1/plants", content=iter([big[:1500], big[1500:]]),
                              headers={"Content-Type": "application/json", **headers})  # fmt: skip
        assert r.status_code == 413, r.text
    r = small_client.post("/api/v1/plants", json={"code": "P-1"})
    assert r.status_code == 401
    just_under = b'{"code": "P-1"}' + b" " * 2000  # 2015 bytes
    r = small_client.post(
        "/api/v1/plants", content=just_under, headers={"Content-Type": "application/json", **auth(farm_key)}
    )
    assert r.status_code == 201, r.text


def test_content_length_over_the_limit_is_413_before_the_app_reads_a_byte(small_json):
    from service.api.app import create_app
    from service.api.limits import upload_body_limit

    app = create_app(small_json)
    json_headers = {"content-type": "application/json", "content-length": str(10 * MiB)}
    status, body, pulled = asgi_request(app, "POST", "/api/v1/plants", json_headers, [b"{}"])
    assert (status, pulled) == (413, 0), body
    # the upload routes take more, but not without end
    limit = upload_body_limit(small_json)
    for path in ("/api/v1/scans", "/api/v1/plants/abc/scans"):
        over = {"content-type": "multipart/form-data; boundary=B", "content-length": str(limit + 1)}
        status, body, pulled = asgi_request(app, "POST", path, over, [b"--B--\r\n"])
        assert (status, pulled) == (413, 0), (path, body)
        under = dict(over, **{"content-length": str(10 * MiB)})
        status, body, _ = asgi_request(app, "POST", path, under, [b"--B--\r\n"])
        assert status == 401, (path, body)  # the request goes on: no key
    # a chunked JSON body is read up to the limit, then cut
    chunks = [b" " * 1024] * 100
    status, body, pulled = asgi_request(
        app, "POST", "/api/v1/plants", {"content-type": "application/json"}, chunks
    )
    assert status == 413 and pulled == 3, (status, pulled, body)


def test_upload_routes_keep_their_file_limit(small_client, small_json, farm_key, tmp_path: Path):
    files, data = multipart(write_files(tmp_path / "s"), captured_at=CAPTURED, plant_code="UP-1")
    assert len(files["cloud"][1]) > 100 * small_json.max_json_bytes  # 288 KB cloud, 2 KiB JSON limit
    r = small_client.post("/api/v1/scans", files=files, data=data, headers=auth(farm_key))
    assert r.status_code == 202, r.text


# --- multipart text fields -----------------------------------------------------------------------------


def test_3000_text_fields_are_413_naming_the_field_and_leave_nothing(client, settings, farm_key, tmp_path):
    files, data = multipart(write_files(tmp_path / "s"), captured_at=CAPTURED, plant_code="MANY-1")
    data.update({f"f{i}": "x" for i in range(3000)})
    r = client.post("/api/v1/scans", files=files, data=data, headers=auth(farm_key))
    assert r.status_code == 413, r.text
    body = r.json()
    assert body["field"] == "f48" and body["detail"] == "f48: too many form fields (at most 50 text fields)"
    assert scan_rows(settings) == 0 and leftovers(settings) == []


def test_a_text_field_over_64_kib_is_413_naming_it(client, settings, farm_key, tmp_path):
    files, data = multipart(write_files(tmp_path / "s"), captured_at=CAPTURED, plant_code="x" * (65 * 1024))
    r = client.post("/api/v1/scans", files=files, data=data, headers=auth(farm_key))
    assert r.status_code == 413, r.text
    assert r.json() == {"detail": "plant_code: text field longer than 64 KiB", "field": "plant_code"}
    assert scan_rows(settings) == 0 and leftovers(settings) == []


def test_long_part_headers_are_422(client, settings, farm_key):
    """The parser's own limit (8 headers of ~4 KiB a part): part headers are never buffered without end."""
    body = (b'--XX\r\nContent-Disposition: form-data; name="captured_at"\r\nX-Pad: ' + b"p" * (17 * 1024)
            + b"\r\n\r\n" + CAPTURED.encode() + b"\r\n--XX--\r\n")  # fmt: skip
    r = client.post("/api/v1/scans", content=body,
                    headers={"Content-Type": "multipart/form-data; boundary=XX", **auth(farm_key)})  # fmt: skip
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith("malformed multipart body")
    assert scan_rows(settings) == 0 and leftovers(settings) == []
