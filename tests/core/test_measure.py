import numpy as np
import pytest

from service.core.measure import MeasureParams, core_fitters, measure_leaf, measure_scan
from service.core.measure.fill import quadratic_range, surface_range
from service.core.types import LEAF_FLAGS, PIPELINE_VERSION, ScanCloud
from tests.core._synth import LeafSpec, make_scan, render

P = MeasureParams(plant_height=False)


def _measure(leaf, method="leafgrow", params=P):
    m = measure_scan(leaf.cloud(), (leaf.labels == 1).astype(np.int32), method=method, params=params, seed=0)
    assert len(m.leaves) == 1
    return m.leaves[0]


@pytest.fixture(scope="module")
def flat_clean():
    return render(LeafSpec(50, 25, distance=400), rng=np.random.default_rng(0), noise=False)


def test_flat_noise_free_leaf_is_exact(flat_clean):
    lf = _measure(flat_clean)
    tr = flat_clean.truth
    # each end: outermost pixels + the expected sub-pixel gap to the outline (a pixel-lattice estimate,
    # about +-1 px at a tip; this axis-aligned tip is over-estimated by ~1 px)
    assert abs(lf.length_mm - 50) < 0.4 and abs(lf.width_mm - 25) < 0.3
    assert abs(lf.area_mm2 - tr.area) / tr.area < 0.01
    assert abs(lf.projected_area_mm2 - tr.area) / tr.area < 0.01
    assert abs(lf.surface_length_mm - 50) < 0.5
    assert lf.flags == () and lf.inlier_ratio > 0.99 and lf.rms_mm < 0.05
    assert abs(abs(lf.normal[2]) - 1) < 1e-3  # frontal leaf: normal along the optical axis...
    assert lf.normal[2] < 0  # ... oriented towards the camera


def test_tilted_noisy_leaf():
    leaf = render(LeafSpec(60, 30, pitch=0.6, roll=0.3, distance=500), rng=np.random.default_rng(1))
    lf = _measure(leaf)
    tr = leaf.truth
    assert abs(lf.length_mm - tr.length_natural) < 1.5
    assert abs(lf.width_mm - tr.width_natural) < 1.0
    assert abs(lf.area_mm2 - tr.area) / tr.area < 0.03
    assert 0 < lf.length_sigma_mm < 1.5 and 0 < lf.width_sigma_mm < 1.5


def test_bent_cupped_leaf_surface_length_and_area():
    spec = LeafSpec(70, 35, kb=np.deg2rad(70) / 70, kc=0.01, pitch=0.3, distance=450)
    leaf = render(spec, rng=np.random.default_rng(2))
    lf = _measure(leaf)
    tr = leaf.truth
    assert tr.length_natural < 68  # bending shortens the projected length ...
    assert abs(lf.length_mm - tr.length_natural) < 1.5
    assert abs(lf.surface_length_mm - 70) / 70 < 0.03  # ... the midrib arc is recovered
    assert abs(lf.area_mm2 - tr.area) / tr.area < 0.05
    assert lf.projected_area_mm2 < lf.area_mm2


def test_injected_outliers_do_not_move_the_result():
    spec = LeafSpec(40, 20, pitch=0.4, distance=450)
    clean = render(spec, rng=np.random.default_rng(3), outlier_fraction=0.0)
    dirty = render(spec, rng=np.random.default_rng(3), outlier_fraction=0.03)
    assert len(dirty.outlier_pixels) > 100
    a, b = _measure(clean), _measure(dirty)
    assert abs(a.length_mm - b.length_mm) < 0.5 and abs(a.width_mm - b.width_mm) < 0.5
    assert abs(b.area_mm2 - a.area_mm2) / a.area_mm2 < 0.02
    assert abs(b.length_mm - dirty.truth.length_natural) < 1.5
    # without cleaning the spikes would enter the plane rms; with it the rms stays at the noise level
    assert b.rms_mm < 2 * dirty.noise_sigma


def test_methods_agree_on_flat_leaf(flat_clean):
    ls = [_measure(flat_clean, m).length_mm for m in ("leafgrow", "pca")]
    assert abs(ls[0] - ls[1]) < 0.1


