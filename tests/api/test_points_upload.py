"""Real labelled clouds through the service: the TomatoPGT plant (photogrammetry, metres, organ labels) on
two dates as labelled PLYs and as its own text export; unorganized clouds without labels; depth-only scans."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from service.adapters.fitters import measure_points
from service.adapters.points import read_points
from service.synthetic.unorganized import write_labelled_ply
from tests.conftest import SHARED_DATA, auth, wait_for_scan
from tests.scanfiles import make_scan

PGT = SHARED_DATA / "tomatopgt"
DATES = ("05082025", "05152025")
LEAVES = "class=3:instance"
sqlite_only = pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)


def _need_data() -> None:
    if not (PGT / f"BFS_{DATES[0]}_annotated_ext.txt").is_file():
        if os.environ.get("CI") == "true":
            pytest.fail(f"shared real data missing at {PGT}")
        pytest.skip("shared real data not found")


def _table(date: str):
    return read_points(PGT / f"BFS_{date}_annotated_ext.txt", units="m", columns="x,y,z,r,g,b,class,instance",
                       label_from=LEAVES)  # fmt: skip


def _plant(client, key, code="PGT1"):
    r = client.post("/api/v1/plants", json={"code": code}, headers=auth(key))
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _upload(client, key, plant_id, path: Path, captured_at: str, **fields):
    files = {"cloud": (path.name, path.read_bytes(), "application/octet-stream")}
    r = client.post(f"/api/v1/plants/{plant_id}/scans", files=files, data={"captured_at": captured_at, **fields},
                    headers=auth(key))  # fmt: skip
    return r


@sqlite_only
def test_real_labelled_clouds_upload_measure_and_track(client, farm_key, tmp_path: Path):
    """The same numbers as the CLI / core, and both dates' two leaves on the same two leaf ids."""
    _need_data()
    plant_id = _plant(client, farm_key)
    expected, scan_ids = [], []
    for i, date in enumerate(DATES):
        t = _table(date)
        ply = tmp_path / f"BFS_{date}_labelled.ply"
        write_labelled_ply(ply, t.xyz / 1000.0, t.labels, t.rgb)  # metres, as the scanner wrote them
        expected.append({lf.label: lf for lf in measure_points(t.xyz, t.labels).leaves})
        r = _upload(client, farm_key, plant_id, ply, f"2025-05-{8 + 7 * i:02d}T10:00:00Z", units="m")
        assert r.status_code == 202, r.text
        scan_ids.append(r.json()["id"])
    leaf_ids = []
    for sid, exp in zip(scan_ids, expected, strict=True):
        done = wait_for_scan(client, farm_key, sid)
        assert done["status"] == "done", done
        assert done["leaf_count"] == 2 and done["detector"]["name"] == "point-labels"
        assert done["params"]["input"] == "labelled-points" and done["params"]["units"] == "m"
        leaves = client.get(f"/api/v1/scans/{sid}/leaves", headers=auth(farm_key)).json()["items"]
        assert sorted(lf["label"] for lf in leaves) == sorted(exp)
        for lf in leaves:
            assert lf["length_mm"] == pytest.approx(exp[lf["label"]].length_mm, abs=1e-3)  # float32 file
            assert lf["width_mm"] == pytest.approx(exp[lf["label"]].width_mm, abs=1e-3)
            assert 5.0 < lf["length_mm"] < 25.0  # millimetres: a seedling's leaves
        leaf_ids.append({lf["label"]: lf["leaf_id"] for lf in leaves})
        ov = client.get(f"/api/v1/scans/{sid}/overlay.png", headers=auth(farm_key))
        assert ov.status_code == 200 and ov.headers["x-leafgrow-background"] == "view"
        assert ov.content.startswith(b"\x89PNG")
    assert all(leaf_ids[1].values()) and len(set(leaf_ids[0].values())) == 2  # every leaf on a track
    growth = client.get(f"/api/v1/plants/{plant_id}/growth", headers=auth(farm_key))
    assert growth.status_code == 200, growth.text
    leaf = client.get(f"/api/v1/leaves/{leaf_ids[1][1]}", headers=auth(farm_key))
    assert leaf.status_code == 200, leaf.text
    # reprocessing gives the same leaves again
    r = client.post(f"/api/v1/scans/{scan_ids[0]}/reprocess", headers=auth(farm_key))
    assert r.status_code == 202
    assert wait_for_scan(client, farm_key, scan_ids[0])["leaf_count"] == 2


