"""The simulator's render agrees with its ground truth (geometry, visibility, noise calibration)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from service.synthetic import SimConfig, flat_target_state, render_scan, single_leaf_state
from service.synthetic.season import make_plants

SMALL = SimConfig().at_resolution(320, 200)


@pytest.fixture(scope="module")
def plant_state():
    plant = make_plants(1, 4, seed=3, config=SMALL)[0]
    return plant.state(2)


@pytest.fixture(scope="module")
def ideal_scan(plant_state):
    return render_scan(plant_state, SMALL.replace(noise=False), seed=11)


def test_scan_shapes_and_frames(ideal_scan):
    s = ideal_scan
    assert s.cloud.xyz.shape == (200, 320, 3) and s.cloud.xyz.dtype == np.float32
    assert s.image.shape == (200, 320, 3) and s.image.dtype == np.uint8
    assert s.labels.shape == (200, 320) and s.labels.dtype == np.uint16
    assert s.camera.width == 320 and s.camera.fx == pytest.approx(1700 * 320 / 1920)
    # the pose maps camera -> world: the camera centre sits ~450 mm from the aim point above the soil centre
    centre = s.camera.pose[:3, 3]
    assert np.linalg.norm(centre - [0, 0, SMALL.target_z_mm]) == pytest.approx(450, abs=20)
    # re-projecting the world points with the pose gives back their pixels
    xyz = s.cloud.xyz.reshape(-1, 3).astype(float)
    ok = np.isfinite(xyz).all(1)
    r, t = s.camera.pose[:3, :3], s.camera.pose[:3, 3]
    pc = (xyz[ok] - t) @ r
    u = s.camera.fx * pc[:, 0] / pc[:, 2] + s.camera.cx
    v = s.camera.fy * pc[:, 1] / pc[:, 2] + s.camera.cy
    idx = np.nonzero(ok)[0]
    assert np.abs(u - idx % 320).max() < 1e-2 and np.abs(v - idx // 320).max() < 1e-2


def test_masked_points_lie_on_their_leaf(plant_state, ideal_scan):
    s = ideal_scan
    leaves = {lf.leaf_id: lf for lf in plant_state.leaves}
    checked = 0
    for d in s.truth["leaves"]:
        m = s.labels == d["label"]
        assert m.sum() == d["visible_pixels"]
        if d["visible_pixels"] < 30:
            continue
        pts = s.cloud.xyz[m].astype(float)
        pts = pts[np.isfinite(pts).all(1)]
        dense, _ = leaves[d["leaf_id"]].geometry.dense_samples(500, 101)
        dist, _ = cKDTree(dense).query(pts)
        assert np.median(dist) < 0.15, d["leaf_id"]
        assert np.quantile(dist, 0.99) < 0.35, d["leaf_id"]
        checked += 1
    assert checked >= 5


def test_visible_fraction_matches_unoccluded_render(plant_state, ideal_scan):
    s = ideal_scan
    occluded = [d for d in s.truth["leaves"] if 0.1 < d["visible_fraction"] < 0.9 and not d["truncated"]]
    full = [d for d in s.truth["leaves"] if d["visible_fraction"] == 1.0 and not d["truncated"]]
    assert occluded and full
    for d in occluded[:2] + full[:1]:
        alone = plant_state.without({d["leaf_id"]}, plant=False, background=False)
        s1 = render_scan(alone, SMALL.replace(noise=False), seed=11)  # same seed: same camera pose
        n_alone = int((s1.labels > 0).sum())
        assert n_alone == d["unoccluded_pixels"]
        assert d["visible_fraction"] == pytest.approx(d["visible_pixels"] / n_alone, abs=1e-4)


def test_flat_top_down_leaf_projected_size_equals_true_size():
    state = single_leaf_state(length_mm=62.0, width_mm=36.0, yaw_deg=20.0)
    cfg = SimConfig(
        width=400, height=300, view="top", target_z_mm=0.0, jitter_mm=0, jitter_deg=0, noise=False
    )
    s = render_scan(state, cfg, seed=1)
    (d,) = s.truth["leaves"]
    assert d["visible_fraction"] == 1.0 and not d["truncated"]
    assert d["projected_length_mm"] == pytest.approx(d["length_mm"], abs=0.1)
    assert d["projected_width_mm"] == pytest.approx(d["width_mm"], abs=0.1)
    assert d["length_mm"] == pytest.approx(62.0, abs=1e-6)
    assert d["width_mm"] == pytest.approx(36.0, abs=0.5)  # serration notches never widen the blade
    # what a plane-projection method measures on the rendered points (0.26 mm pixels at 450 mm)
    pts = s.cloud.xyz[s.labels == d["label"]].astype(float)
    c = pts - pts.mean(0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    a, b = c @ vt[0], c @ vt[1]
    assert np.ptp(a) == pytest.approx(d["length_mm"], abs=1.0)
    assert np.ptp(b) == pytest.approx(d["width_mm"], abs=1.0)
    assert np.abs(c @ vt[2]).max() < 1e-3  # flat
    # the mask area matches the true flattened area (pixel footprint (450/1700)^2 mm^2)
    footprint = (450.0 / 1700.0) ** 2
    assert d["visible_pixels"] * footprint == pytest.approx(d["area_mm2"], rel=0.02)


def test_bent_leaf_projected_shorter_than_true():
    state = single_leaf_state(length_mm=70.0, width_mm=40.0, bend=0.02, cup=0.03)
    s = render_scan(state, SimConfig(width=320, height=240, view="top", target_z_mm=0.0, noise=False), seed=2)
    (d,) = s.truth["leaves"]
    assert d["surface_length_mm"] == pytest.approx(70.0, abs=0.05)
    assert d["projected_length_mm"] < 0.97 * d["length_mm"]
    assert d["projected_width_mm"] < 0.95 * d["width_mm"]


@pytest.mark.parametrize(("distance", "sigma"), [(300.0, 0.8), (600.0, 2.1)])
def test_depth_noise_matches_calibration(distance, sigma):
    state = flat_target_state(size_mm=400.0)
    cfg = SimConfig(width=320, height=200, fx=1700 / 6, fy=1700 / 6, view="top", target_z_mm=0.0)
    cfg = cfg.replace(distance_mm=distance, jitter_mm=0.0, jitter_deg=0.0)
    s = render_scan(state, cfg, seed=5)
    z = s.cloud.xyz[60:140, 100:220, 2].astype(float)  # central pixels: ray ~ plate normal
    z = z[np.isfinite(z)]
    assert len(z) > 9000
    rmse = float(np.sqrt(np.mean(z**2)))
    assert rmse == pytest.approx(sigma, rel=0.05)
    # and the ideal sensor is exact
    s0 = render_scan(state, cfg.replace(noise=False), seed=5)
    assert np.nanmax(np.abs(s0.cloud.xyz[..., 2])) < 1e-3


def test_noise_artefacts_present(plant_state):
    noisy = render_scan(plant_state, SMALL, seed=11)
    ideal = render_scan(plant_state, SMALL.replace(noise=False), seed=11)
    assert (noisy.labels == ideal.labels).all()  # the mask is the truth, artefacts only hit the cloud
    lost = ideal.cloud.valid & ~noisy.cloud.valid
    assert 0.002 < lost.mean() < 0.2  # grazing-angle and random dropouts
    both = ideal.cloud.valid & noisy.cloud.valid
    dev = np.linalg.norm(noisy.cloud.xyz[both] - ideal.cloud.xyz[both], axis=1)
    assert 0.5 < np.median(dev) < 3.0  # ~1.3 mm sigma at ~450 mm
    assert (dev > 20).sum() > 10  # flying pixels at depth edges


def test_projector_shadows_beside_depth_edges():
    state = single_leaf_state(length_mm=70.0, width_mm=40.0, centre_z_mm=120.0, background=True)
    cfg = SimConfig(
        width=320,
        height=200,
        fx=1700 / 6,
        fy=1700 / 6,
        view="top",
        target_z_mm=0.0,
        jitter_mm=0,
        jitter_deg=0,
    )
    off = render_scan(state, cfg.replace(projector_baseline_mm=0.0), seed=4)
    on = render_scan(state, cfg.replace(projector_baseline_mm=60.0), seed=4)
    lost = off.cloud.valid & ~on.cloud.valid
    leaf = on.labels > 0
    assert not (lost & leaf).any()  # the front-most surface is always lit by the projector
    assert lost.sum() > 0.3 * leaf.sum()  # a leaf-sized shadow on the soil / bench below
    cols = np.nonzero(lost)[1]
    assert cols.mean() < np.nonzero(leaf)[1].mean()  # projector on the right: shadow on the left
    assert (on.cloud.valid | lost).sum() == off.cloud.valid.sum()  # nothing else changes
