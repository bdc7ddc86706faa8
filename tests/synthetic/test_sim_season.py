"""Season dynamics (growth, events), determinism and the written files."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from service.synthetic import SimConfig, simulate_season, write_scan
from service.synthetic.season import make_plants, write_season

TINY = SimConfig().at_resolution(240, 150)


def _lengths(plant, n_weeks):
    out: dict[str, dict[int, float]] = {}
    for w in range(n_weeks):
        for lf in plant.state(w).leaves:
            out.setdefault(lf.leaf_id, {})[w] = lf.geometry.length_mm
    return out


def test_leaves_grow_except_during_shrink_events():
    plants = make_plants(4, 6, seed=7, config=TINY)
    n_checked = 0
    for p in plants:
        shrink = {ev["leaf_id"]: ev for ev in p.events if ev["type"] == "shrink"}
        for leaf_id, series in _lengths(p, 6).items():
            weeks = sorted(series)
            for w0, w1 in zip(weeks, weeks[1:], strict=False):
                ev = shrink.get(leaf_id)
                in_event = ev is not None and ev["start_week"] <= w1 < ev["start_week"] + ev["duration_weeks"]
                if in_event:
                    assert series[w1] < series[w0]
                else:
                    assert series[w1] >= series[w0] - 1e-9, (leaf_id, w0, w1)
                    n_checked += 1
    assert n_checked > 100
    # sizes as in the paper: leaflets ~20-90 mm long, mature average ~60 x 35 mm
    final = [lf for p in plants for lf in p.state(5).leaves if lf.geometry.length_mm > 0.9 * 20]
    mature = [lf.geometry for lf in final if lf.geometry.length_mm >= 20]
    lengths = np.array([g.length_mm for g in mature])
    widths = np.array([g.width_mm for g in mature])
    assert lengths.max() <= 92 and 45 < np.median(lengths) < 70
    assert 0.5 < np.median(widths / lengths) < 0.66


def test_plant_height_increases_and_leaves_appear():
    p = make_plants(1, 6, seed=7, config=TINY)[0]
    states = [p.state(w) for w in range(6)]
    heights = [s.height_mm() for s in states]
    assert all(b > a for a, b in zip(heights, heights[1:], strict=False))
    assert 100 < heights[0] < 250 and heights[-1] > heights[0] + 80
    ids0 = {lf.leaf_id for lf in states[0].leaves}
    ids5 = {lf.leaf_id for lf in states[5].leaves}
    assert len(ids5 - ids0) >= 8  # new leaves appeared


@pytest.mark.parametrize("seed", [7, 2])
def test_guaranteed_shrink_event_in_truth(seed):
    scans = list(simulate_season(2, 3, seed=seed, config=TINY))
    p1 = {s.week: s for s in scans if s.plant_id == "P01"}
    forced = [
        (d, e)
        for d in p1[2].truth["leaves"]
        for e in d["events"]
        if e["type"] == "shrink" and e.get("forced")
    ]
    assert len(forced) == 1
    d, ev = forced[0]
    assert ev["start_week"] == 2 and ev["active"]
    before = next(x for x in p1[1].truth["leaves"] if x["leaf_id"] == d["leaf_id"])
    drop = 1 - d["length_mm"] / before["length_mm"]
    assert 0.1 <= drop <= 0.4
    assert d["visible_fraction"] > 0.5 and before["visible_fraction"] > 0.5
    assert not d["truncated"] and not before["truncated"]
    # no events at all when switched off
    quiet = make_plants(3, 6, seed=7, config=TINY.replace(event_rate=0.0, guarantee_shrink=False))
    assert all(p.events == [] for p in quiet)


def test_labels_are_shuffled_per_scan():
    scans = [s for s in simulate_season(1, 3, seed=4, config=TINY)]
    maps = [s.truth["label_to_leaf_id"] for s in scans]
    common = set(maps[1].values()) & set(maps[2].values())
    inv1 = {v: k for k, v in maps[1].items()}
    inv2 = {v: k for k, v in maps[2].items()}
    assert len(common) >= 5
    assert any(inv1[i] != inv2[i] for i in common)
    for s in scans:  # label values are 1..K
        labels = sorted(int(k) for k in s.truth["label_to_leaf_id"])
        assert labels == list(range(1, len(labels) + 1))


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_same_seed_same_bytes_different_seed_different(tmp_path):
    a = write_season(tmp_path / "a", 1, 2, seed=9, config=TINY, progress=False)
    b = write_season(tmp_path / "b", 1, 2, seed=9, config=TINY, progress=False)
    c = write_season(tmp_path / "c", 1, 2, seed=10, config=TINY, progress=False)
    da, db, dc = _digest(a.parent), _digest(b.parent), _digest(c.parent)
    assert da == db
    assert set(da) == set(dc)
    assert da["P01/week_01/cloud.ply"] != dc["P01/week_01/cloud.ply"]
    assert da["P01/week_01/truth.json"] != dc["P01/week_01/truth.json"]


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    scan = next(iter(simulate_season(1, 1, seed=3, config=TINY)))
    files = write_scan(scan, out)
    return scan, out, files


def test_files_and_manifest_layout(tmp_path):
    path = write_season(tmp_path, 2, 2, seed=1, config=TINY, progress=False)
    m = json.loads(path.read_text())
    assert m["seed"] == 1 and m["config"]["width"] == 240
    assert [p["plant_id"] for p in m["plants"]] == ["P01", "P02"] and all(p["code"] for p in m["plants"])
    assert len(m["scans"]) == 4
    kinds = {"cloud", "image", "masks", "coco", "truth", "depth", "camera", "cloud_unorganized"}
    for s in m["scans"]:
        assert set(s["files"]) == kinds
        assert s["captured_at"].endswith("Z")
        assert all((tmp_path / f).is_file() for f in s["files"].values())
    w0 = [s for s in m["scans"] if s["plant_id"] == "P01"]
    assert w0[0]["captured_at"] == "2026-03-02T08:00:00Z" and w0[1]["captured_at"] == "2026-03-09T08:00:00Z"


def test_ply_readable_by_plyfile(written):
    from plyfile import PlyData

    scan, out, files = written
    ply = PlyData.read(str(out / files["cloud"]))
    assert "width 240" in ply.comments and "height 150" in ply.comments
    v = ply["vertex"]
    assert v.count == 240 * 150
    xyz = np.stack([v["x"], v["y"], v["z"]], 1).reshape(150, 240, 3)
    np.testing.assert_array_equal(xyz, scan.cloud.xyz)  # NaN positions included
    rgb = np.stack([v["red"], v["green"], v["blue"]], 1).reshape(150, 240, 3)
    np.testing.assert_array_equal(rgb, scan.image)
    un = PlyData.read(str(out / files["cloud_unorganized"]))["vertex"]
    assert un.count == int(scan.cloud.valid.sum())
    assert np.isfinite(un["x"]).all()


def test_ply_readable_by_open3d(written):
    o3d = pytest.importorskip("open3d")
    scan, out, files = written
    pc = o3d.io.read_point_cloud(str(out / files["cloud_unorganized"]))
    pts = np.asarray(pc.points)
    assert len(pts) == int(scan.cloud.valid.sum())
    np.testing.assert_allclose(pts, scan.cloud.xyz[scan.cloud.valid], atol=1e-4)
    assert pc.has_colors()
    org = o3d.io.read_point_cloud(str(out / files["cloud"]), remove_nan_points=True)
    assert len(org.points) == int(scan.cloud.valid.sum())


def test_masks_coco_depth_camera(written):
    from pycocotools import mask as mask_utils

    from service.core.types import CameraModel

    scan, out, files = written
    masks = np.array(Image.open(out / files["masks"]))
    assert masks.dtype == np.uint16
    np.testing.assert_array_equal(masks, scan.labels)
    coco = json.loads((out / files["coco"]).read_text())
    assert coco["categories"] == [{"id": 1, "name": "leaf", "supercategory": "plant"}]
    assert len(coco["annotations"]) == len(scan.truth["leaves"])
    for ann in coco["annotations"]:
        m = mask_utils.decode(ann["segmentation"]).astype(bool)
        np.testing.assert_array_equal(m, scan.labels == ann["label"])
    truth = json.loads((out / files["truth"]).read_text())
    assert {d["label"] for d in truth["leaves"]} == {a["label"] for a in coco["annotations"]}
    depth = np.array(Image.open(out / files["depth"])).astype(float)
    ok = scan.cloud.valid
    assert (depth[~ok] == 0).all()
    np.testing.assert_allclose(depth[ok], scan.depth_mm[ok], atol=0.5001)
    cam = CameraModel.from_dict(json.loads((out / files["camera"]).read_text()))
    np.testing.assert_allclose(cam.pose, scan.camera.pose)
    # depth + intrinsics + pose reproduce the world cloud (to the mm rounding of the PNG)
    jj, ii = np.meshgrid(np.arange(240), np.arange(150))
    pc = np.stack([(jj - cam.cx) / cam.fx * depth, (ii - cam.cy) / cam.fy * depth, depth], -1)
    pw = pc @ cam.pose[:3, :3].T + cam.pose[:3, 3]
    assert np.abs(pw[ok] - scan.cloud.xyz[ok]).max() < 1.0


def test_cli_simulate(tmp_path):
    from service.cli import main

    rc = main(
        [
            "simulate",
            "--plants",
            "1",
            "--weeks",
            "2",
            "--seed",
            "5",
            "--out",
            str(tmp_path),
            "--width",
            "160",
            "--height",
            "100",
            "--view",
            "top",
            "--quiet",
        ]
    )
    assert rc == 0
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["config"]["view"] == "top" and m["config"]["width"] == 160 and len(m["scans"]) == 2


def test_wilting_droops_without_changing_true_length():
    from service.synthetic.truth import leaf_truth

    n_events = 0
    for seed in (7, 1):
        for p in make_plants(4, 6, seed=seed, config=TINY):
            for ev in (e for e in p.events if e["type"] == "wilt"):
                w = ev["start_week"]
                before = {lf.leaf_id: leaf_truth(lf) for lf in p.state(w - 1).leaves}
                during = {lf.leaf_id: leaf_truth(lf) for lf in p.state(w).leaves}
                ratios = []
                for lid in ev["leaf_ids"]:
                    if lid in before and lid in during:
                        b, d = before[lid], during[lid]
                        assert d["length_mm"] >= b["length_mm"] - 1e-9  # flattened size unchanged (or grows)
                        assert any(e["type"] == "wilt" and e["active"] for e in d["events"])
                        ratios.append(
                            (
                                b["projected_length_mm"] / b["length_mm"],
                                d["projected_length_mm"] / d["length_mm"],
                            )
                        )
                r = np.array(ratios)
                assert r[:, 1].mean() < r[:, 0].mean() - 0.03  # the standing leaf looks shorter
                n_events += 1
    assert n_events >= 2


def test_guaranteed_shrink_on_a_leaflet_nothing_hides_when_asked():
    # the demo's setting (0.99): at the default (0.8) the demo's leaflet P01-L005 has a stem in front
    # of its base (97.8 % visible); with 0.99 its sibling L006, which nothing hides, shrinks instead
    seen = SimConfig().at_resolution(960, 600)
    picks = {}
    for v in (0.8, 0.99):
        plant = make_plants(1, 5, seed=7, config=seen.replace(guarantee_shrink_min_visible=v))[0]
        picks[v] = next(e["leaf_id"] for e in plant.events if e.get("forced"))
    assert picks == {0.8: "P01-L005", 0.99: "P01-L006"}
    scans = list(simulate_season(1, 5, seed=7, config=seen.replace(guarantee_shrink_min_visible=0.99)))
    for week in (1, 2):
        leaf = next(x for x in scans[week].truth["leaves"] if x["leaf_id"] == "P01-L006")
        assert leaf["visible_fraction"] >= 0.99 and not leaf["truncated"]
