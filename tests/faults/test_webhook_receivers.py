"""Webhook receivers that misbehave, against real local HTTP servers (http.server threads on 127.0.0.1).

One alert (leaf 1 of a plant shrinks by 40 % between two scans) is delivered to four receivers:

* flaky: answers 500 to the first POST, then 200 -> retried by the in-process pool, then 'delivered';
* slow: sleeps longer than the delivery timeout (``webhooks.TIMEOUT_S`` patched to 0.5 s) -> ReadTimeout,
  still 'pending' and retried (attempts >= 2);
* unreachable: a closed port -> ConnectError, 'pending' and retried;
* gone: answers 410 -> a permanent 4xx: 'failed' after exactly one attempt, never retried.

Each POST carries ``X-Leafgrow-Signature: sha256=HMAC-SHA256(secret, raw body)`` verified here with the
secret returned at registration, and the delivery log (GET /webhooks/{id}/deliveries) shows attempts,
last_status_code and last_error. While the slow and unreachable receivers keep failing, a scan of another
plant is uploaded and finishes: failing deliveries do not block scan processing.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import socket
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from service.config import Settings
from tests.conftest import auth, new_farm_key, wait_for_scan
from tests.scanfiles import multipart, write_files


def shrink_leaf1_files(out: Path, scale1: float) -> dict[str, Path]:
    """Scan files (no camera file) whose leaf 1 has length and width scale ``scale1`` and leaf 2 is
    unchanged (scale 1)."""
    files = write_files(out, (scale1, 1.0), width_scale=(scale1, 1.0))
    del files["camera"]
    return files


class Receiver:
    """A local HTTP receiver; ``behaviour(n)`` gives (status, sleep_s) for the n-th POST (0-based)."""

    def __init__(self, behaviour) -> None:  # type: ignore[no-untyped-def]
        self.behaviour = behaviour
        self.requests: list[tuple[dict[str, str], bytes]] = []
        self.lock = threading.Lock()
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802
                body = self.rfile.read(int(self.headers.get("Content-Length", "0")))
                with receiver.lock:
                    n = len(receiver.requests)
                    receiver.requests.append(({k.lower(): v for k, v in self.headers.items()}, body))
                status, sleep_s = receiver.behaviour(n)
                if sleep_s:
                    time.sleep(sleep_s)
                try:
                    self.send_response(status)
                    self.send_header("Content-Length", "2")
                    self.end_headers()
                    self.wfile.write(b"ok")
                except OSError:
                    pass  # the client gave up (timeout)

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/hook"
        self.thread = threading.Thread(
            target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True
        )
        self.thread.start()

    def count(self) -> int:
        with self.lock:
            return len(self.requests)

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there any more
    return int(port)


@pytest.fixture
def hook_settings(db_url: str, tmp_path: Path) -> Settings:
    return Settings(
        data_dir=tmp_path / "data",
        database_url=db_url,
        storage_dir=tmp_path / "scans",
        upload_rate_per_minute=1000,
        webhook_allow_private=True,
    )


@pytest.fixture
def hook_client(hook_settings: Settings, monkeypatch: pytest.MonkeyPatch) -> Iterator[object]:
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.usecases import webhooks

    monkeypatch.setattr(webhooks, "TIMEOUT_S", 0.5)
    with TestClient(create_app(hook_settings)) as c:
        yield c


@pytest.fixture
def hook_key(hook_settings: Settings) -> str:
    return new_farm_key(hook_settings.resolved_database_url, "Hook farm")


def deliveries(client, key: str, hook_id: str) -> list[dict]:  # type: ignore[no-untyped-def]
    r = client.get(f"/api/v1/webhooks/{hook_id}/deliveries", headers=auth(key))
    assert r.status_code == 200, r.text
    return list(r.json()["items"])


def wait_until(pred, timeout_s: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"not reached after {timeout_s}s: {what}")


def test_misbehaving_receivers_are_retried_logged_and_do_not_block_scans(
    hook_client, hook_key, tmp_path: Path
):
    client, key = hook_client, hook_key
    flaky = Receiver(lambda n: (500 if n == 0 else 200, 0.0))
    slow = Receiver(lambda n: (200, 3.0))
    gone = Receiver(lambda n: (410, 0.0))
    dead_url = f"http://127.0.0.1:{closed_port()}/hook"
    try:
        hooks = {}
        for name, url in (("flaky", flaky.url), ("slow", slow.url), ("gone", gone.url), ("dead", dead_url)):
            r = client.post("/api/v1/webhooks", json={"url": url}, headers=auth(key))
            assert r.status_code == 201, r.text
            hooks[name] = r.json()
        r = client.post("/api/v1/plants", json={"code": "HOOK-1"}, headers=auth(key))
        assert r.status_code == 201, r.text
        plant = r.json()["id"]
        for i, (scale, at) in enumerate(((1.0, "2026-03-02T08:00:00Z"), (0.6, "2026-03-09T08:00:00Z"))):
            files, data = multipart(shrink_leaf1_files(tmp_path / f"s{i}", scale), captured_at=at)
            r = client.post(f"/api/v1/plants/{plant}/scans", files=files, data=data, headers=auth(key))
            assert r.status_code == 202, r.text
            assert wait_for_scan(client, key, r.json()["id"])["status"] == "done"
        alerts = client.get("/api/v1/alerts", headers=auth(key)).json()["items"]
        assert [a["kind"] for a in alerts] == ["leaf_shrink"], alerts
        alert_id = alerts[0]["id"]

        # flaky: 500, retried after the 1 s backoff, then delivered
        wait_until(
            lambda: deliveries(client, key, hooks["flaky"]["id"])[0]["status"] == "delivered", 30, "flaky"
        )
        d = deliveries(client, key, hooks["flaky"]["id"])
        assert len(d) == 1 and d[0]["alert_id"] == alert_id
        assert d[0]["attempts"] == 2 and d[0]["last_status_code"] == 200 and d[0]["last_error"] is None
        assert flaky.count() == 2
        # gone: a permanent 4xx is failed at once, with its status and error logged
        wait_until(lambda: deliveries(client, key, hooks["gone"]["id"])[0]["status"] == "failed", 30, "gone")
        d = deliveries(client, key, hooks["gone"]["id"])
        assert d[0]["attempts"] == 1 and d[0]["last_status_code"] == 410 and "410" in d[0]["last_error"]
        # slow and unreachable: failing, logged, retried (at least a second attempt, still pending)
        for name, err in (("slow", "Timeout"), ("dead", "ConnectError")):
            hid = hooks[name]["id"]
            wait_until(
                lambda hid=hid: deliveries(client, key, hid)[0]["attempts"] >= 2, 30, f"{name} retried"
            )
            d = deliveries(client, key, hid)[0]
            assert d["status"] == "pending", d
            assert d["last_status_code"] is None and err in (d["last_error"] or ""), d
        # the attempt is counted before the request goes out: wait for it to reach the receiver
        wait_until(lambda: slow.count() >= 2, 30, "the second request to reach the slow receiver")

        # meanwhile a scan of another plant is processed (deliveries still failing and being retried)
        r = client.post("/api/v1/plants", json={"code": "HOOK-2"}, headers=auth(key))
        files, data = multipart(write_files(tmp_path / "other"), captured_at="2026-03-09T09:00:00Z")
        r = client.post(f"/api/v1/plants/{r.json()['id']}/scans", files=files, data=data, headers=auth(key))
        assert r.status_code == 202, r.text
        assert wait_for_scan(client, key, r.json()["id"], timeout_s=30)["status"] == "done"
        assert deliveries(client, key, hooks["dead"]["id"])[0]["status"] == "pending"

        # the 4xx receiver was never asked again (the flaky one's retry came 1 s after its first try)
        assert gone.count() == 1
        # every request was signed with its webhook's secret over the raw body, and names the alert
        for name, rec in (("flaky", flaky), ("slow", slow), ("gone", gone)):
            secret = hooks[name]["secret"]
            for headers, body in rec.requests:
                want = "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()
                assert hmac.compare_digest(headers["x-leafgrow-signature"], want), name
                assert json.loads(body)["alert"]["id"] == alert_id
                assert headers["x-leafgrow-delivery"] == deliveries(client, key, hooks[name]["id"])[0]["id"]
            # and a different secret does not verify
            other = "sha256=" + hmac.new(b"not-the-secret", rec.requests[0][1], hashlib.sha256).hexdigest()
            assert rec.requests[0][0]["x-leafgrow-signature"] != other
    finally:
        for rec in (flaky, slow, gone):
            rec.close()
