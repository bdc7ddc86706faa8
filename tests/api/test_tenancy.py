"""Tenant isolation over every route and method of the API.

The routes come from ``app.openapi()["paths"]`` (so a new route is covered without editing this file),
and every route that is *not* in the OpenAPI document must be on a short allow-list (docs, the schema,
static dashboard assets). Farm A gets one of everything (plant, two finished scans with stored files,
leaves, observations, a caliper measurement, an alert, a webhook and its delivery), inserted directly
into the database so the test does not depend on the pipeline. Then:

* without a key, every route but /healthz, /readyz and /metrics answers 401;
* with farm B's admin key, every route that names a resource in its path answers 404 when given A's ids,
  and no answer of any route (lists, creates, uploads, queries filtered by A's ids) contains any of A's
  ids, codes or secrets; B's bodies that reference A's ids (merge into, relink to) are 404 too;
* afterwards A's data is unchanged, and the same calls with A's key find the resources (not 404), which
  proves the 404s above come from the tenant check and not from a broken request.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select

from service.config import Settings
from tests.conftest import auth, wait_for_scan
from tests.scanfiles import multipart, write_files

# Routes answered without a key, and routes outside the OpenAPI document that are allowed to exist.
PUBLIC = {"/healthz", "/readyz", "/metrics"}
UNLISTED_ALLOWED = {"/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc", "/"}  # + /static/... (GET)
STATIC_PREFIX = "/static/"


def unlisted_ok(path: str, method: str) -> bool:
    return path in UNLISTED_ALLOWED or (path.startswith(STATIC_PREFIX) and method in ("GET", "HEAD"))


PATH_PARAMS = {"plant_id": "plant", "scan_id": "scan1", "leaf_id": "leaf1", "alert_id": "alert",
               "webhook_id": "webhook", "observation_id": "obs_l2_s1", "kind": None}  # fmt: skip
KIND = "cloud"
S1_AT = datetime(2026, 3, 2, 8, 0, tzinfo=UTC)
S2_AT = S1_AT + timedelta(days=7)


@dataclass
class Seed:
    farm: str
    plant: str
    plant_code: str
    scan1: str
    scan2: str
    leaf1: str
    leaf2: str
    leaf3: str
    obs: list[str]
    obs_l2_s1: str
    alert: str
    webhook: str
    webhook_secret: str
    delivery: str
    manual: str
    storage_keys: list[str] = field(default_factory=list)
    hook_url: str = ""

    def secrets(self) -> list[str]:
        """Ids and secrets of this farm that must never appear in another farm's answers (the plant code
        is not here: B legitimately uploads by the same code and then sees its own plant of that name)."""
        return [self.farm, self.plant, self.scan1, self.scan2, self.leaf1, self.leaf2,
                self.leaf3, *self.obs, self.alert, self.webhook, self.webhook_secret, self.delivery,
                self.manual]  # fmt: skip


def seed_farm(
    settings: Settings, farm_id: str, tmp: Path, tag: str, hook_url: str = "http://127.0.0.1:9/"
) -> Seed:
    """Insert one of every resource for ``farm_id`` (scans 'done', files really stored)."""
    from service.db.models import (
        Alert,
        Leaf,
        LeafObservation,
        ManualMeasurement,
        Plant,
        PlantObservation,
        Scan,
        ScanFile,
        Webhook,
        WebhookDelivery,
    )  # fmt: skip
    from service.db.session import session_scope

    files = write_files(tmp / f"seed-{tag}")
    files["labels"] = files["masks"]  # what the pipeline stores: the 16-bit labels it measured
    ext = {"cloud": "ply", "image": "png", "masks": "png", "camera": "json", "labels": "png"}
    ctype = {
        "cloud": "application/x-ply",
        "image": "image/png",
        "masks": "image/png",
        "camera": "application/json",
        "labels": "image/png",
    }
    root = settings.resolved_storage_dir
    code = f"{tag}-PLANT-{farm_id[:6]}"
    with session_scope(settings.resolved_database_url) as s:
        plant = Plant(farm_id=farm_id, code=code, cultivar="Moneymaker", next_leaf_number=4)
        s.add(plant)
        s.flush()
        scans = []
        keys = []
        for i, at in enumerate((S1_AT, S2_AT)):
            sc = Scan(farm_id=farm_id, plant_id=plant.id, captured_at=at, status="done", stage="done",
                      progress=100.0, content_sha256=f"{tag}{i}".ljust(64, "0"), leaf_count=2,
                      plant_height_mm=100.0, pipeline_version="test", method="leafgrow", attempts=1,
                      finished_at=at)  # fmt: skip
            s.add(sc)
            s.flush()
            for kind, src in files.items():
                key = f"{farm_id}/{sc.id}/{kind}.{ext[kind]}"
                dest = root / key
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src, dest)
                keys.append(key)
                s.add(ScanFile(scan_id=sc.id, kind=kind, storage_key=key, sha256="0" * 64,
                               size_bytes=dest.stat().st_size, content_type=ctype[kind]))  # fmt: skip
            s.add(PlantObservation(farm_id=farm_id, plant_id=plant.id, scan_id=sc.id, captured_at=at,
                                   height_mm=100.0 + i, leaf_count=2, pipeline_version="test"))  # fmt: skip
            scans.append(sc)
        leaves = []
        for n in (1, 2, 3):
            lf = Leaf(farm_id=farm_id, plant_id=plant.id, number=n, status="active", first_seen_at=S1_AT,
                      last_seen_at=S2_AT, centroid_mm=[0.0, 0.0, 400.0], length_mm=30.0, width_mm=16.0)  # fmt: skip
            s.add(lf)
            leaves.append(lf)
        s.flush()
        # leaf1 in both scans (splittable), leaf2 in scan1, leaf3 in scan2 (mergeable into leaf2)
        placement = [(leaves[0], scans[0], 1), (leaves[0], scans[1], 1), (leaves[1], scans[0], 2),
                     (leaves[2], scans[1], 2)]  # fmt: skip
        obs = []
        for lf, sc, label in placement:
            o = LeafObservation(farm_id=farm_id, plant_id=plant.id, scan_id=sc.id, leaf_id=lf.id,
                                captured_at=sc.captured_at, label=label, length_mm=30.0, width_mm=16.0,
                                area_mm2=380.0, centroid_mm=[0.0, 0.0, 400.0], n_points=900, flags=[],
                                method="leafgrow", pipeline_version="test")  # fmt: skip
            s.add(o)
            obs.append(o)
        s.flush()
        alert = Alert(farm_id=farm_id, plant_id=plant.id, leaf_id=leaves[0].id, scan_id=scans[1].id,
                      kind="leaf_shrink", dedupe_key=f"leaf_shrink:{leaves[0].id}", status="open",
                      message="L1 shrank by 20%", evidence={"drop": 0.2})  # fmt: skip
        hook = Webhook(farm_id=farm_id, url=f"{hook_url}{tag}", secret=f"whsec-{tag}-{farm_id}")
        s.add_all([alert, hook])
        s.flush()
        delivery = WebhookDelivery(farm_id=farm_id, webhook_id=hook.id, alert_id=alert.id, status="delivered",
                                   attempts=1, last_status_code=200)  # fmt: skip
        manual = ManualMeasurement(farm_id=farm_id, leaf_id=leaves[0].id, measured_at=S2_AT, length_mm=31.0)
        s.add_all([delivery, manual])
        s.flush()
        return Seed(farm=farm_id, plant=plant.id, plant_code=code, scan1=scans[0].id, scan2=scans[1].id,
                    leaf1=leaves[0].id, leaf2=leaves[1].id, leaf3=leaves[2].id, obs=[o.id for o in obs],
                    obs_l2_s1=obs[2].id, alert=alert.id, webhook=hook.id, webhook_secret=hook.secret,
                    delivery=delivery.id, manual=manual.id, storage_keys=keys, hook_url=hook_url)  # fmt: skip


def farm_of(settings: Settings, key: str) -> str:
    from service.db.session import session_scope
    from service.usecases.farms import authenticate

    with session_scope(settings.resolved_database_url) as s:
        row = authenticate(s, key)
        assert row is not None
        return row.farm_id


# --- the route inventory ----------------------------------------------------------------------------


def flat_routes(
    routes: list[Any], prefix: str = "", in_schema: bool = True
) -> list[tuple[str, set[str], bool, Any]]:
    """(path, methods, include_in_schema, route) for every route, descending into included routers
    (FastAPI 0.16x keeps ``_IncludedRouter`` objects in ``app.routes``)."""
    out: list[tuple[str, set[str], bool, Any]] = []
    for r in routes:
        if hasattr(r, "original_router") and hasattr(r, "include_context"):
            ctx = r.include_context
            out += flat_routes(list(r.original_router.routes), prefix + ctx.prefix,
                               in_schema and getattr(ctx, "include_in_schema", True))  # fmt: skip
        else:
            path = prefix + getattr(r, "path", "")
            out.append((path, set(getattr(r, "methods", None) or ()), in_schema and
                        bool(getattr(r, "include_in_schema", True)), r))  # fmt: skip
    return out


def operations(app: Any) -> list[tuple[str, str, dict[str, Any]]]:
    ops = []
    for path, item in app.openapi()["paths"].items():
        for method, op in item.items():
            if method in ("get", "post", "put", "patch", "delete"):
                ops.append((method.upper(), path, op))
    return ops


def test_every_route_is_documented_or_allow_listed(client):
    from starlette.routing import Mount
    from starlette.staticfiles import StaticFiles

    app = client.app
    documented = {(m, p) for m, p, _ in operations(app)}
    assert documented, "the OpenAPI document lists no operations"
    seen = set()
    for path, methods, in_schema, route in flat_routes(list(app.routes)):
        if isinstance(route, Mount):
            assert isinstance(route.app, StaticFiles) or unlisted_ok(path, "GET"), (
                f"mount {path!r} is not static assets and not allow-listed"
            )
            continue
        for m in methods - {"HEAD", "OPTIONS"}:
            if in_schema and (m, path) in documented:
                seen.add((m, path))
            else:
                assert unlisted_ok(path, m), f"{m} {path} is not in the OpenAPI document nor allow-listed"
    assert seen == documented  # the inventory above really found every documented operation


# --- requests -------------------------------------------------------------------------------------


def _bodies(a: Seed) -> dict[tuple[str, str], dict[str, Any]]:
    """A valid JSON body per operation that has one (valid for the owner, so only tenancy can fail)."""
    return {
        ("POST", "/api/v1/plants"): {"code": "NEW-1"},
        ("PUT", "/api/v1/farm/alert-rules"): {"min_drop_fraction": 0.2},
        ("POST", "/api/v1/webhooks"): {"url": f"{a.hook_url}new"},
        ("POST", "/api/v1/leaves/{leaf_id}/merge"): {"into": a.leaf2},
        ("POST", "/api/v1/leaves/{leaf_id}/split"): {"from_captured_at": S2_AT.isoformat()},
        ("POST", "/api/v1/observations/{observation_id}/relink"): {"leaf_id": None},
        ("POST", "/api/v1/leaves/{leaf_id}/manual"): {"length_mm": 42.0},
    }


# Operations with a leaf_id path param that must use a specific leaf so the owner's call is valid.
LEAF_FOR = {"/api/v1/leaves/{leaf_id}/merge": "leaf3"}


def _fill(path: str, a: Seed) -> str:
    out = path
    for name, attr in PATH_PARAMS.items():
        if "{" + name + "}" in out:
            if name == "leaf_id" and path in LEAF_FOR:
                attr = LEAF_FOR[path]
            out = out.replace("{" + name + "}", KIND if attr is None else getattr(a, attr))
    assert "{" not in out, f"{path}: unknown path parameter; add it to PATH_PARAMS in {__file__}"
    return out


def _query(op: dict[str, Any], a: Seed) -> dict[str, str]:
    """Query parameters that name A's resources (plant_id=..., code=...)."""
    q = {}
    for prm in op.get("parameters", []):
        if prm.get("in") != "query":
            continue
        name = prm["name"]
        if name in PATH_PARAMS and PATH_PARAMS[name]:
            q[name] = getattr(a, PATH_PARAMS[name])
        elif name == "code":
            q[name] = a.plant_code
    return q