def test_tiny_and_degenerate_leaves_never_raise():
    fit = core_fitters()["leafgrow"]
    rng = np.random.default_rng(0)
    cases = {
        "empty": np.zeros((0, 3)),
        "two": np.array([[0.0, 0, 500], [1, 1, 500]]),
        "nan": np.full((400, 3), np.nan),
        "collinear": np.c_[np.arange(100.0), np.arange(100.0), np.full(100, 500.0)],
    }
    for name, pts in cases.items():
        lf = measure_leaf(pts, fitter=fit, params=P, rng=rng)
        assert np.isnan(lf.length_mm) and np.isnan(lf.width_mm) and not lf.valid, name
        assert ("fit_failed" in lf.flags) or ("too_few_points" in lf.flags), name
        assert set(lf.flags) <= set(LEAF_FLAGS)
    small = render(LeafSpec(3, 1.5, distance=600), rng=rng, noise=False)
    lf = _measure(small)
    assert "too_few_points" in lf.flags and np.isnan(lf.length_mm)


def test_unorganized_points_measure_like_organized(flat_clean):
    leaf = render(LeafSpec(50, 25, pitch=0.3, distance=400), rng=np.random.default_rng(4), noise=False)
    m = leaf.labels == 1
    pts = leaf.xyz[m].astype(float)
    lf = measure_leaf(pts, fitter=core_fitters()["leafgrow"], params=P, rng=np.random.default_rng(0))
    assert abs(lf.length_mm - leaf.truth.length_natural) < 1.0
    assert abs(lf.width_mm - leaf.truth.width_natural) < 1.0
    assert abs(lf.area_mm2 - leaf.truth.area) / leaf.truth.area < 0.05


def test_scan_of_many_leaves_records_params_and_is_reproducible():
    cloud, labels = make_scan(6, rng=np.random.default_rng(5), width=640, height=400)
    a = measure_scan(cloud, labels, seed=3)
    b = measure_scan(cloud, labels, seed=3)
    assert [x.label for x in a.leaves] == [1, 2, 3, 4, 5, 6]
    assert [x.length_mm for x in a.leaves] == [x.length_mm for x in b.leaves]
    assert a.version == PIPELINE_VERSION and a.method == "leafgrow"
    assert a.params["method"] == "leafgrow" and a.params["seed"] == 3 and a.params["erosion_px"] == 2.0
    assert all(x.valid for x in a.leaves)
    assert 100 < a.plant_height_mm < 250  # soil 150 mm behind the leaves
    d = a.to_dict()
    assert d["leaf_count"] == 6 and set(d["leaves"][0]) >= {
        "length_mm",
        "width_mm",
        "flags",
        "length_sigma_mm",
    }


def test_paper_method_needs_library_fitters_and_labels_must_match():
    cloud = ScanCloud(xyz=np.zeros((4, 5, 3), np.float32))
    with pytest.raises(ValueError, match="paper"):
        measure_scan(cloud, np.zeros((4, 5), int), method="paper")
    with pytest.raises(ValueError, match="labels"):
        measure_scan(cloud, np.zeros((5, 4), int))


def test_narrow_leaf_bent_more_than_wide_keeps_its_width():
    # maize-like: 300 x 40 mm, bent 80 deg along the midrib. Its least-squares plane is the bending plane
    # (the arch is deeper than the leaf is wide), which swaps depth into "width"; leafgrow projects on
    # the natural reference plane (mean surface normal) instead.
    spec = LeafSpec(300, 40, a=0.2, b=0.8, kb=np.deg2rad(80) / 300, pitch=0.2, distance=500, kind="maize")
    leaf = render(spec, rng=np.random.default_rng(6))
    lf = _measure(leaf)
    pca = _measure(leaf, "pca")
    assert abs(lf.width_mm - leaf.truth.width_natural) < 2.0
    assert abs(lf.length_mm - leaf.truth.length_natural) < 4.0  # 1.3 mm pixels at 4x4 binning
    assert pca.width_mm > leaf.truth.width_natural + 10
    assert abs(lf.surface_length_mm - 300) / 300 < 0.03


def test_tip_without_depth_is_measured_from_the_mask():
    # the last 20 % of the leaf (its tip side) has no depth at all, as in a projector shadow
    leaf = render(LeafSpec(60, 30, pitch=0.3, distance=450), rng=np.random.default_rng(11))
    m = leaf.labels == 1
    _, cc = np.nonzero(m)
    xyz = leaf.xyz.copy()
    xyz[m & (np.arange(m.shape[1])[None, :] >= cc.max() - 0.2 * np.ptp(cc))] = np.nan
    shadow = ScanCloud(xyz=xyz, rgb=None, camera=leaf.camera)
    lab = m.astype(np.int32)
    tr = leaf.truth
    lf = measure_scan(shadow, lab, params=P).leaves[0]
    assert abs(lf.length_mm - tr.length_natural) < 1.0 and abs(lf.width_mm - tr.width_natural) < 0.5
    assert abs(lf.area_mm2 - tr.area) / tr.area < 0.02
    # a fifth without depth is measured as usual; most of the leaf without depth is said so; an end
    # placed by the fill is said so (its length is an extrapolation, here a good one)
    assert "depth_filled" not in lf.flags and "end_filled" in lf.flags
    assert "end_filled" not in measure_scan(leaf.cloud(), lab, params=P).leaves[0].flags
    xyz2 = leaf.xyz.copy()
    xyz2[m & (np.arange(m.shape[1])[None, :] >= cc.min() + 0.4 * np.ptp(cc))] = np.nan
    dark = measure_scan(ScanCloud(xyz=xyz2, rgb=None, camera=leaf.camera), lab, params=P).leaves[0]
    assert "depth_filled" in dark.flags and np.isfinite(dark.length_mm)