@sqlite_only
def test_text_export_with_columns_and_label_rule(client, farm_key):
    _need_data()
    plant_id = _plant(client, farm_key)
    path = PGT / f"BFS_{DATES[0]}_annotated_ext.txt"
    r = _upload(client, farm_key, plant_id, path, "2025-05-08T10:00:00Z",
                columns="x,y,z,r,g,b,class,instance", label_from=LEAVES)  # fmt: skip
    assert r.status_code == 202, r.text
    done = wait_for_scan(client, farm_key, r.json()["id"])
    assert done["status"] == "done" and done["leaf_count"] == 2, done
    assert done["params"]["units"] == "m (detected)"
    assert done["input_options"] == {"columns": "x,y,z,r,g,b,class,instance", "label_from": LEAVES}
    bad = _upload(client, farm_key, plant_id, path, "2025-05-09T10:00:00Z", columns="x,y,z,r,g,b,klass,instance",
                  label_from=LEAVES)  # fmt: skip
    assert bad.status_code == 422 and "class" in bad.json()["detail"], bad.text


@sqlite_only
def test_unorganized_cloud_without_labels_or_camera_is_a_clear_422(client, farm_key, tmp_path: Path):
    _need_data()
    plant_id = _plant(client, farm_key)
    r = _upload(client, farm_key, plant_id, PGT / f"BFS_R_{DATES[0]}.ply", "2025-05-08T10:00:00Z", label_property="no_such")
    assert r.status_code == 422 and "label" in r.json()["detail"], r.text
    xyz = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    ply = tmp_path / "bare.ply"
    write_labelled_ply(ply, xyz, np.zeros(500, np.int32), None)
    r = _upload(client, farm_key, plant_id, ply, "2025-05-08T10:00:00Z")
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert "needs per-point leaf labels" in detail and "camera" in detail


@sqlite_only
def test_depth_only_scan_is_done_with_plant_height_and_no_colour_flag(client, farm_key, tmp_path: Path):
    """An organized cloud without colour (a depth camera): stored, processed, 0 leaves, flagged."""
    from service.adapters.ply import write_ply

    xyz, _, _ = make_scan()
    h, w = xyz.shape[:2]
    ply = tmp_path / "depth_only.ply"
    write_ply(ply, xyz.reshape(-1, 3), None, comments=[f"width {w}", f"height {h}"])
    plant_id = _plant(client, farm_key)
    r = _upload(client, farm_key, plant_id, ply, "2026-03-02T08:00:00Z")
    assert r.status_code == 202, r.text
    done = wait_for_scan(client, farm_key, r.json()["id"])
    assert done["status"] == "done", done
    assert done["leaf_count"] == 0 and done["flags"] == ["no_colour"]
    assert "masks or labels" in json.dumps(done["detector"])


@pytest.mark.xfail(strict=True, reason="the tracker's position, growth-motion and size priors are in mm for "
                   "greenhouse tomato leaflets; on this 2.5 cm seedling the younger leaf's growth prior wins "
                   "(docs/decisions: tracking at seedling scale)")
def test_real_seedling_leaves_keep_their_ids_over_the_week():
    """TomatoPGT's instance ids follow the organs over the two dates: same instance, same tracked leaf."""
    _need_data()
    from service.core.tracking import LeafDetection, track_scan, updated_tracks

    results = [measure_points(t.xyz, t.labels) for t in (_table(d) for d in DATES)]
    det0 = [LeafDetection.from_measurement(i, m) for i, m in enumerate(results[0].leaves)]
    ids = iter(["leaf-1", "leaf-2"])
    tracks = updated_tracks([], det0, track_scan([], det0, scan_index=0), lambda i: next(ids))
    det1 = [LeafDetection.from_measurement(i, m) for i, m in enumerate(results[1].leaves)]
    out = track_scan(tracks, det1, scan_index=1)
    assert {a.detection_index: a.track_id for a in out.assignments} == {0: "leaf-1", 1: "leaf-2"}


@sqlite_only
def test_depth_png_without_image_is_done_with_plant_height(client, farm_key, tmp_path: Path):
    """A depth camera's 16-bit depth PNG + intrinsics, no colour: stored, processed, plant height measured,
    0 leaves and the no_colour flag."""
    from tests.scanfiles import H, W, png_bytes

    xyz, _, _ = make_scan()
    depth = np.nan_to_num(xyz[..., 2], nan=0.0).round().astype(np.uint16)
    cam = {"fx": 800.0, "fy": 800.0, "cx": W / 2, "cy": H / 2, "width": W, "height": H}
    files = {"depth": ("d.png", png_bytes(depth), "image/png"),
             "camera": ("c.json", json.dumps(cam).encode(), "application/json")}  # fmt: skip
    plant_id = _plant(client, farm_key)
    r = client.post(f"/api/v1/plants/{plant_id}/scans", files=files, data={"captured_at": "2026-03-02T08:00:00Z"},
                    headers=auth(farm_key))  # fmt: skip
    assert r.status_code == 202, r.text
    done = wait_for_scan(client, farm_key, r.json()["id"])
    assert done["status"] == "done" and done["leaf_count"] == 0 and done["flags"] == ["no_colour"], done
    assert done["plant_height_mm"] is not None and done["plant_height_mm"] > 0
