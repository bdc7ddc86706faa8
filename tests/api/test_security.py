"""Security properties of the API, plus the observability layer that must not leak them.

* API keys: only a SHA-256 hash is stored (no column of any table holds the key), the key is printed
  once at creation and never again (``farms list``, any API answer); a revoked key is refused.
* Scopes (deps.Reader / Uploader / ReaderOrUploader / Admin), checked over every OpenAPI operation: a
  read key may GET (except the admin-only webhook routes) and may never write (403); an upload key may
  upload and read a scan's status, and gets 403 everywhere else.
* The upload rate limit answers 429 (per key) without reading the body.
* Stored file keys are made by the service, never from the client's file name or content type, and a
  download is served with the sniffed content type.
* Logs: a request id is echoed (sanitised) and put on log records, the access log names the route
  template, and neither the key nor a webhook secret appears anywhere in the records of a request.
* /metrics: latency by route template, scan counters, queue depth read from the database; no ids.
"""

from __future__ import annotations

import argparse
import io
import logging
import re
from contextlib import redirect_stdout
from pathlib import Path

import pytest
from sqlalchemy import MetaData, select

from service.config import Settings
from tests.api.test_tenancy import _call as call_route
from tests.api.test_tenancy import farm_of, operations, seed_farm
from tests.api.test_tenancy import receiver as _receiver
from tests.conftest import auth
from tests.scanfiles import multipart, write_files

CAPTURED = "2026-03-02T08:00:00Z"
receiver = _receiver  # the loopback webhook receiver fixture


def _issue(settings: Settings, farm_id: str, scopes: str) -> str:
    from service.db.models import Farm
    from service.db.session import session_scope
    from service.usecases.farms import issue_key

    with session_scope(settings.resolved_database_url) as s:
        farm = s.get(Farm, farm_id)
        assert farm is not None
        return issue_key(s, farm, name=f"{scopes} key", scopes=scopes).key


def _all_rows_text(settings: Settings) -> str:
    """Every value of every table, as text."""
    from service.db.session import get_engine

    engine = get_engine(settings.resolved_database_url)
    md = MetaData()
    md.reflect(engine)
    out = []
    with engine.connect() as conn:
        for table in md.sorted_tables:
            for row in conn.execute(select(table)):
                out.append(" ".join(str(v) for v in row))
    return "\n".join(out)


# --- keys -------------------------------------------------------------------------------------------


def test_api_keys_are_hashed_at_rest_and_shown_once(client, settings, farm_key, monkeypatch, tmp_path):
    from service.db.models import ApiKey
    from service.db.session import session_scope
    from service.usecases.farms import hash_key

    upload_key = _issue(settings, farm_of(settings, farm_key), "upload")
    # some activity, so last_used_at etc. are written too
    assert client.get("/api/v1/plants", headers=auth(farm_key)).status_code == 200
    dump = _all_rows_text(settings)
    for key in (farm_key, upload_key):
        assert key not in dump
        assert key[10:] not in dump  # nothing beyond the 10-character display prefix
        assert hash_key(key) in dump  # the hash is what is stored
    with session_scope(settings.resolved_database_url) as s:
        rows = s.scalars(select(ApiKey)).all()
        assert {r.key_hash for r in rows} == {hash_key(farm_key), hash_key(upload_key)}
        assert all(len(r.prefix) <= 10 and farm_key.startswith(r.prefix) or upload_key.startswith(r.prefix)
                   for r in rows)  # fmt: skip

    # the CLI prints a new key once, and `farms list` never shows one
    from service.commands import farms as farms_cmd
    from service.config import reset_settings_cache

    monkeypatch.setenv("LEAFGROW_DATABASE_URL", settings.resolved_database_url)
    monkeypatch.setenv("LEAFGROW_DATA_DIR", str(tmp_path / "cli"))
    reset_settings_cache()
    try:
        out = io.StringIO()
        with redirect_stdout(out):
            assert (
                farms_cmd.run(
                    argparse.Namespace(farms_command="create", name="CLI farm", no_auto_plants=False)
                )
                == 0
            )
        new_key = out.getvalue().strip().splitlines()[-1]
        assert new_key.startswith("lg_") and len(new_key) > 40
        out = io.StringIO()
        with redirect_stdout(out):
            assert farms_cmd.run(argparse.Namespace(farms_command="list")) == 0
        assert (
            new_key not in out.getvalue() and farm_key not in out.getvalue() and "CLI farm" in out.getvalue()
        )
    finally:
        reset_settings_cache()
    assert new_key not in _all_rows_text(settings)
    assert client.get("/api/v1/plants", headers=auth(new_key)).status_code == 200