@pytest.mark.parametrize("side", ["first", "last"])
def test_a_bent_leaf_s_lost_tip_curves_on_with_its_surface(side):
    # a leaf bent 60 degrees along its midrib, seen steeply (pitch 1.2 rad), with 45 % of its length
    # without depth at either end, as where a tip bends away and turns grazing: its ray meets the
    # quadratic surface of the rest of the leaf where the tip is
    for seed in (0, 1):
        leaf = render(
            LeafSpec(60, 30, kb=np.deg2rad(60) / 60, pitch=1.2, distance=450), rng=np.random.default_rng(seed)
        )
        m = leaf.labels == 1
        _, cc = np.nonzero(m)
        cols = np.arange(m.shape[1])[None, :]
        lost = (
            cols <= cc.min() + 0.45 * np.ptp(cc) if side == "first" else cols >= cc.max() - 0.45 * np.ptp(cc)
        )
        xyz = leaf.xyz.copy()
        xyz[m & lost] = np.nan
        cloud = ScanCloud(xyz=xyz, rgb=None, camera=leaf.camera)
        lab = m.astype(np.int32)
        true_len = leaf.truth.length_natural
        lf = measure_scan(cloud, lab, params=P).leaves[0]
        assert abs(lf.length_mm - true_len) < 1.5, (seed, lf.length_mm, true_len)
        assert "end_filled" in lf.flags  # the end is still an extrapolation, and said so


def test_flying_pixels_at_the_outline_do_not_shrink_the_area():
    # the outline's flying pixels are rejected as depths but still count as leaf, at the local fit's range
    leaf = render(LeafSpec(60, 30, pitch=0.3, distance=450), rng=np.random.default_rng(11))
    tr = leaf.truth
    a = _measure(leaf)
    assert abs(a.area_mm2 - tr.area) / tr.area < 0.004


def test_quadratic_range_fill_reproduces_smooth_ranges():

    h, w = 40, 50
    rr, cc = np.mgrid[0:h, 0:w].astype(float)
    d = 450 + 0.3 * cc - 0.2 * rr + 0.01 * cc**2 - 0.004 * cc * rr + 0.002 * rr**2
    known = np.zeros((h, w), bool)
    known[5:30, 5:35] = True
    at = ~known
    val, dx, dy = quadratic_range(d, known, at)
    assert np.allclose(val, d[at], atol=1e-6)
    assert np.allclose(dx, (0.3 + 0.02 * cc - 0.004 * rr)[at], atol=1e-8)
    assert np.allclose(dy, (-0.2 - 0.004 * cc + 0.004 * rr)[at], atol=1e-8)
    plane = 450 + 0.3 * cc - 0.2 * rr
    val, dx, dy = quadratic_range(plane, known, at, linear=True)
    assert np.allclose(val, plane[at], atol=1e-6) and np.allclose(dx, 0.3) and np.allclose(dy, -0.2)
    assert quadratic_range(d, np.zeros((h, w), bool), at) is None  # nothing known
    one_row = np.zeros((h, w), bool)
    one_row[10, :] = True
    assert quadratic_range(d, one_row, at) is None  # degenerate support


def test_bent_small_far_leaflets_have_their_surface_length_within_3_percent():
    # 22 mm leaflets 530 mm away (Zivid-like noise ~1.8 mm along the ray), bent 32 degrees along the
    # midrib, tilted: the short far leaflets whose range noise used to bend the arc or shorten a tip
    errs = []
    for b in (1.25, 1.4):
        for yaw in (0.4, 2.0):
            spec = LeafSpec(22, 11, a=0.6, b=b, kb=np.deg2rad(32) / 22, kc=0.004, roll=0.1, pitch=0.35, yaw=yaw,
                            distance=530)  # fmt: skip
            for seed in range(4):
                leaf = render(spec, rng=np.random.default_rng(seed), outlier_fraction=0.005)
                lf = _measure(leaf)
                errs.append(lf.surface_length_mm / leaf.truth.surface_length - 1)
                assert lf.surface_length_mm >= lf.length_mm
    e = np.abs(errs)
    assert e.max() < 0.03 and e.mean() < 0.01


