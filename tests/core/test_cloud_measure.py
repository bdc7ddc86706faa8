"""Labelled unorganized clouds measured in 3D: synthetic leaves with a known answer (flat, arched, double
surfaces of stitched views, sparse voxel grids), degenerate input, and the rendered view."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.cloud_measure import group_labels, measure_labelled_points, thin
from service.core.points_view import render_view


def _strap(length=300.0, width=40.0, *, turn_deg=0.0, step=1.0, noise=0.1, seed=0):
    """A leaf with a sin^0.7 width profile whose midrib is a circular arc turning ``turn_deg`` in the x-z
    plane; cell-centred samples. Returns (points, true area, true max width)."""
    rng = np.random.default_rng(seed)
    th = np.deg2rad(turn_deg)
    u = np.arange(step / 2, length, step)
    prof = lambda f: 0.5 * width * np.sin(np.pi * f) ** 0.7  # noqa: E731
    pts = []
    for ui in u:
        hw = prof(ui / length)
        v = np.arange(-hw + step / 2, hw, step)
        if th > 0:
            r = length / th
            a = -th / 2 + ui / r
            x, z = r * np.sin(a), r * np.cos(a)
        else:
            x, z = ui, 0.0
        pts.append(np.stack([np.full(v.size, x), v, np.full(v.size, z)], axis=1))
    p = np.concatenate(pts) + rng.normal(0.0, noise, (sum(len(q) for q in pts), 3))
    uu = np.linspace(0, length, 200001)
    return p, float(np.trapezoid(2 * prof(uu / length), uu)), width


def test_flat_leaf_sizes_and_area():
    p, area, width = _strap(120.0, 50.0, step=0.8)
    m = measure_labelled_points(p, np.ones(len(p), int)).leaves[0]
    assert m.length_mm == pytest.approx(120.0, abs=1.0)
    assert m.width_mm == pytest.approx(width, abs=1.0)
    assert m.surface_length_mm == pytest.approx(120.0, rel=0.01)
    assert m.area_mm2 == pytest.approx(area, rel=0.03)
    assert m.flags == () and m.length_sigma_mm < 1.0


@pytest.mark.parametrize("turn_deg", [100.0, 150.0])
def test_arched_leaf_gets_its_midrib_length_not_the_chord(turn_deg):
    p, area, width = _strap(600.0, 80.0, turn_deg=turn_deg, step=3.0, noise=0.3)
    m = measure_labelled_points(p, np.ones(len(p), int)).leaves[0]
    chord = 2 * 600.0 / np.deg2rad(turn_deg) * np.sin(np.deg2rad(turn_deg) / 2)
    assert m.length_mm < 0.97 * 600.0  # the planar length is shorter than the arc ...
    assert chord < 0.95 * 600.0
    assert m.surface_length_mm == pytest.approx(600.0, rel=0.02)  # ... the midrib is not
    assert m.width_mm == pytest.approx(width, rel=0.05)  # the width stays across the bend
    assert m.area_mm2 == pytest.approx(area, rel=0.05)


def test_double_surface_of_stitched_views_counts_once():
    p, area, _ = _strap(150.0, 60.0, step=1.0, noise=0.15, seed=1)
    rng = np.random.default_rng(2)
    second = p + np.array([0.7, -0.5, 1.2]) + rng.normal(0, 0.15, p.shape)  # another view, 1.5 mm off
    both = np.concatenate([p, second])
    m = measure_labelled_points(both, np.ones(len(both), int)).leaves[0]
    assert m.area_mm2 == pytest.approx(area, rel=0.05)
    assert m.length_mm == pytest.approx(150.0, abs=2.5)


def test_sparse_voxel_grid_leaf():
    p, area, width = _strap(400.0, 90.0, turn_deg=90.0, step=1.0, noise=0.2)
    vox = np.unique(np.floor(p / 4.0), axis=0) * 4.0 + 2.0  # voxel centres every 4 mm
    m = measure_labelled_points(vox, np.ones(len(vox), int)).leaves[0]
    assert m.surface_length_mm == pytest.approx(400.0, rel=0.03)
    assert m.width_mm == pytest.approx(width, rel=0.08)
    assert m.area_mm2 == pytest.approx(area, rel=0.08)


def test_labels_split_the_cloud_and_results_do_not_depend_on_order():
    a, _, _ = _strap(80.0, 30.0, step=0.8)
    b, _, _ = _strap(60.0, 20.0, step=0.8, seed=3)
    b = b + np.array([0.0, 100.0, 0.0])
    stem = np.random.default_rng(4).normal(0, 5, (500, 3))
    xyz = np.concatenate([a, b, stem])
    lab = np.concatenate([np.full(len(a), 7), np.full(len(b), 3), np.full(len(stem), -1)])
    r = measure_labelled_points(xyz, lab, seed=5)
    assert [lf.label for lf in r.leaves] == [3, 7]
    by = {lf.label: lf for lf in r.leaves}
    assert by[7].length_mm == pytest.approx(80.0, abs=1.0) and by[3].length_mm == pytest.approx(60.0, abs=1.0)
    perm = np.random.default_rng(6).permutation(len(xyz))
    r2 = measure_labelled_points(xyz[perm], lab[perm], seed=5)
    assert [lf.length_mm for lf in r2.leaves] == pytest.approx([lf.length_mm for lf in r.leaves], abs=0.05)
    assert r.params["input"] == "labelled-points"


def test_dense_leaf_is_thinned_to_the_same_size():
    p, _, _ = _strap(100.0, 40.0, step=0.1, noise=0.05)
    assert len(p) > 200_000
    t = thin(p, 12000)
    assert 6000 < len(t) <= 1.15 * 12000
    m = measure_labelled_points(p, np.ones(len(p), int)).leaves[0]
    assert m.length_mm == pytest.approx(100.0, abs=1.0) and m.width_mm == pytest.approx(40.0, abs=1.0)


def test_degenerate_leaves_are_flagged_not_raised():
    few = np.random.default_rng(0).normal(size=(10, 3))
    line = np.stack([np.linspace(0, 50, 200), np.zeros(200), np.zeros(200)], axis=1)
    xyz = np.concatenate([few, line])
    lab = np.concatenate([np.full(10, 1), np.full(200, 2)])
    r = measure_labelled_points(xyz, lab)
    assert r.leaves[0].flags == ("too_few_points",) and np.isnan(r.leaves[0].length_mm)
    assert r.leaves[1].flags == ("fit_failed",)
    assert group_labels(np.array([0, -1, 0])) == []
    with pytest.raises(ValueError, match="labels"):
        measure_labelled_points(xyz, lab[:-1])


def test_render_view_shows_each_leaf():
    a, _, _ = _strap(80.0, 30.0, step=0.8)
    b = a + np.array([0.0, 60.0, 0.0])
    xyz = np.concatenate([a, b])
    lab = np.concatenate([np.full(len(a), 1), np.full(len(b), 2)])
    labels, rgb = render_view(xyz, lab, size_px=320)
    assert max(labels.shape) == 320 and rgb.shape == (*labels.shape, 3)
    counts = np.bincount(labels.ravel(), minlength=3)
    assert counts[1] > 1000 and counts[2] > 1000
    assert abs(counts[1] - counts[2]) < 0.1 * counts[1]  # same leaf, same footprint
