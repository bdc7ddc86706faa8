"""Simulated unorganized labelled clouds (camera points, voxel grids, stitched views) and maize-like leaves."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from service.synthetic import SimConfig, render_scan
from service.synthetic.maize import MaizeLeaf, maize_leaf, maize_plant
from service.synthetic.season import make_plants
from service.synthetic.unorganized import (
    label_truth,
    labelled_points,
    multiview_points,
    render_views,
    voxel_grid,
    write_labelled_ply,
)

SMALL = SimConfig().at_resolution(480, 300)


@pytest.fixture(scope="module")
def state():
    return make_plants(1, 4, seed=3, config=SMALL)[0].state(3)


@pytest.fixture(scope="module")
def scan(state):
    return render_scan(state, SMALL, seed=11)


@pytest.fixture(scope="module")
def views(state):
    return render_views(state, SMALL, [(-90.0, 50.0), (30.0, 50.0), (150.0, 50.0)], seed=5)


# ----------------------------------------------------------------------------------------------
# one view
# ----------------------------------------------------------------------------------------------


def test_labelled_points_are_the_valid_pixels_with_their_true_labels(scan):
    xyz, labels = labelled_points(scan)
    valid = scan.cloud.valid
    assert xyz.dtype == np.float32 and labels.dtype == np.int32
    assert len(xyz) == len(labels) == int(valid.sum())
    np.testing.assert_array_equal(xyz, scan.cloud.xyz[valid])  # noise included: the very points
    np.testing.assert_array_equal(labels, scan.labels[valid])
    # per leaf: the points of a label are exactly its mask's valid pixels (truth's n_valid_points)
    for d in scan.truth["leaves"]:
        assert int((labels == d["label"]).sum()) == d["n_valid_points"]
    assert (labels == 0).sum() > 0.3 * len(labels)  # soil, pot, bench, wall, stem are label 0


def test_label_truth_is_the_scan_truth(scan, state):
    t = label_truth(scan, state)
    assert set(t) == {int(k) for k in scan.truth["label_to_leaf_id"]}
    for d in scan.truth["leaves"]:
        x = t[d["label"]]
        assert x["leaf_id"] == d["leaf_id"]
        for k in ("length_mm", "width_mm", "surface_length_mm", "area_mm2", "visible_fraction"):
            assert x[k] == d[k]
        assert x["border"] is bool(d["truncated"])
        # the surface as it stands is a little larger than the flattened leaf (puckering), never smaller
        assert d["area_mm2"] * 0.999 < x["surface_area_mm2"] < d["area_mm2"] * 1.03
    assert any(x["border"] for x in t.values()) or all(not d["truncated"] for d in scan.truth["leaves"])


def test_voxel_grid_centres_majority_and_ties():
    v = 4.0
    xyz = np.array(
        [
            [0.5, 0.5, 0.5],  # voxel (0,0,0): labels 2, 2, 1 -> 2
            [1.0, 3.9, 2.0],
            [3.9, 0.1, 3.9],
            [-0.1, 0.5, 0.5],  # voxel (-1,0,0): labels 3, 1 tie -> 1
            [-3.9, 3.0, 0.0],
            [8.0, 8.0, 8.0],  # voxel (2,2,2): one point, label 0
            [np.nan, 0, 0],  # ignored
        ]
    )
    labels = np.array([2, 2, 1, 3, 1, 0, 5])
    rgb = np.array([[10, 0, 0], [20, 0, 0], [31, 0, 0], [0, 5, 0], [0, 6, 0], [1, 1, 1], [9, 9, 9]], np.uint8)
    c, lab, col = voxel_grid(xyz, labels, voxel_mm=v, rgb=rgb)
    np.testing.assert_allclose(c, [[-2.0, 2.0, 2.0], [2.0, 2.0, 2.0], [10.0, 10.0, 10.0]])
    np.testing.assert_array_equal(lab, [1, 2, 0])
    np.testing.assert_array_equal(col, [[0, 6, 0], [20, 0, 0], [1, 1, 1]])  # rounded means (5.5 -> 6)


def test_voxel_grid_of_a_scan(scan):
    xyz, labels = labelled_points(scan)
    v = 4.0
    c, lab, _ = voxel_grid(xyz, labels, voxel_mm=v)
    q = c / v - 0.5
    assert np.abs(q - np.round(q)).max() < 1e-9  # centres of the regular grid
    assert len(np.unique(np.round(q).astype(np.int64), axis=0)) == len(c)  # one point per voxel
    # every point lies in an occupied voxel, every occupied voxel holds points
    d, _ = cKDTree(c).query(xyz.astype(float), p=np.inf)
    assert d.max() <= v / 2 + 1e-3
    assert 0.02 * len(xyz) < len(c) < len(xyz)
    # the voxel's label is the majority of its points' labels (brute force on a few hundred voxels)
    key = np.floor(xyz.astype(float) / v).astype(np.int64)
    vox_of = {tuple(k): i for i, k in enumerate(np.round(q).astype(np.int64))}
    ids = np.array([vox_of[tuple(k)] for k in key])
    rng = np.random.default_rng(0)
    for i in rng.choice(len(c), 300, replace=False):
        vals, cnt = np.unique(labels[ids == i], return_counts=True)
        assert lab[i] == vals[np.argmax(cnt)]  # argmax: the first (lowest) label of the largest count
    # each visible leaf with enough points keeps voxels of its own label
    t = label_truth(scan)
    big = [k for k, x in t.items() if x["n_valid_points"] > 200]
    assert big and all((lab == k).sum() > 5 for k in big)


# ----------------------------------------------------------------------------------------------
# several views
# ----------------------------------------------------------------------------------------------


def test_multiview_has_each_view_and_the_asked_misalignment(views):
    m = multiview_points(views, misalign_mm=3.0, seed=1)
    n = [int(v.cloud.valid.sum()) for v in views]
    assert len(m.xyz) == len(m.labels) == len(m.view) == sum(n)
    assert [int((m.view == i).sum()) for i in range(3)] == n
    np.testing.assert_array_equal(m.transforms[0], np.eye(4))
    for i, s in enumerate(views):
        xyz, lab = labelled_points(s)
        tf = m.transforms[i]
        sel = m.view == i
        np.testing.assert_allclose(m.xyz[sel], xyz @ tf[:3, :3].T + tf[:3, 3], atol=1e-3)
        if i == 0:
            np.testing.assert_array_equal(m.labels[sel], lab)
            continue
        # rotation of misalign / 200 rad, and the leaf centroid moved by exactly misalign
        r = tf[:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))
        assert angle == pytest.approx(3.0 / 200, rel=1e-6)
        c = xyz[lab > 0].astype(float).mean(0)
        assert np.linalg.norm(r @ c + tf[:3, 3] - c) == pytest.approx(3.0, rel=1e-6)
        moved = np.linalg.norm(m.xyz[sel][lab > 0] - xyz[lab > 0], axis=1)
        assert 2.0 < np.median(moved) < 4.5
        # labels follow leaf ids: the same leaf has the same label in every view
        for k, lid in s.truth["label_to_leaf_id"].items():
            new = {m.label_to_leaf_id[x] for x in np.unique(m.labels[sel][lab == int(k)])}
            assert new <= {lid}  # empty: the leaf is in the mask but lost all its points
    # truth: one entry per leaf seen by any view, sizes from the scans' truth
    seen = {lid for s in views for lid in s.truth["label_to_leaf_id"].values()}
    assert {t["leaf_id"] for t in m.truth.values()} == seen
    assert sorted(m.label_to_leaf_id.values()) == sorted(seen)
    for label, t in m.truth.items():
        for i in t["views"]:
            d = next(x for x in views[i].truth["leaves"] if x["leaf_id"] == t["leaf_id"])
            assert d["length_mm"] == t["length_mm"] and d["visible_fraction"] <= t["visible_fraction"]
        assert t["n_points"] == int((m.labels == label).sum())
    assert len(m.truth) > len(views[0].truth["leaves"])  # other views see other leaves (week 3: 1 more)
    later = sorted(k for k, t in m.truth.items() if 0 not in t["views"])
    n0 = len(views[0].truth["leaves"])
    assert later == list(range(n0 + 1, n0 + 1 + len(later)))  # leaves first seen later: the next labels
    # a leaf seen by two views becomes a double surface: the views' points lie farther apart than
    # the same views stitched without misalignment
    aligned = multiview_points(views, misalign_mm=0.0, seed=1)
    np.testing.assert_array_equal(aligned.labels, m.labels)
    gaps = []
    for cloud in (aligned, m):
        g = []
        for k, t in m.truth.items():
            if t["views"][:2] == [0, 1] and t["n_points"] > 1500:
                a, b = (cloud.xyz[(cloud.labels == k) & (cloud.view == i)] for i in (0, 1))
                g.append(np.median(cKDTree(a).query(b)[0]))
        gaps.append(np.median(g))
    assert gaps[1] > gaps[0] + 0.3
    # reproducible
    m2 = multiview_points(views, misalign_mm=3.0, seed=1)
    np.testing.assert_array_equal(m.xyz, m2.xyz)
    assert not np.array_equal(m.xyz, multiview_points(views, misalign_mm=3.0, seed=2).xyz)


# ----------------------------------------------------------------------------------------------
# maize
# ----------------------------------------------------------------------------------------------


def _triangulated_area(leaf: MaizeLeaf, nu: int = 1500, nv: int = 121) -> float:
    s = np.linspace(0, leaf.length_mm, nu)[:, None]
    y = np.linspace(-1, 1, nv)[None, :] * leaf.half_width(s)
    p = leaf.points(np.broadcast_to(s, y.shape), y)
    a, b, c, d = p[:-1, :-1], p[1:, :-1], p[1:, 1:], p[:-1, 1:]
    return 0.5 * float(
        np.linalg.norm(np.cross(b - a, c - a), axis=-1).sum()
        + np.linalg.norm(np.cross(c - a, d - a), axis=-1).sum()
    )


def test_flat_maize_leaf_truth():
    leaf = MaizeLeaf(700.0, 90.0, turn_deg=0.0, start_elevation_deg=0.0, widest_at=0.5, base_fraction=0.6)
    t = leaf.truth
    assert t["surface_length_mm"] == pytest.approx(700.0, abs=1e-6)
    assert t["length_mm"] == 700.0 and t["width_mm"] == pytest.approx(90.0, abs=1e-6)
    assert t["area_mm2"] == pytest.approx(t["flat_area_mm2"], rel=1e-9)
    # flat: the leaf lies in the plane z = 0, the tip at (700, 0, 0), the widest point at half length
    s = np.linspace(0, 700, 2001)
    p = leaf.points(s[:, None], np.array([[-1.0, 1.0]]) * leaf.half_width(s)[:, None])
    assert np.abs(p[..., 2]).max() < 1e-9
    np.testing.assert_allclose(t["tip_mm"], [700, 0, 0], atol=1e-6)
    widths = np.linalg.norm(p[:, 1] - p[:, 0], axis=1)
    assert s[np.argmax(widths)] == pytest.approx(350, abs=1)
    assert widths[0] == pytest.approx(0.6 * 90) and widths[-1] < 1e-6  # narrower base, pointed tip
    assert t["area_mm2"] == pytest.approx(_triangulated_area(leaf), rel=1e-5)


@pytest.mark.parametrize(
    ("length", "width", "turn", "fold", "twist"),
    [(800, 90, 120, 0, 0), (600, 100, 150, 20, 25), (250, 60, 160, 25, -20), (900, 110, 60, 5, 10)],
)
def test_arched_maize_leaf_truth(length, width, turn, fold, twist):
    leaf = maize_leaf(7, length, width, turn, fold, twist)
    t = leaf.truth
    assert 0.4 <= leaf.widest_at <= 0.6
    # the midrib keeps its length however it arches
    s = np.linspace(0, length, 4001)
    mid = leaf.points(s, np.zeros_like(s))
    assert np.linalg.norm(np.diff(mid, axis=0), axis=1).sum() == pytest.approx(length, rel=1e-6)
    assert t["surface_length_mm"] == pytest.approx(length, rel=1e-6)
    # the tangent turns by turn_deg in total; the curve is planar (the plane of e_out and z)
    tang = np.diff(mid, axis=0)
    a0, a1 = tang[0] / np.linalg.norm(tang[0]), tang[-1] / np.linalg.norm(tang[-1])
    assert np.degrees(np.arccos(a0 @ a1)) == pytest.approx(turn, abs=0.2)
    assert np.abs(mid @ leaf.frame[:, 1]).max() < 1e-9
    # area against a fine triangulation of the surface; width across the surface
    assert t["area_mm2"] == pytest.approx(_triangulated_area(leaf), rel=2e-5)
    across = leaf.points(np.full(401, leaf.widest_at * length), np.linspace(-1, 1, 401) * width / 2)
    arc = np.linalg.norm(np.diff(across, axis=0), axis=1).sum()
    assert t["width_mm"] == pytest.approx(arc, rel=1e-6) and t["width_mm"] == pytest.approx(width, rel=1e-6)
    assert t["chord_width_mm"] == pytest.approx(np.linalg.norm(across[-1] - across[0]), rel=1e-6)
    if fold > 0:
        assert t["area_mm2"] != pytest.approx(t["flat_area_mm2"], rel=1e-4)


def test_maize_sampling_is_uniform_and_noisy_along_the_normal():
    leaf = maize_leaf(3, 500, 80, 120, 15, 20)
    t = leaf.truth
    p0 = leaf.sample(2.0, noise_mm=0.0, seed=4)
    assert len(p0) == pytest.approx(t["area_mm2"] / 4.0, rel=0.03)  # one point per 2 x 2 mm
    # on the surface, and covering it (no holes larger than a few spacings)
    dense = leaf.sample(0.5, seed=5)
    d, _ = cKDTree(dense).query(p0)
    assert d.max() < 1.0
    d2, _ = cKDTree(p0).query(dense)
    assert d2.max() < 4.5
    pn = leaf.sample(2.0, noise_mm=0.5, seed=4)
    assert len(pn) == len(p0)
    off = np.linalg.norm(pn - p0, axis=1)
    assert np.sqrt((off**2).mean()) == pytest.approx(0.5, rel=0.05)
    np.testing.assert_array_equal(pn, leaf.sample(2.0, noise_mm=0.5, seed=4))


def test_maize_plant_leaves_clear_of_each_other():
    xyz, labels, truth = maize_plant(11, 6)
    assert sorted(truth) == [1, 2, 3, 4, 5, 6] and (labels == 0).sum() > 1000
    assert xyz[:, 2].min() >= -2.0
    for k, t in truth.items():
        assert 200 <= t["length_mm"] <= 900 and 40 <= t["width_mm"] <= 110
        assert 60 <= t["turn_deg"] <= 160 and 5 <= t["fold_deg"] <= 25
        assert t["n_points"] == int((labels == k).sum())
        assert t["n_points"] == pytest.approx(t["area_mm2"] / 4.0, rel=0.05)
        assert t["visible_fraction"] == 1.0 and t["border"] is False
    heights = [truth[k]["base_mm"][2] for k in sorted(truth)]
    assert all(b - a >= 120 for a, b in zip(heights, heights[1:], strict=False))
    tree = cKDTree(xyz[labels > 0])
    own = labels[labels > 0]
    for k in truth:
        sel = labels == k
        d, j = tree.query(xyz[sel], k=40, distance_upper_bound=5.0)
        hit = np.isfinite(d)
        assert (own[j[hit]] == k).all()  # no other leaf within 5 mm of any point
    a, b, c = maize_plant(11, 6)
    np.testing.assert_array_equal(a, xyz)


# ----------------------------------------------------------------------------------------------
# files
# ----------------------------------------------------------------------------------------------


def test_labelled_ply_readable(tmp_path, scan):
    from plyfile import PlyData

    from service.adapters.ply import read_vertices

    xyz, labels = labelled_points(scan)
    rgb = scan.image[scan.cloud.valid]
    path = tmp_path / "c.ply"
    write_labelled_ply(path, xyz, labels, rgb)
    head = path.read_bytes()[:400].split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in head and "property int label" in head
    assert "width" not in head and "height" not in head
    v = PlyData.read(str(path))["vertex"]
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1), xyz)
    np.testing.assert_array_equal(v["label"], labels)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), rgb)
    pv = read_vertices(path)
    np.testing.assert_array_equal(np.asarray(pv.props["label"]), labels)


def test_write_ply_without_extra_keeps_its_bytes(tmp_path):
    from service.synthetic.export import write_ply

    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.integers(0, 255, (50, 3)).astype(np.uint8)
    write_ply(tmp_path / "a.ply", xyz, rgb, organized=False, comments=("x",))
    body = tmp_path.joinpath("a.ply").read_bytes()
    head = b"ply\nformat binary_little_endian 1.0\ncomment x\nelement vertex 50\n"
    head += b"".join(f"property {t} {n}\n".encode() for t, n in [("float", c) for c in "xyz"])
    head += b"property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    rec = np.empty(50, [("p", "<f4", 3), ("c", "u1", 3)])
    rec["p"], rec["c"] = xyz, rgb
    assert body == head + rec.tobytes()


def _digest(root):
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_cli_simulate_unorganized_and_maize(tmp_path):
    from plyfile import PlyData

    from service.cli import main

    def run(out):
        args = ["simulate", "--plants", "1", "--weeks", "1", "--seed", "4", "--out", str(out)]
        args += ["--width", "240", "--height", "150", "--unorganized", "--maize", "1", "--maize-leaves", "4"]
        assert main([*args, "--quiet"]) == 0

    run(tmp_path / "a")
    root = tmp_path / "a"
    d = root / "P01" / "week_00"
    for name in ("cloud_labelled.ply", "cloud_labelled_voxel4.ply", "truth_unorganized.json"):
        assert (d / name).is_file(), name
    truth = json.loads((d / "truth_unorganized.json").read_text())
    scan_truth = json.loads((d / "truth.json").read_text())
    assert {int(k) for k in truth["labels"]} == {d_["label"] for d_ in scan_truth["leaves"]}
    v = PlyData.read(str(d / "cloud_labelled.ply"))["vertex"]
    assert v.count == truth["clouds"]["cloud_labelled.ply"]["n_points"]
    for k, t in truth["labels"].items():
        assert int((v["label"] == int(k)).sum()) == t["n_points"]
        assert set(t) >= {
            "length_mm",
            "width_mm",
            "surface_length_mm",
            "area_mm2",
            "visible_fraction",
            "border",
        }
    vv = PlyData.read(str(d / "cloud_labelled_voxel4.ply"))["vertex"]
    q = np.stack([vv["x"], vv["y"], vv["z"]], 1).astype(float) / 4.0 - 0.5
    assert np.abs(q - np.round(q)).max() < 1e-4 and vv.count < v.count
    m = json.loads((root / "manifest.json").read_text())
    assert m["scans"][0]["files"]["cloud_labelled"] == "P01/week_00/cloud_labelled.ply"
    mp = PlyData.read(str(root / "maize" / "plant_0.ply"))["vertex"]
    mt = json.loads((root / "maize" / "plant_0_truth.json").read_text())
    assert sorted(int(k) for k in mt["labels"]) == [1, 2, 3, 4]
    assert mp.count == mt["n_points"] and int((mp["label"] == 0).sum()) == mt["n_stem_points"]
    # same seed, same bytes
    run(tmp_path / "b")
    assert _digest(root) == _digest(tmp_path / "b")