def test_thin_tip_of_a_long_bent_leaf_grows_back():
    # a maize-like leaf 743 mm long, bent 66 degrees, its pointed tip seen obliquely: the eroded
    # interior ends far before the tip; the put-back passes grow it back a window at a time
    from dataclasses import replace

    spec = LeafSpec(743.33, 55.41, a=0.2147, b=0.9246, kb=-0.0015474, kc=0.0068372, roll=0.24035, pitch=-0.34672,
                    yaw=0.22402, distance=595.8, kind="maize")  # fmt: skip
    leaf = render(spec, rng=np.random.default_rng(1))
    tr = leaf.truth
    one = _measure(leaf, params=replace(P, ring_grow_iterations=1))
    lf = _measure(leaf)
    assert abs(lf.length_mm - tr.length_natural) < 6.0  # 0.8 %
    # one pass: the tip is lost (the surface fill does not step in: this long leaf is no one quadric)
    assert one.length_mm < tr.length_natural - 12.0
    assert abs(lf.surface_length_mm - tr.surface_length) / tr.surface_length < 0.01


def test_end_pixels_must_be_positive():
    with pytest.raises(ValueError, match="end_pixels"):
        MeasureParams(end_pixels=0)


def _pinhole_rays(h, w, f=1700.0):
    rr, cc = np.mgrid[0:h, 0:w].astype(float)
    d = np.stack([(cc - w / 2) / f, (rr - h / 2) / f, np.ones_like(cc)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _bent_leaf_ranges(rays, pitch, bend):
    """Ranges of a surface 450 mm away, tilted by ``pitch`` about the camera's y axis and bent along its
    own s axis: h = bend * s^2 (the nearer intersection of each ray; NaN where a ray misses)."""
    e1 = np.array([np.cos(pitch), 0.0, np.sin(pitch)])
    n = np.array([-np.sin(pitch), 0.0, np.cos(pitch)])
    c = np.array([0.0, 0.0, 450.0])
    de, dn = rays @ e1, rays @ n
    # bend * (r de - c.e1)^2 = r dn - c.n, i.e. A r^2 + B r + C = 0
    a, b, cc = bend * de**2, -(2 * bend * de * (c @ e1) + dn), bend * (c @ e1) ** 2 + c @ n
    with np.errstate(invalid="ignore", divide="ignore"):
        disc = np.sqrt(b * b - 4 * a * cc)
        r1, r2 = 2 * cc / (-b + disc), 2 * cc / (-b - disc)
    return np.where((r1 > 0) & ((r1 < r2) | ~(r2 > 0)), r1, r2), e1


@pytest.mark.parametrize(("pitch", "bend", "max_err_mm"), [(0.9, 0.0, 0.1), (0.6, 0.005, 0.5)])
def test_surface_fill_extends_the_leaf_s_own_shape(pitch, bend, max_err_mm):
    # 60 % of a leaf without depth (a grazing tip): its rays meet the quadric of the measured 40 %

    h, w = 60, 140
    rays = _pinhole_rays(h, w)
    rng, e1 = _bent_leaf_ranges(rays, pitch, bend)
    known = np.zeros((h, w), bool)
    known[:, : int(0.4 * w)] = True
    at = ~known
    img = np.where(known, rng, np.nan)
    val, dx, dy = surface_range(img, np.where(known[..., None], rays, np.nan), known, at)
    along = np.abs((val - rng[at]) * (rays[at] @ e1))  # the error along the leaf's length
    assert np.nanmax(along) < max_err_mm
    assert np.allclose(dx, np.gradient(rng, axis=1)[at], atol=0.05)
    assert np.allclose(dy, np.gradient(rng, axis=0)[at], atol=0.05)
    # points of two surfaces 12 mm apart (a mask over two leaves) are no surface to extend
    two = np.where(np.arange(w)[None, :] < 0.2 * w, img, img + 12.0)
    assert surface_range(two, rays, known, at) is None
    # a strip of two pixel rows spans no surface; too few known pixels give nothing either
    strip = np.zeros((h, w), bool)
    strip[30:32, :56] = True
    assert surface_range(np.where(strip, rng, np.nan), rays, strip, at) is None
    few = np.zeros((h, w), bool)
    few[30, 50:60] = True
    assert surface_range(np.where(few, rng, np.nan), rays, few, at) is None