def test_revoked_and_malformed_keys_are_refused(client, settings, farm_key):
    from service.db.base import utcnow
    from service.db.models import ApiKey
    from service.db.session import session_scope
    from service.usecases.farms import hash_key

    read_key = _issue(settings, farm_of(settings, farm_key), "read")
    assert client.get("/api/v1/plants", headers=auth(read_key)).status_code == 200
    with session_scope(settings.resolved_database_url) as s:
        row = s.scalar(select(ApiKey).where(ApiKey.key_hash == hash_key(read_key)))
        assert row is not None
        row.revoked_at = utcnow()
    assert client.get("/api/v1/plants", headers=auth(read_key)).status_code == 401
    assert client.get("/api/v1/plants", headers=auth(farm_key)).status_code == 200
    for header in (
        f"Token {farm_key}",
        farm_key,
        "Bearer ",
        f"Bearer {farm_key[:-1]}",
        f"bearer  {farm_key}x",
    ):
        r = client.get("/api/v1/plants", headers={"Authorization": header})
        assert r.status_code == 401, header


# --- scopes -----------------------------------------------------------------------------------------

ADMIN_ONLY_GETS = {"/api/v1/webhooks", "/api/v1/webhooks/{webhook_id}/deliveries"}  # they show receivers
UPLOAD_SCOPE = {
    ("POST", "/api/v1/plants/{plant_id}/scans"),
    ("POST", "/api/v1/scans"),
    ("GET", "/api/v1/scans/{scan_id}"),
}
PUBLIC = {"/healthz", "/readyz", "/metrics"}


def test_scopes_over_every_route(client, settings, farm_key, tmp_path, receiver):
    farm_id = farm_of(settings, farm_key)
    a = seed_farm(settings, farm_id, tmp_path, "S", receiver)
    read_key = _issue(settings, farm_id, "read")
    upload_key = _issue(settings, farm_id, "upload")
    ops = [(m, p, op) for m, p, op in operations(client.app) if p not in PUBLIC]
    problems = []
    # writes first with the keys that must be refused, so the resources are intact for the reads
    for method, path, op in ops:
        r = call_route(client, method, path, op, a, auth(read_key), tmp_path, "read")
        if method != "GET" or path in ADMIN_ONLY_GETS:
            if r.status_code != 403:
                problems.append(f"read key {method} {path}: {r.status_code} (expected 403)")
        elif r.status_code in (401, 403) or r.status_code >= 500:
            problems.append(f"read key {method} {path}: {r.status_code} {r.text[:120]}")
        r = call_route(client, method, path, op, a, auth(upload_key), tmp_path, "upload")
        if (method, path) in UPLOAD_SCOPE:
            if r.status_code not in (200, 202):
                problems.append(f"upload key {method} {path}: {r.status_code} {r.text[:120]}")
        elif r.status_code != 403:
            problems.append(f"upload key {method} {path}: {r.status_code} (expected 403)")
        if r.status_code == 403:
            assert "scope" in r.json()["detail"]
    assert not problems, "\n".join(problems)


# --- rate limit -------------------------------------------------------------------------------------