def _call(client, method: str, path: str, op: dict[str, Any], a: Seed, headers: dict[str, str], tmp: Path,
          tag: str) -> Any:  # fmt: skip
    url = _fill(path, a)
    kwargs: dict[str, Any] = {"headers": headers, "params": _query(op, a)}
    body = op.get("requestBody")
    if body:
        content = body.get("content", {})
        if "multipart/form-data" in content:
            files, data = multipart(write_files(tmp / f"up-{tag}"), captured_at="2026-04-01T08:00:00Z",
                                    plant_code=a.plant_code)  # fmt: skip
            kwargs.update(files=files, data=data)
        else:
            bodies = _bodies(a)
            assert (method, path) in bodies, f"{method} {path}: add a valid body to _bodies() in {__file__}"
            kwargs["json"] = bodies[(method, path)]
    return client.request(method, url, **kwargs)


def _snapshot(settings: Settings, a: Seed) -> dict[str, Any]:
    from service.db.models import Alert, Leaf, LeafObservation, ManualMeasurement, Plant, Scan, Webhook
    from service.db.session import session_scope

    with session_scope(settings.resolved_database_url) as s:
        return {
            "plants": s.scalar(select(func.count()).select_from(Plant).where(Plant.farm_id == a.farm)),
            "scans": sorted(s.execute(select(Scan.id, Scan.status, Scan.plant_id).where(Scan.farm_id == a.farm)).all()),
            "leaves": sorted(s.execute(select(Leaf.id, Leaf.status, Leaf.merged_into_id).where(Leaf.farm_id == a.farm)).all()),
            "obs": sorted(s.execute(select(LeafObservation.id, LeafObservation.leaf_id)
                                    .where(LeafObservation.farm_id == a.farm)).all()),
            "alerts": sorted(s.execute(select(Alert.id, Alert.status).where(Alert.farm_id == a.farm)).all()),
            "webhooks": sorted(s.execute(select(Webhook.id, Webhook.url).where(Webhook.farm_id == a.farm)).all()),
            "manual": s.scalar(select(func.count()).select_from(ManualMeasurement)
                               .where(ManualMeasurement.farm_id == a.farm)),
            "rules": s.scalar(select(__import__("service.db.models", fromlist=["Farm"]).Farm.alert_rules)
                              .where(__import__("service.db.models", fromlist=["Farm"]).Farm.id == a.farm)),
            "files": sorted(k for k in a.storage_keys if (settings.resolved_storage_dir / k).is_file()),
        }  # fmt: skip


