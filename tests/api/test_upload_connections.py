"""No database connection is held while an upload's body streams (issue #32).

Authentication used to open the request's database session and leave it "idle in transaction" for as long
as the body took to arrive: 30 slow robots held the whole pool and every other request failed. Now the key
lookup is its own short transaction; the connection goes back to the pool before the body is read, and the
upload's unit of work takes one again only to write the scan.

Twenty uploads are started against a live uvicorn server; each sends its form fields and the first bytes
of its cloud, then stalls until the test lets it go on. While all twenty are stalled mid-body, no
connection is checked out of the engine's pool and a GET answers.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service.config import Settings
from tests.api.test_limits import LiveServer
from tests.conftest import auth

N_UPLOADS = 20
BOUNDARY = "slowrobot"


def slow_body(code: str, go_on: threading.Event) -> Iterator[bytes]:
    """A multipart upload whose cloud part stops after its first bytes until ``go_on`` is set. The cloud is
    not a point cloud, so each upload ends in a 415 without a scan to process."""
    b = BOUNDARY.encode()
    yield (b"--" + b + b'\r\nContent-Disposition: form-data; name="captured_at"\r\n\r\n2026-03-02T08:00:00Z\r\n'
           + b"--" + b + b'\r\nContent-Disposition: form-data; name="plant_code"\r\n\r\n' + code.encode() + b"\r\n"
           + b"--" + b + b'\r\nContent-Disposition: form-data; name="cloud"; filename="c.txt"\r\n'
           + b"Content-Type: application/octet-stream\r\n\r\n\x00\x01\x02\x03 not a ")  # fmt: skip
    go_on.wait(timeout=120)
    yield b"point cloud\r\n--" + b + b"--\r\n"


def incoming(settings: Settings) -> int:
    """Upload temp files being written: one per upload that got past authentication into its body."""
    return sum(1 for _ in (settings.resolved_storage_dir / ".incoming").iterdir())


def test_slow_uploads_hold_no_database_connection(settings: Settings, farm_key: str, tmp_path: Path):
    from service.db.session import get_engine

    server = LiveServer(settings)
    go_on = threading.Event()
    answers: dict[int, int | str] = {}

    def upload(i: int) -> None:
        try:
            with httpx.Client(base_url=server.url, timeout=120) as c:
                r = c.post("/api/v1/scans", content=slow_body(f"SLOW-{i}", go_on), headers={
                    "Content-Type": f"multipart/form-data; boundary={BOUNDARY}", **auth(farm_key)})  # fmt: skip
            answers[i] = r.status_code
        except httpx.HTTPError as exc:
            answers[i] = type(exc).__name__

    threads = [threading.Thread(target=upload, args=(i,), daemon=True) for i in range(N_UPLOADS)]
    try:
        for t in threads:
            t.start()
        deadline = time.monotonic() + 20
        while incoming(settings) < N_UPLOADS and time.monotonic() < deadline:
            time.sleep(0.05)
        streaming = incoming(settings)
        checked_out = get_engine(settings.resolved_database_url).pool.checkedout()
        print(f"{streaming} uploads stalled mid-body, {checked_out} connections checked out")
        assert streaming == N_UPLOADS, f"only {streaming} of {N_UPLOADS} uploads got past authentication"
        assert checked_out == 0
        with httpx.Client(base_url=server.url, timeout=10) as c:
            r = c.get("/api/v1/plants", headers=auth(farm_key))
        assert r.status_code == 200, r.text
        assert get_engine(settings.resolved_database_url).pool.checkedout() == 0
    finally:
        go_on.set()
        for t in threads:
            t.join(timeout=60)
        server.close()
    assert answers == dict.fromkeys(range(N_UPLOADS), 415), answers
    assert incoming(settings) == 0


@pytest.fixture
def robot_key(settings: Settings, farm_key: str) -> str:
    from tests.api.test_security import _issue
    from tests.api.test_tenancy import farm_of

    return _issue(settings, farm_of(settings, farm_key), "upload")


def test_an_upload_key_still_needs_its_scope_and_its_farm(
    client, settings, farm_key, other_farm_key, robot_key
):
    """Authentication is its own transaction now; what a key may do is unchanged."""
    files = {"cloud": ("c.txt", b"\x00\x01\x02\x03 not a point cloud", "application/octet-stream")}
    data = {"captured_at": "2026-03-02T08:00:00Z", "plant_code": "SCOPE-1"}
    r = client.post("/api/v1/scans", files=files, data=data, headers=auth(robot_key))
    assert r.status_code == 415, r.text  # the upload key may upload: the file is judged
    assert client.get("/api/v1/plants", headers=auth(robot_key)).status_code == 403
    # the refused upload's unit of work was rolled back (its plant too), though authentication committed
    assert client.get("/api/v1/plants", headers=auth(farm_key)).json()["items"] == []
    assert client.post("/api/v1/plants", json={"code": "SCOPE-2"}, headers=auth(robot_key)).status_code == 403
    assert client.get("/api/v1/plants", headers=auth(other_farm_key)).json()["items"] == []
    assert client.post("/api/v1/scans", files=files, data=data).status_code == 401