def test_upload_rate_limit_is_429_per_key(settings, farm_key, tmp_path):
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    limited = settings.model_copy(update={"upload_rate_per_minute": 2})
    other_key = _issue(limited, farm_of(limited, farm_key), "upload")
    with TestClient(create_app(limited)) as client:
        pid = client.post("/api/v1/plants", json={"code": "RATE-1"}, headers=auth(farm_key)).json()["id"]
        url = f"/api/v1/plants/{pid}/scans"
        codes = []
        for i in range(3):
            files, data = multipart(
                write_files(tmp_path / f"s{i}", 1.0 + i / 10), captured_at=f"2026-03-0{i + 1}T08:00:00Z"
            )
            codes.append(client.post(url, files=files, data=data, headers=auth(farm_key)))
        assert [r.status_code for r in codes] == [202, 202, 429]
        assert "too many uploads" in codes[2].json()["detail"] and "2 per minute" in codes[2].json()["detail"]
        assert 1 <= int(codes[2].headers["Retry-After"]) <= 60
        files, data = multipart(write_files(tmp_path / "o"), captured_at="2026-03-09T08:00:00Z")
        assert client.post(url, files=files, data=data, headers=auth(other_key)).status_code == 202  # per key
        # reads are not rate limited
        assert all(
            client.get(url.removesuffix("/scans"), headers=auth(farm_key)).status_code == 200
            for _ in range(5)
        )
        incoming = limited.resolved_storage_dir / ".incoming"
        assert list(incoming.iterdir()) == []


def test_rate_limit_is_shared_by_api_processes_through_redis(settings, farm_key, tmp_path):
    """Two API processes (two apps) behind one load balancer share one budget per key in Redis."""
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from tests.conftest import REDIS_URL, need_server

    url = need_server("redis", REDIS_URL)
    limited = settings.model_copy(update={"upload_rate_per_minute": 3, "rate_limit_url": url})
    with TestClient(create_app(limited)) as a, TestClient(create_app(limited)) as b:
        pid = a.post("/api/v1/plants", json={"code": "RATE-2"}, headers=auth(farm_key)).json()["id"]
        codes = []
        for i, client in enumerate([a, b, a, b]):
            files, data = multipart(write_files(tmp_path / f"s{i}", 1.0 + i / 10),
                                    captured_at=f"2026-04-0{i + 1}T08:00:00Z")
            r = client.post(f"/api/v1/plants/{pid}/scans", files=files, data=data, headers=auth(farm_key))
            codes.append(r.status_code)
        assert codes == [202, 202, 202, 429]


def test_rate_limiters_slide_and_fail_open():
    import time

    from service.api.ratelimit import MemoryRateLimiter, RedisRateLimiter
    from tests.conftest import REDIS_URL

    limiters = [MemoryRateLimiter(window_s=0.5)]
    if REDIS_URL:
        limiters.append(RedisRateLimiter(REDIS_URL, window_s=0.5, prefix=f"test:{time.time_ns()}:"))
    for lim in limiters:
        assert [lim.hit("k", 2) for _ in range(2)] == [None, None]
        wait = lim.hit("k", 2)
        assert wait is not None and 0 < wait <= 0.5, type(lim).__name__
        assert lim.hit("other", 2) is None  # per key
        time.sleep(0.6)
        assert lim.hit("k", 2) is None, "the window slides"
    dead = RedisRateLimiter("redis://127.0.0.1:1/0")  # nothing listens there
    assert dead.hit("k", 1) is None and dead.hit("k", 1) is None  # an upload is never lost to the limiter


def test_webhook_urls_cannot_target_internal_addresses(client, farm_key):
    internal = ["http://169.254.169.254/latest/meta-data/", "http://localhost:5432/", "http://10.0.0.7/hook",
                "http://[::1]:6379/", "http://127.0.0.1:8000/api/v1/plants", "http://0.0.0.0/"]  # fmt: skip
    codes = [
        client.post("/api/v1/webhooks", json={"url": u}, headers=auth(farm_key)).status_code for u in internal
    ]
    assert codes == [422] * len(internal), codes


# --- file names and content types -------------------------------------------------------------------


