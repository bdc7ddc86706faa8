"""Sizes a worker would have to hold in memory are refused at upload, before anything is stored or queued:
the 258 KB image bomb (a 9000 x 9000 solid PNG + camera with a 1000-point cloud), too many points, too
many leaf labels."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from service.synthetic.unorganized import write_labelled_ply
from tests.conftest import auth

sqlite_only = pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)


def _plant(client, key):
    r = client.post("/api/v1/plants", json={"code": "B1"}, headers=auth(key))
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _ply(tmp_path: Path, n: int, labels: np.ndarray | None = None) -> bytes:
    xyz = np.random.default_rng(0).normal(0, 50, (n, 3)).astype(np.float32) + np.float32([0, 0, 400])
    p = tmp_path / f"c{n}.ply"
    write_labelled_ply(p, xyz, np.ones(n, np.int32) if labels is None else labels, None)
    return p.read_bytes()


def _scans_and_files(settings) -> tuple[int, list[str]]:
    from sqlalchemy import create_engine, text

    eng = create_engine(settings.resolved_database_url)
    with eng.connect() as c:
        n = int(c.execute(text("select count(*) from scans")).scalar_one())
    eng.dispose()
    root = Path(settings.resolved_storage_dir)
    files = [str(p) for p in root.rglob("*") if p.is_file() and ".incoming" not in p.parts] if root.exists() else []
    return n, files


@sqlite_only
def test_image_bomb_is_refused_at_upload(client, farm_key, settings, tmp_path):
    buf = io.BytesIO()
    Image.new("RGB", (9000, 9000), (40, 120, 40)).save(buf, format="PNG", optimize=True)
    assert len(buf.getvalue()) < 400_000  # a few hundred KB on the wire
    cam = {"fx": 9000.0, "fy": 9000.0, "cx": 4500.0, "cy": 4500.0, "width": 9000, "height": 9000}
    files = {"cloud": ("c.ply", _ply(tmp_path, 1000), "application/octet-stream"),
             "image": ("i.png", buf.getvalue(), "image/png"),
             "camera": ("cam.json", json.dumps(cam).encode(), "application/json")}  # fmt: skip
    r = client.post(f"/api/v1/plants/{_plant(client, farm_key)}/scans", files=files,
                    data={"captured_at": "2026-03-02T08:00:00Z"}, headers=auth(farm_key))  # fmt: skip
    assert r.status_code == 422, r.text
    assert r.json()["field"] == "camera" and "81,000,000 pixels" in r.json()["detail"]
    assert _scans_and_files(settings) == (0, [])


@sqlite_only
@pytest.mark.parametrize(
    ("limit", "labels", "words"),
    [({"max_cloud_points": 500}, None, "1,000 points is more"),
     ({"max_leaf_labels": 10}, np.arange(1, 1001, dtype=np.int32), "1,000 distinct leaf labels")],
)  # fmt: skip
def test_too_many_points_or_labels_are_refused(settings, tmp_path, limit, labels, words):
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from tests.conftest import new_farm_key

    s = settings.model_copy(update=limit)
    key = new_farm_key(s.resolved_database_url, "Bounds")
    with TestClient(create_app(s)) as c:
        files = {"cloud": ("c.ply", _ply(tmp_path, 1000, labels), "application/octet-stream")}
        r = c.post(f"/api/v1/plants/{_plant(c, key)}/scans", files=files,
                   data={"captured_at": "2026-03-02T08:00:00Z"}, headers=auth(key))  # fmt: skip
    assert r.status_code == 422 and words in r.json()["detail"], r.text
    assert _scans_and_files(s) == (0, [])