@pytest.fixture
def receiver() -> Iterator[str]:
    """A loopback webhook receiver answering 204 (a dead one makes deliveries retry for ~30 s each, and the
    in-process pool would sit in those retries instead of processing scans)."""
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    class Ok(BaseHTTPRequestHandler):
        def do_POST(self) -> None:  # noqa: N802
            self.rfile.read(int(self.headers.get("content-length") or 0))
            self.send_response(204)
            self.end_headers()

        def log_message(self, *args: Any) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Ok)
    t = threading.Thread(target=server.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/"
    server.shutdown()
    server.server_close()


@pytest.fixture
def seeded(client, settings, farm_key, other_farm_key, tmp_path, receiver):
    a = seed_farm(settings, farm_of(settings, farm_key), tmp_path, "A", receiver)
    b = seed_farm(settings, farm_of(settings, other_farm_key), tmp_path, "B", receiver)
    return a, b


def test_no_route_answers_without_a_key(client, seeded, tmp_path):
    a, _ = seeded
    ops = operations(client.app)
    for method, path, op in ops:
        for headers in ({}, auth("lg_not-a-real-key"), {"Authorization": "Basic Zm9vOmJhcg=="}):
            r = _call(client, method, path, op, a, headers, tmp_path, "nokey")
            if path in PUBLIC:
                continue
            assert r.status_code == 401, (
                f"{method} {path} without a valid key: {r.status_code} {r.text[:200]}"
            )
            for secret in a.secrets():
                assert secret not in r.text
    for path in PUBLIC:
        assert client.get(path).status_code in (200, 503), path  # readyz may be 503, never 401


def test_other_farm_cannot_see_or_touch_anything(
    client, settings, seeded, other_farm_key, farm_key, tmp_path
):
    a, b = seeded
    before = _snapshot(settings, a)
    r = client.get("/api/v1/plants", params={"code": a.plant_code}, headers=auth(other_farm_key))
    assert r.status_code == 200 and r.json()["items"] == []
    ops = operations(client.app)
    assert len(ops) >= 20
    checked_404 = 0
    for method, path, op in ops:
        r = _call(client, method, path, op, a, auth(other_farm_key), tmp_path, "b")
        where = f"{method} {path} with farm B's key and farm A's ids"
        assert r.status_code < 500, f"{where}: {r.status_code} {r.text[:300]}"
        if "{" in path:
            assert r.status_code == 404, f"{where}: expected 404, got {r.status_code} {r.text[:300]}"
            checked_404 += 1
        else:
            assert r.status_code not in (401, 403), f"{where}: B's admin key refused: {r.text[:200]}"
        for secret in a.secrets():
            assert secret not in r.text, f"{where}: answer contains farm A's {secret!r}"
    assert checked_404 >= 15

    # B's own resources that point at A's in the body
    r = client.post(f"/api/v1/leaves/{b.leaf3}/merge", json={"into": a.leaf2}, headers=auth(other_farm_key))
    assert r.status_code == 404, r.text
    r = client.post(f"/api/v1/observations/{b.obs_l2_s1}/relink", json={"leaf_id": a.leaf1},
                    headers=auth(other_farm_key))  # fmt: skip
    assert r.status_code == 404, r.text
    # B uploading by A's plant code made a plant of B's own, never a scan of A's plant
    after = _snapshot(settings, a)
    assert after == before, "farm B changed farm A's data"
    from service.db.models import Plant
    from service.db.session import session_scope

    with session_scope(settings.resolved_database_url) as s:
        same_code = s.execute(select(Plant.farm_id).where(Plant.code == a.plant_code)).scalars().all()
    assert sorted(same_code) == sorted([a.farm, b.farm])


def _order(op: tuple[str, str, dict[str, Any]]) -> float:
    """Reads, then corrections, then uploads and reprocess (they start the pipeline), deletes last."""
    method, path, body = op
    rank = {"GET": 0, "PUT": 1, "POST": 2, "DELETE": 3}.get(method, 2)
    if "multipart/form-data" in (body.get("requestBody") or {}).get("content", {}):
        rank += 0.4
    return rank + (0.5 if path.endswith("reprocess") else 0)


def _wait_all_scans(client, key: str) -> None:
    for pl in client.get("/api/v1/plants", headers=auth(key)).json()["items"]:
        for sc in client.get(f"/api/v1/plants/{pl['id']}/scans", headers=auth(key)).json()["items"]:
            wait_for_scan(client, key, sc["id"])


def test_owner_finds_every_resource(client, settings, seeded, farm_key, tmp_path):
    """The control: the same requests with A's key are not 404, so the 404s for B are the tenant check."""
    a, _ = seeded
    waited = False
    for method, path, op in sorted(operations(client.app), key=_order):
        if method == "DELETE" and not waited:  # uploads and reprocess queued jobs: let them finish first
            _wait_all_scans(client, farm_key)
            waited = True
        r = _call(client, method, path, op, a, auth(farm_key), tmp_path, "a")
        assert r.status_code < 500, f"{method} {path}: {r.status_code} {r.text[:300]}"
        if "{" in path:
            assert r.status_code != 404, f"{method} {path} with A's own key: 404 {r.text[:200]}"
        assert r.status_code not in (401, 403), f"{method} {path}: {r.text[:200]}"