def test_stored_names_and_types_never_come_from_the_client(client, settings, farm_key, tmp_path):
    from service.db.models import ScanFile
    from service.db.session import session_scope

    farm_id = farm_of(settings, farm_key)
    pid = client.post("/api/v1/plants", json={"code": "NAMES-1"}, headers=auth(farm_key)).json()["id"]
    files, data = multipart(write_files(tmp_path / "s"), captured_at=CAPTURED)
    evil = {
        "cloud": ("../../etc/passwd", "text/html"),
        "image": ("/etc/shadow", "text/html"),
        "masks": ("..\\..\\windows\\win.ini", "application/x-sh"),
        "camera": ("../" * 20 + "tmp/pwned.json", "text/html"),
    }
    files = {k: (evil[k][0], v[1], evil[k][1]) for k, v in files.items()}
    r = client.post(f"/api/v1/plants/{pid}/scans", files=files, data=data, headers=auth(farm_key))
    assert r.status_code == 202, r.text
    sid = r.json()["id"]
    root = settings.resolved_storage_dir
    with session_scope(settings.resolved_database_url) as s:
        rows = {f.kind: f for f in s.scalars(select(ScanFile).where(ScanFile.scan_id == sid))}
        keys = {k: (f.storage_key, f.content_type) for k, f in rows.items()}
    expected_types = {"cloud": "application/x-ply", "image": "image/png", "masks": "image/png",
                      "camera": "application/json"}  # fmt: skip
    for kind in evil:
        key, ctype = keys[kind]
        assert re.fullmatch(rf"{farm_id}/{sid}/{kind}\.(ply|png|json)", key), key
        assert ctype == expected_types[kind]
        assert (root / key).is_file()
    # nothing was written outside the storage root, and nothing under it but the generated keys
    assert not (tmp_path / "etc").exists() and not Path("/tmp/pwned.json").exists()
    under_root = {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}
    assert {k for k, _ in keys.values()} <= under_root
    assert not any("passwd" in p or "shadow" in p or "win.ini" in p or "pwned" in p for p in under_root)
    # the download carries the sniffed type, never the client's text/html
    r = client.get(f"/api/v1/scans/{sid}/files/cloud", headers=auth(farm_key))
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/x-ply")
    assert r.content == files["cloud"][1]
    for kind in ("..%2F..%2Fetc%2Fpasswd", "passwd", "cloud.ply"):
        assert client.get(f"/api/v1/scans/{sid}/files/{kind}", headers=auth(farm_key)).status_code == 404
    body = client.get(f"/api/v1/scans/{sid}", headers=auth(farm_key)).text
    assert "passwd" not in body and "shadow" not in body


# --- logs and metrics -------------------------------------------------------------------------------


