from __future__ import annotations

from pathlib import Path

import pytest

from service.core.tracking import TRACKER_VERSION
from tests.conftest import auth, wait_for_scan
from tests.scanfiles import LEAVES, multipart, write_files


def _plant(client, key, code="P1"):
    r = client.post("/api/v1/plants", json={"code": code, "cultivar": "Moneymaker"}, headers=auth(key))
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_upload_with_masks_measures_known_leaves(client, farm_key, tmp_path: Path):
    plant_id = _plant(client, farm_key)
    files, data = multipart(write_files(tmp_path / "s1"), captured_at="2026-03-02T08:00:00Z")
    r = client.post(f"/api/v1/plants/{plant_id}/scans", files=files, data=data, headers=auth(farm_key))
    assert r.status_code == 202, r.text
    body = r.json()
    assert body["status"] == "queued" and body["status_url"] == f"/api/v1/scans/{body['id']}"
    done = wait_for_scan(client, farm_key, body["id"])
    assert done["status"] == "done", done
    assert done["progress"] == 100.0 and done["leaf_count"] == 2
    assert done["pipeline_version"] and done["method"] == "leafgrow"
    assert done["detector"]["name"] == "uploaded-masks"
    assert done["params"]["tracker_version"] == TRACKER_VERSION  # versions are data
    leaves = client.get(f"/api/v1/scans/{body['id']}/leaves", headers=auth(farm_key)).json()["items"]
    assert [lf["label"] for lf in leaves] == [1, 2]
    for lf, (_, _, a, b, _, _) in zip(leaves, LEAVES, strict=True):
        assert lf["length_mm"] == pytest.approx(2 * a, abs=1.5)
        assert lf["width_mm"] == pytest.approx(2 * b, abs=1.5)
        assert lf["leaf_id"] is not None and len(lf["centroid_mm"]) == 3


def test_identical_reupload_and_idempotency_key_return_existing(client, farm_key, tmp_path: Path):
    plant_id = _plant(client, farm_key)
    files, data = multipart(write_files(tmp_path / "s1"), captured_at="2026-03-02T08:00:00Z")
    url = f"/api/v1/plants/{plant_id}/scans"
    first = client.post(url, files=files, data=data, headers=auth(farm_key))
    again = client.post(url, files=files, data=data, headers=auth(farm_key))
    assert first.status_code == 202 and again.status_code == 200
    assert again.json()["id"] == first.json()["id"]
    h = dict(auth(farm_key), **{"Idempotency-Key": "robot-7-retry-1"})
    files2, data2 = multipart(write_files(tmp_path / "s2", 1.1), captured_at="2026-03-09T08:00:00Z")
    a = client.post(url, files=files2, data=data2, headers=h)
    b = client.post(url, files=files2, data=data2, headers=h)
    assert a.status_code == 202 and b.status_code == 200 and a.json()["id"] == b.json()["id"]
    scans = client.get(f"/api/v1/plants/{plant_id}/scans", headers=auth(farm_key)).json()["items"]
    assert len(scans) == 2


def test_upload_by_plant_code_creates_plant(client, farm_key, tmp_path: Path):
    files, data = multipart(write_files(tmp_path / "s1"), captured_at="2026-03-02T08:00:00Z", plant_code="ROW3-17")
    r = client.post("/api/v1/scans", files=files, data=data, headers=auth(farm_key))
    assert r.status_code == 202, r.text
    plants = client.get("/api/v1/plants", params={"code": "ROW3-17"}, headers=auth(farm_key)).json()["items"]
    assert len(plants) == 1


def test_auth_required_and_tenant_isolation(client, farm_key, other_farm_key, tmp_path: Path):
    plant_id = _plant(client, farm_key)
    assert client.get("/api/v1/plants").status_code == 401
    assert client.get("/api/v1/plants", headers=auth("lg_wrong")).status_code == 401
    assert client.get(f"/api/v1/plants/{plant_id}", headers=auth(other_farm_key)).status_code == 404
    assert client.get("/api/v1/plants", headers=auth(other_farm_key)).json()["items"] == []


def test_delete_scan_removes_rows_and_files(client, farm_key, settings, tmp_path: Path):
    plant_id = _plant(client, farm_key)
    files, data = multipart(write_files(tmp_path / "s1"), captured_at="2026-03-02T08:00:00Z")
    sid = client.post(f"/api/v1/plants/{plant_id}/scans", files=files, data=data, headers=auth(farm_key)).json()["id"]
    wait_for_scan(client, farm_key, sid)
    assert client.delete(f"/api/v1/scans/{sid}", headers=auth(farm_key)).status_code == 204
    assert client.get(f"/api/v1/scans/{sid}", headers=auth(farm_key)).status_code == 404
    stored = [p for p in Path(settings.resolved_storage_dir).rglob("*") if p.is_file() and ".incoming" not in p.parts]
    assert stored == []


def test_reprocess_replaces_results_without_duplicates(client, farm_key, tmp_path: Path):
    plant_id = _plant(client, farm_key)
    files, data = multipart(write_files(tmp_path / "s1"), captured_at="2026-03-02T08:00:00Z")
    sid = client.post(f"/api/v1/plants/{plant_id}/scans", files=files, data=data, headers=auth(farm_key)).json()["id"]
    wait_for_scan(client, farm_key, sid)
    before = client.get(f"/api/v1/scans/{sid}/leaves", headers=auth(farm_key)).json()["items"]
    r = client.post(f"/api/v1/scans/{sid}/reprocess", headers=auth(farm_key))
    assert r.status_code == 202
    done = wait_for_scan(client, farm_key, sid)
    assert done["attempts"] == 1  # reprocessing starts a fresh run
    after = client.get(f"/api/v1/scans/{sid}/leaves", headers=auth(farm_key)).json()["items"]
    assert len(after) == len(before) == 2
    assert {a["leaf_id"] for a in after} == {b["leaf_id"] for b in before}


def test_detector_params_setting_is_used_and_recorded(db_url, tmp_path: Path):
    # LEAFGROW_DETECTOR_PARAMS: the classical detector runs with the overrides, and the scan records
    # the parameters it ran with
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.config import Settings
    from tests.conftest import new_farm_key

    params = {"free_tips": False, "stub_cut": False}
    settings = Settings(data_dir=tmp_path / "data", database_url=db_url, storage_dir=tmp_path / "scans",
                        upload_rate_per_minute=1000, detector_params=params)
    with TestClient(create_app(settings)) as client:
        key = new_farm_key(settings.resolved_database_url, "Params farm")
        plant_id = _plant(client, key)
        paths = write_files(tmp_path / "s1")
        del paths["masks"]  # no masks: the detector finds the leaves
        files, data = multipart(paths, captured_at="2026-03-02T08:00:00Z")
        r = client.post(f"/api/v1/plants/{plant_id}/scans", files=files, data=data, headers=auth(key))
        assert r.status_code == 202, r.text
        done = wait_for_scan(client, key, r.json()["id"])
    assert done["status"] == "done", done
    assert done["leaf_count"] == 2
    assert done["detector"]["name"] == "classical"
    recorded = done["detector"]["params"]
    assert recorded["tips"]["free_tips"] is False and recorded["tips"]["stub_cut"] is False
    assert recorded["boundaries"]["normal_jump_deg"] > 0  # the rest at their defaults, recorded too