class _Capture(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@pytest.fixture
def captured_logs():
    cap = _Capture()
    cap.setFormatter(logging.Formatter("%(name)s %(levelname)s %(message)s"))
    loggers = [logging.getLogger(), logging.getLogger("leafgrow")]
    old = [(lg, lg.level) for lg in loggers]
    for lg in loggers:
        lg.addHandler(cap)
        lg.setLevel(logging.DEBUG)
    yield cap
    for lg, level in old:
        lg.removeHandler(cap)
        lg.setLevel(level)


def _record_text(rec: logging.LogRecord, fmt: logging.Formatter) -> str:
    from service.logging import JsonFormatter

    extra = " ".join(f"{k}={v!r}" for k, v in vars(rec).items() if k not in ("msg", "args"))
    return " ".join([fmt.format(rec), JsonFormatter().format(rec), extra])


def test_no_secrets_in_logs_and_request_ids_on_records(
    client, settings, farm_key, captured_logs, tmp_path, receiver
):
    settings.webhook_allow_private = True  # the receiver is on loopback
    pid = client.post("/api/v1/plants", json={"code": "LOG-1"}, headers=auth(farm_key)).json()["id"]
    hook = client.post("/api/v1/webhooks", json={"url": receiver + "h"}, headers=auth(farm_key)).json()
    secret = hook["secret"]
    files, data = multipart(write_files(tmp_path / "s"), captured_at=CAPTURED)
    h = dict(auth(farm_key), **{"X-Request-ID": "robot-7.req-0042"})
    r = client.post(f"/api/v1/plants/{pid}/scans", files=files, data=data, headers=h)
    assert r.status_code == 202 and r.headers["x-request-id"] == "robot-7.req-0042"
    client.get("/api/v1/plants", headers=auth(farm_key))
    client.get("/api/v1/plants", headers=auth(farm_key + "x"))  # 401
    client.get(
        f"/api/v1/plants/{pid}", params={"api_key": farm_key}, headers=auth(farm_key)
    )  # key in a query
    client.get(f"/api/v1/plants/{farm_key}", headers=auth(farm_key))  # key pasted into a path: 404
    r = client.get(
        "/api/v1/plants", headers={**auth(farm_key), "X-Request-ID": "evil\r\nlevel=ERROR msg=forged"}
    )
    forged = r.headers["x-request-id"]
    assert re.fullmatch(r"[0-9a-f]{32}", forged)  # replaced, never echoed
    # the test client's own http logger prints the URL it was asked to fetch: that is the client, not us
    recs = [rec for rec in captured_logs.records if not rec.name.startswith(("httpx", "httpcore"))]
    texts = [_record_text(rec, captured_logs.formatter) for rec in recs]  # type: ignore[arg-type]
    for t in texts:
        assert farm_key not in t and farm_key[3:] not in t, t
        assert secret not in t, t
        assert "forged" not in t
    access = [rec for rec in recs if rec.name == "leafgrow.access"]
    assert len(access) >= 7
    upload_line = next(rec.getMessage() for rec in access if "robot-7.req-0042" in rec.getMessage())
    assert "route=/api/v1/plants/{plant_id}/scans" in upload_line and "status=202" in upload_line
    assert (
        next(rec for rec in access if "robot-7.req-0042" in rec.getMessage()).request_id == "robot-7.req-0042"
    )
    assert any("lg_[redacted]" in rec.getMessage() for rec in access)
    assert all(getattr(rec, "request_id", None) for rec in access)
    # a record the application itself logs while handling a request carries that request's id too
    app_recs = [rec for rec in captured_logs.records if rec.name == "leafgrow.upload"]
    assert app_recs and all(getattr(rec, "request_id", None) == "robot-7.req-0042" for rec in app_recs)
    assert farm_key not in " ".join(_record_text(rec, captured_logs.formatter) for rec in app_recs)  # type: ignore[arg-type]


def test_metrics(client, settings, farm_key, tmp_path, receiver):
    from service.api.observability import observe_scan
    from service.db.models import Scan
    from service.db.session import session_scope

    def value(text: str, name: str, **labels: str) -> float:
        lab = ",".join(f'{k}="{v}"' for k, v in labels.items())
        m = re.search(rf"^{re.escape(name)}{re.escape('{' + lab + '}') if lab else ''} (\S+)$", text, re.M)
        return float(m.group(1)) if m else 0.0

    a = seed_farm(settings, farm_of(settings, farm_key), tmp_path, "M", receiver)
    before = client.get("/metrics").text
    with session_scope(settings.resolved_database_url) as s:
        for sid, st in ((a.scan1, "queued"), (a.scan2, "processing")):
            s.get(Scan, sid).status = st  # type: ignore[union-attr]
    observe_scan("done", {"detect": 0.2, "measure": 1.5, "bogus": float("nan")})
    observe_scan("failed", {"detect": 0.1})
    observe_scan("weird-status", None)
    for _ in range(3):
        client.get(f"/api/v1/plants/{a.plant}", headers=auth(farm_key))
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    t = r.text
    assert value(t, "leafgrow_scans_queue_depth", status="queued") == 1
    assert value(t, "leafgrow_scans_queue_depth", status="processing") == 1
    for st in ("done", "failed", "other"):
        assert value(t, "leafgrow_scans_processed_total", status=st) == value(before, "leafgrow_scans_processed_total",
                                                                              status=st) + 1  # fmt: skip
    assert value(t, "leafgrow_scans_failed_total") == value(before, "leafgrow_scans_failed_total") + 1
    assert value(t, "leafgrow_scan_stage_duration_seconds_count", stage="detect") == value(
        before, "leafgrow_scan_stage_duration_seconds_count", stage="detect") + 2  # fmt: skip
    assert 'stage="bogus"' not in t
    route = dict(method="GET", route="/api/v1/plants/{plant_id}", status="200")
    assert value(t, "leafgrow_http_request_duration_seconds_count", **route) == value(
        before, "leafgrow_http_request_duration_seconds_count", **route) + 3  # fmt: skip
    for secret in a.secrets():
        assert secret not in t  # templates, never ids
    assert farm_key not in t
