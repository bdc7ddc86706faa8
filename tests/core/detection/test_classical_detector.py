"""The classical colour + 3D detector on synthetic scenes with known instances."""

from __future__ import annotations

import numpy as np
import pytest
from detection_scene import Leaf, Scene, Stem, demo_scene, leaf_mask, render, stem_mask

from service.core.detection import (
    ClassicalDetector,
    ClassicalParams,
    Detections,
    match_detections,
    recall_precision,
)
from service.core.detection.classical import _axes_2d, _end_taper
from service.core.detection.matching import MatchResult
from service.core.types import ScanCloud


@pytest.fixture(scope="module")
def scene():  # type: ignore[no-untyped-def]
    return demo_scene(h=300, w=480, seed=3)


def test_demo_scene_all_leaves_found_with_cloud(scene) -> None:  # type: ignore[no-untyped-def]
    det = ClassicalDetector().detect(scene.image, scene.cloud)
    rp = recall_precision(det, scene.labels, iou_threshold=0.5)
    assert rp.n_truth == 7
    assert rp.recall == 1.0 and rp.precision == 1.0
    m = match_detections(det, scene.labels, iou_threshold=0.5)
    assert m.ious.min() > 0.85  # masks are tight, not just overlapping
    assert det.masks.shape == (len(det), 300, 480) and det.masks.dtype == bool
    assert np.all((det.scores > 0) & (det.scores <= 1)) and np.all(det.labels == 1)
    assert det.info()["name"] == "classical"


def test_overlapping_pair_at_different_depths_is_split(scene) -> None:  # type: ignore[no-untyped-def]
    # leaves 3 and 4 (labels) overlap in the image; the front one is 40 mm closer
    det = ClassicalDetector().detect(scene.image, scene.cloud)
    t2d = match_detections(det, scene.labels).truth_to_detection()
    assert 3 in t2d and 4 in t2d and t2d[3] != t2d[4]


def test_overlapping_same_colour_pair_is_split() -> None:
    # two leaves of identical colour, the front one 50 mm closer, hiding ~45 % of the back one
    leaves = [Leaf(200, 150, 160, 70, 0.0, 850.0), Leaf(260, 150, 160, 70, 0.0, 800.0)]
    sc = render(leaves, h=300, w=480, seed=1)
    assert 0.5 < sc.visible_fraction[0] < 0.6
    det = ClassicalDetector().detect(sc.image, sc.cloud)
    m = match_detections(det, sc.labels)
    assert len(det) == 2 and len(m.pairs) == 2
    assert m.ious.min() > 0.8


def test_stems_are_rejected() -> None:
    stems = [
        Stem(40, 150, 440, 150, 4, 900.0),
        Stem(240, 20, 240, 280, 3, 900.0),
        Stem(60, 40, 400, 260, 5, 900.0),
    ]
    sc = render([], stems, h=300, w=480, seed=2)
    assert len(ClassicalDetector().detect(sc.image, sc.cloud)) == 0
    assert len(ClassicalDetector().detect(sc.image, None)) == 0
    # a leaf with a stem attached: one detection whose mask does not run along the stem
    sc2 = render([Leaf(150, 150, 120, 50, 0.0, 800.0)], [Stem(210, 150, 460, 150, 4, 800.0)], h=300, w=480)
    det = ClassicalDetector().detect(sc2.image, sc2.cloud)
    assert len(det) == 1
    assert det.masks[0][:, 240:].sum() == 0
    assert recall_precision(det, sc2.labels).recall == 1.0


def _beside_a_big_leaf(
    small: Leaf, stems: list[Stem] | None = None, params: ClassicalParams | None = None
) -> tuple[Scene, Detections, MatchResult]:
    """A big leaf at (150, 150), as deep as ``small``, beside it (300 x 480, seed 7): scene, detections
    and their match with the truth."""
    sc = render([Leaf(150, 150, 120, 50, 0.0, small.z), small], stems or [], h=300, w=480, seed=7)
    det = ClassicalDetector(params or ClassicalParams()).detect(sc.image, sc.cloud)
    return sc, det, match_detections(det, sc.labels)


def test_young_leaflet_on_a_stalk_is_found() -> None:
    # a leaflet of ~80 px (below the 80 px of an ordinary region at this resolution) hanging from one
    # thin stalk, next to a normal leaf: both found, the stalk not part of the leaflet
    sc, det, m = _beside_a_big_leaf(Leaf(330, 120, 16, 8, 0.4, 800.0), [Stem(260, 200, 323, 123, 2, 805.0)])
    assert np.count_nonzero(sc.labels == 2) < 100
    assert len(det) == 2 and sorted(m.pairs[:, 1].tolist()) == [1, 2]
    assert m.ious.min() > 0.8


def test_small_leaf_touching_a_big_one_is_split() -> None:
    # same depth, no 3D boundary: the neck is narrow for the small leaf, not for the big one
    for length, width, x in [(40, 18, 262), (44, 20, 264), (50, 22, 262)]:
        sc = render(
            [Leaf(180, 150, 140, 60, 0.0, 800.0), Leaf(x, 150, length, width, 0.0, 801.0)], h=300, w=480
        )
        assert sc.visible_fraction.min() > 0.8
        det = ClassicalDetector().detect(sc.image, sc.cloud)
        m = match_detections(det, sc.labels)
        assert len(det) == 2 and len(m.pairs) == 2, (length, width, x)
        assert m.ious.min() > 0.8


def test_empty_and_background_scenes() -> None:
    blank = np.zeros((120, 160, 3), np.uint8)
    assert len(ClassicalDetector().detect(blank)) == 0
    soil = render([], h=120, w=160, seed=4)
    det = ClassicalDetector().detect(soil.image, soil.cloud)
    assert len(det) == 0 and det.masks.shape == (0, 120, 160)
    # an all-NaN cloud (nothing measured) does not break the colour path
    sc = render([Leaf(80, 60, 80, 36, 0.3, 800.0)], h=120, w=160)
    nan_cloud = ScanCloud(xyz=np.full((120, 160, 3), np.nan, np.float32))
    assert len(ClassicalDetector().detect(sc.image, nan_cloud)) == 1


def test_leaf_cut_by_the_border() -> None:
    sc = render([Leaf(10, 150, 140, 60, 0.0, 800.0), Leaf(300, 295, 140, 60, 0.2, 820.0)], h=300, w=480)
    det = ClassicalDetector().detect(sc.image, sc.cloud)
    rp = recall_precision(det, sc.labels)
    assert rp.recall == 1.0 and rp.precision == 1.0
    assert det.masks[:, :, 0].any()  # touches the left border


def test_full_resolution_masks_match_working_resolution() -> None:
    sc = demo_scene(h=1200, w=1920, seed=5)
    det = ClassicalDetector().detect(sc.image, sc.cloud)
    rp = recall_precision(det, sc.labels)
    assert rp.recall == 1.0 and rp.precision == 1.0
    assert match_detections(det, sc.labels).ious.min() > 0.85


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="image must be"):
        ClassicalDetector().detect(np.zeros((10, 10), np.uint8))
    sc = render([], h=50, w=60)
    with pytest.raises(ValueError, match="does not match"):
        ClassicalDetector().detect(np.zeros((40, 60, 3), np.uint8), sc.cloud)


def test_piece_off_the_leaf_surface_is_cut() -> None:
    from service.core.detection.classical import ClassicalParams, _off_surface_trimmed

    rng = np.random.default_rng(0)
    h, w = 60, 80
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    leaf = (rr - 30) ** 2 / 20**2 + (cc - 35) ** 2 / 28**2 < 1.0
    stub = (cc >= 62) & (cc < 74) & (rr >= 26) & (rr < 34)  # a stem piece beside the leaf
    m = leaf | stub
    # a bent leaf (2 mm sag over its length) with 0.5 mm noise; the stub stands 15-25 mm above it
    z0 = 0.0025 * (cc - 35) ** 2 + rng.normal(0, 0.5, (h, w))
    z = z0.copy()
    z[stub] += 15.0 + (cc[stub] - 62) * 1.0
    xyz = np.stack([cc, rr, z], axis=-1)
    out = _off_surface_trimmed(m, xyz, ClassicalParams())
    assert out[leaf & ~stub].mean() > 0.99  # the bent leaf is kept whole
    assert out[stub].mean() < 0.05  # the stub is cut
    # nothing off the surface: unchanged
    flat = np.stack([cc, rr, z0], axis=-1)
    np.testing.assert_array_equal(_off_surface_trimmed(leaf, flat, ClassicalParams()), leaf)


def test_full_resolution_cut_takes_a_petiole_stub_off_the_outline_and_keeps_a_leaf_a_stem_crosses() -> None:
    from service.core.detection.classical import ClassicalParams, _off_surface_cut_full

    rng = np.random.default_rng(2)
    h, w = 90, 120
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    leaf = (rr - 45) ** 2 / 30**2 + (cc - 55) ** 2 / 45**2 < 1.0  # 0.25 mm per pixel: 22 x 15 mm
    stub = (cc >= 100) & (cc < 109) & (rr >= 43) & (rr < 47) & ~leaf  # a petiole stub at the outline
    hole = (cc >= 96) & (rr >= 43) & (rr < 47) & leaf  # no depth where it meets the leaf
    m = leaf | stub
    # a leaf tilted 30 degrees from the camera, 0.5 mm noise; the petiole 18 mm nearer the camera
    z = 500.0 + 0.25 * cc * np.tan(np.radians(30)) + rng.normal(0, 0.5, (h, w))
    z[stub] -= 18.0
    z[hole] = np.nan
    xyz = np.stack([cc * 0.25, rr * 0.25, z], axis=-1)
    out = _off_surface_cut_full(m, xyz, ClassicalParams())
    assert not out[stub].any()  # the stub goes
    assert np.array_equal(out, m & ~stub)  # the rest stays, the pixels without depth in the leaf too
    # a stem across the leaf (not in the mask) leaves two pieces: both stay; the stub still goes
    across = (cc >= 40) & (cc < 46)
    out = _off_surface_cut_full(m & ~across, xyz, ClassicalParams())
    assert np.array_equal(out, m & ~across & ~stub)
    # the stub's pixels without depth beyond the outline go with it (crumbs of the cut)
    z2 = z.copy()
    tail = stub & (cc >= 105)
    z2[tail] = np.nan
    out = _off_surface_cut_full(m, np.stack([cc * 0.25, rr * 0.25, z2], axis=-1), ClassicalParams())
    assert not out[stub].any() and out[leaf].all()
    # nothing off the surface: unchanged
    np.testing.assert_array_equal(_off_surface_cut_full(leaf, xyz, ClassicalParams()), leaf)
    assert not ClassicalParams().surface_out_full  # off by default (README, Results)
    assert ClassicalParams.from_overrides({"surface_out_full": True}).surface_out_full


def test_far_chunk_of_another_surface_is_cut_scattered_flying_pixels_stay() -> None:
    from service.core.detection.classical import ClassicalParams, _without_far_chunks

    rng = np.random.default_rng(1)
    h, w = 80, 100
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    m = (rr - 40) ** 2 / 30**2 + (cc - 45) ** 2 / 40**2 < 1.0  # a leaf 0.5 mm per pixel: 40 x 30 mm
    z = 500.0 + rng.normal(0, 0.5, (h, w))
    chunk = (rr >= 35) & (rr < 45) & (cc >= 80) & (cc < 86)  # 60 px of a surface 120 mm behind
    m |= chunk
    z[chunk] += 120.0
    fly = np.zeros((h, w), bool)
    fly[[20, 30, 50, 60], [30, 50, 40, 60]] = True  # single flying pixels halfway to the background
    z[fly] += 60.0
    xyz = np.stack([cc * 0.5, rr * 0.5, z], axis=-1)
    out = _without_far_chunks(m, xyz, ClassicalParams())
    assert not out[chunk].any()
    assert out[fly].all() and np.array_equal(out, m & ~chunk)


def test_compact_leaflet_kept_short_petiole_piece_rejected() -> None:
    # 0.7 mm per pixel (as on the working image of a 1920 x 1200 scan): a young leaflet of 17 x 6 mm
    # (elongation ~2.7, a cylinder-like 3D elongation for a petiole test) standing alone is a leaflet;
    # a petiole piece of about the same area (25 x 7 px, elongation ~3.6) is not
    for length, width in [(22, 9), (24, 9), (24, 10)]:
        sc, det, m = _beside_a_big_leaf(
            Leaf(330, 120, length, width, 0.4, 350.0), [Stem(60, 260, 85, 250, 7, 352.0)]
        )
        assert 100 < np.count_nonzero(sc.labels == 2) < 200
        assert len(det) == 2 and sorted(m.pairs[:, 1].tolist()) == [1, 2], (length, width)
        assert m.ious.min() > 0.8
        assert not det.masks[:, 235:275, 50:95].any()  # nothing on the petiole piece


def test_narrow_young_leaflet_standing_alone_is_found_a_stem_piece_is_not() -> None:
    # 0.7 mm per pixel: a lanceolate leaflet of 18-20 x 5-6 mm (2D elongation ~3.1-3.6, narrower than the
    # 3.8 mm of the compact-leaflet rule) standing alone, its stalk hidden: found by the lone-leaflet
    # rule (classical 1.10), missed with the rule off; a stem piece standing alone stays rejected
    for length, width in [(26, 8), (28, 7)]:
        small = Leaf(330, 120, length, width, 0.4, 350.0, tilt=(0.2, 0.1))
        sc, det, m = _beside_a_big_leaf(small)
        assert np.count_nonzero(sc.labels == 2) < 200
        assert len(det) == 2 and sorted(m.pairs[:, 1].tolist()) == [1, 2], (length, width)
        assert m.ious.min() > 0.8
        _, _, off = _beside_a_big_leaf(small, params=ClassicalParams(lone_max_contact=0.0))
        assert sorted(off.pairs[:, 1].tolist()) == [1], (length, width)
    sc = render(
        [Leaf(150, 150, 120, 50, 0.0, 350.0)], [Stem(320, 120, 350, 125, 5, 350.0)], h=300, w=480, seed=7
    )
    det = ClassicalDetector().detect(sc.image, sc.cloud)
    assert len(det) == 1 and not det.masks[:, 110:135, 310:360].any()


def test_side_by_side_leaves_at_different_angles_are_split() -> None:
    # two leaves side by side, same colour, the same depth along the edge they share, the second tilted
    # 21 degrees across (0.6 mm per 1.6 mm pixel): the neck between them is shallow (the distance
    # transform alone merges them) but the bands along the boundary lie on two planes
    for dy, seed in [(40, 2), (42, 2), (40, 5)]:
        tilt = 0.6
        leaves = [
            Leaf(200, 120, 160, 60, 0.0, 800.0),
            Leaf(200, 120 + dy, 160, 60, 0.0, 800.0 + tilt * dy / 2, tilt=(0.0, tilt)),
        ]
        sc = render(leaves, h=300, w=480, seed=seed)
        det = ClassicalDetector().detect(sc.image, sc.cloud)
        m = match_detections(det, sc.labels)
        assert len(det) == 2 and len(m.pairs) == 2, (dy, seed)
        assert m.ious.min() > 0.8
    # one wide leaf tilted the same way is not split
    sc = render([Leaf(200, 140, 170, 100, 0.0, 800.0, tilt=(0.0, 0.6))], h=300, w=480, seed=2)
    det = ClassicalDetector().detect(sc.image, sc.cloud)
    assert len(det) == 1 and match_detections(det, sc.labels).ious.min() > 0.95


def test_two_surfaces_test_is_local_to_the_boundary() -> None:
    from service.core.detection.classical import ClassicalParams, _split_touching

    # a peanut: two discs joined by a shallow neck (~0.84 of their radius)
    h, w = 80, 120
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    core = ((rr - 40) ** 2 + (cc - 40) ** 2 < 26**2) | ((rr - 40) ** 2 + (cc - 68) ** 2 < 26**2)
    neck = 0.5 * np.count_nonzero(core[:, 54])
    assert 0.7 * 26 < neck < 0.95 * 26
    p = ClassicalParams()
    flat = np.stack([cc, rr, np.zeros_like(cc)], axis=-1)
    # one plane: one region; a fold of 30 degrees at the neck: two; a gentle bend (the same total
    # angle spread over the whole length): one
    assert _split_touching(core, p, flat).max() == 1
    fold = flat.copy()
    fold[..., 2] = np.where(cc > 54, (cc - 54) * np.tan(np.deg2rad(30)), 0.0)
    split = _split_touching(core, p, fold)
    assert len(np.unique(split[core])) == 2
    assert len(np.unique(split[core & (cc < 50)])) == 1 and len(np.unique(split[core & (cc > 58)])) == 1
    bend = flat.copy()
    bend[..., 2] = 0.5 * np.deg2rad(30) / 80 * (cc - 14) ** 2
    assert _split_touching(core, p, bend).max() == 1
    # without a cloud or a brightness image the neck alone decides: one region
    assert _split_touching(core, p).max() == 1


def test_two_big_leaves_at_a_clear_neck_and_a_small_angle_are_split() -> None:
    from service.core.detection.classical import ClassicalParams, _split_touching

    # two big leaflets meeting at a clear neck (0.84 of their half-width) whose planes differ by 14
    # degrees, less than a crease needs: two leaves; at 6 degrees, or at a shallower neck (0.91), or when
    # both are narrow (the neck test alone is noisy there): one
    def peanut(radius: float, gap: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h, w = int(4 * radius), int(6 * radius)
        rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
        c0, c1 = 1.5 * radius, 1.5 * radius + gap
        core = ((rr - h / 2) ** 2 + (cc - c0) ** 2 < radius**2) | (
            (rr - h / 2) ** 2 + (cc - c1) ** 2 < radius**2
        )
        return core, rr, cc - 0.5 * (c0 + c1)

    def folded(rr: np.ndarray, cc: np.ndarray, deg: float) -> np.ndarray:
        z = np.where(cc > 0, cc * np.tan(np.deg2rad(deg)), 0.0)
        return np.stack([cc, rr, z], axis=-1)

    p = ClassicalParams()
    core, rr, cc = peanut(26, 28)
    assert _split_touching(core, p, folded(rr, cc, 0.0)).max() == 1
    split = _split_touching(core, p, folded(rr, cc, 14.0))
    assert len(np.unique(split[core])) == 2
    assert len(np.unique(split[core & (cc < -4)])) == 1 and len(np.unique(split[core & (cc > 4)])) == 1
    assert _split_touching(core, p, folded(rr, cc, 6.0)).max() == 1
    core, rr, cc = peanut(26, 22)  # neck 0.91
    assert _split_touching(core, p, folded(rr, cc, 14.0)).max() == 1
    core, rr, cc = peanut(7, 7.5)  # narrow leaflets, neck ~0.84
    assert _split_touching(core, p, folded(rr, cc, 14.0)).max() == 1


def test_two_surfaces_by_brightness() -> None:
    from service.core.detection.classical import ClassicalParams, _split_touching

    h, w = 80, 120
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    core = ((rr - 40) ** 2 + (cc - 40) ** 2 < 26**2) | ((rr - 40) ** 2 + (cc - 68) ** 2 < 26**2)
    p = ClassicalParams()
    lit = np.where(cc > 54, 100.0, 130.0)  # a leaf in shade lying against a lit one: 23 % darker
    assert len(np.unique(_split_touching(core, p, None, lit)[core])) == 2
    shaded = np.where(cc > 54, 120.0, 130.0)  # 8 %: one leaf
    assert _split_touching(core, p, None, shaded).max() == 1


def test_seam_of_missing_points_between_two_surfaces_is_a_boundary() -> None:
    from service.core.detection.classical import ClassicalParams, _surface_edges

    # a leaf at 800 mm and a stem lying 60 mm in front of it, 1 mm per pixel, with a seam of missing
    # points between them (as a depth camera leaves along an occluding edge)
    h, w = 40, 60
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    z = np.full((h, w), 800.0) + 0.2 * cc  # a slightly tilted leaf
    z[(rr >= 10) & (rr < 16)] = 740.0
    mask = np.ones((h, w), bool)
    for seam_px, params in [(1, ClassicalParams()), (2, ClassicalParams(nan_edge_px=2))]:
        xyz = np.stack([cc, rr, z], axis=-1).astype(np.float32)
        seam = (rr >= 16) & (rr < 16 + seam_px)
        xyz[seam] = np.nan
        holes = (rr >= 28) & (rr < 28 + seam_px) & (cc >= 20) & (cc < 40)  # inside the leaf itself
        xyz[holes] = np.nan
        edges, _ = _surface_edges(xyz, mask, params)
        assert edges[seam].mean() > 0.9, seam_px  # the seam separates the stem from the leaf
        assert not edges[holes].any(), seam_px  # holes on one surface cut nothing
        edges_off, _ = _surface_edges(xyz, mask, ClassicalParams(nan_edge_px=0))
        assert not edges_off[seam].any()  # (what the jump test alone sees: nothing)
    # where thin stems meet (vegetation a few pixels wide) a seam is no boundary: a junction cut off
    # its stalks would pass for a young leaflet
    xyz = np.stack([cc, rr, z], axis=-1).astype(np.float32)
    seam = rr == 16
    xyz[seam] = np.nan
    band = (rr >= 15) & (rr < 18)  # stem row, seam, leaf row: the seam is 2 pixels deep inside
    assert _surface_edges(xyz, band, ClassicalParams())[0][seam].mean() > 0.9
    deep3 = ClassicalParams(nan_edge_min_depth_px=3.0)
    assert not _surface_edges(xyz, band, deep3)[0][seam].any()
    assert _surface_edges(xyz, (rr >= 13) & (rr < 20), deep3)[0][seam].mean() > 0.9


def test_small_rejected_piece_on_the_leaf_surface_rejoins_it() -> None:
    from service.core.detection.classical import ClassicalParams, _rejoin_fragments

    rng = np.random.default_rng(2)
    h, w = 60, 90
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    leaf = (rr - 30) ** 2 / 18**2 + (cc - 40) ** 2 / 30**2 < 1.0
    tip = leaf & (cc >= 65)  # the leaf's tip, cut off at a false boundary (a shadow, a fold)
    other = ((rr - 9) ** 2 + (cc - 40) ** 2 < 5**2) & ~leaf  # a piece of another leaf 10 mm below
    stem = (rr >= 46) & (rr < 50) & (cc >= 20) & (cc < 42) & ~leaf  # a stem piece at leaf height
    lab_all = np.zeros((h, w), np.int32)
    lab_all[leaf & ~tip] = 1
    lab_all[tip] = 2
    lab_all[other] = 3
    lab_all[stem] = 4
    lab = np.where(lab_all == 1, 1, 0).astype(np.int32)  # only the leaf body was kept
    z = 800.0 + 0.1 * cc + rng.normal(0, 0.3, (h, w))
    z[other] += 10.0
    xyz = np.stack([cc, rr, z], axis=-1)
    out = _rejoin_fragments(lab_all, lab, [1], xyz, ClassicalParams())
    assert (out[tip] == 1).all()  # the tip is the leaf's again
    assert (out[other] == 0).all()  # another surface is not
    assert (out[stem] == 0).all()  # nor an elongated stem piece (touching or not)
    assert (out[leaf & ~tip] == 1).all()
    assert other.sum() >= 20 and 20 <= stem.sum() < ClassicalParams().rejoin_max_area_px
    # the same piece on the leaf's own surface would have rejoined it
    z[other] -= 10.0
    out2 = _rejoin_fragments(lab_all, lab, [1], np.stack([cc, rr, z], axis=-1), ClassicalParams())
    assert (out2[other] == 1).all() and (out2[stem] == 0).all()


def test_leaflet_steeply_tilted_along_its_axis_is_a_leaf() -> None:
    # 0.7 mm per pixel: a leaflet 40 x 16 px in the image (11 mm across its widest inscribed disk,
    # compact in 2D) tilted 1.5 mm deeper per pixel along its axis, so 66 x 11 mm and elongated like a
    # stem piece in 3D: the 2D disk says leaf (the simulator's stems are at most 8.4 mm thick)
    for length, width, tilt in [(40, 16, 1.5), (36, 14, 1.5), (30, 14, 1.2)]:
        sc = render([Leaf(240, 150, length, width, 0.0, 350.0, tilt=(tilt, 0.0))], h=300, w=480, seed=3)
        det = ClassicalDetector().detect(sc.image, sc.cloud)
        m = match_detections(det, sc.labels)
        assert len(det) == 1 and len(m.pairs) == 1, (length, width, tilt)
        assert m.ious.min() > 0.9
        # without the disk rule (its width threshold out of reach) it is taken for a stem
        wide = ClassicalDetector(ClassicalParams(leaf_min_disk_mm=1e3)).detect(sc.image, sc.cloud)
        assert len(wide) == 0


def test_end_taper_tells_a_leaf_from_a_stem_piece() -> None:
    lance = leaf_mask(Leaf(100, 60, 120, 14, 0.3, 800.0), 120, 200)
    band = stem_mask(Stem(30, 30, 170, 90, 8, 800.0), 120, 200)
    assert _end_taper(lance, _axes_2d(lance)[2]) < 0.45 < 0.55 < _end_taper(band, _axes_2d(band)[2])


def _acuminate_leaf_scene(tip_length: float) -> tuple[np.ndarray, ScanCloud, np.ndarray]:
    """One flat leaf (x 110..290) drawn out into a long pointed tip (a narrow leaf inside its right end,
    reaching x 290 + ``tip_length`` - 20) in one colour and shading: (image, cloud, truth mask)."""
    body = Leaf(200, 150, 180, 80, 0.0, 800.0)
    sc = render(
        [body, Leaf(270 + tip_length / 2 - 50, 150, tip_length, 14, 0.0, 800.0)], h=300, w=480, seed=3
    )
    truth = sc.labels > 0
    cc = np.mgrid[0:300, 0:480][1] + 0.5
    shade = 0.85 + 0.3 * (cc - body.cx) / body.length
    img = sc.image.astype(np.float64)
    noise = np.random.default_rng(0).normal(0, 3, (int(truth.sum()), 3))
    img[truth] = np.array(body.color, float) * shade[truth][:, None] + noise
    image = np.clip(img, 0, 255).astype(np.uint8)
    return image, ScanCloud(xyz=sc.cloud.xyz, rgb=image, camera=sc.cloud.camera), truth


def test_long_pointed_tip_is_kept_whole() -> None:
    # the opening that strips attached stems cuts a leaf's thin end; up to a distance it comes back
    # (tip_restore_ratio), a longer pointed tip that ends free comes back whole (free_tips)
    image, cloud, truth = _acuminate_leaf_scene(100.0)
    right = int(np.nonzero(truth.any(axis=0))[0].max())
    assert right >= 315
    det = ClassicalDetector().detect(image, cloud)
    assert len(det) == 1
    assert np.nonzero(det.masks[0].any(axis=0))[0].max() >= right - 2
    assert match_detections(det, truth.astype(np.int32)).ious.min() > 0.9
    old = ClassicalDetector(ClassicalParams(free_tips=False, stub_cut=False)).detect(image, cloud)
    assert len(old) == 1
    assert np.nonzero(old.masks[0].any(axis=0))[0].max() < right - 20  # the tip's last 20+ px were lost


def test_stem_segment_ending_free_is_no_tip() -> None:
    # a stem segment leaving the leaf near its end but off its long axis, and one along the axis longer
    # than the leaf's half-length, both ending free: neither comes back as the leaf's tip
    corner = [Stem(195, 158, 230, 190, 5, 800.0)]
    sc = render([Leaf(150, 150, 120, 50, 0.0, 800.0)], corner, h=300, w=480, seed=4)
    det = ClassicalDetector().detect(sc.image, sc.cloud)
    m = match_detections(det, sc.labels)
    assert len(m.pairs) == 1
    assert det.masks[int(m.pairs[0][0])][175:, :].sum() <= 5  # with tip_axis_ratio 99: 31 px
    along = [Stem(210, 150, 460, 150, 4, 800.0)]
    sc2 = render([Leaf(150, 150, 120, 50, 0.0, 800.0)], along, h=300, w=480, seed=4)
    det2 = ClassicalDetector().detect(sc2.image, sc2.cloud)
    assert len(det2) == 1
    assert det2.masks[0][:, 240:].sum() == 0


def test_flying_pixels_on_a_young_leaflets_outline_cut_nothing() -> None:
    # flying pixels (depth mixed with the soil's) on the outline of a big leaf and of a young leaflet of
    # 62 px: on the leaflet, at most 6 px across, the jumps to them and their dilation would eat it away; there
    # they are no boundary, while the big leaf's outline keeps its jumps (its cut border grows back)
    from scipy import ndimage as ndi

    from service.core.detection.classical import _surface_edges, vegetation_mask

    sc = render(
        [Leaf(150, 150, 120, 50, 0.0, 350.0), Leaf(330, 120, 16, 6, 0.4, 350.0)], h=300, w=480, seed=7
    )
    rng = np.random.default_rng(7)
    xyz = sc.cloud.xyz.copy()
    for label in (1, 2):
        m = sc.labels == label
        fly = m & ~ndi.binary_erosion(m) & (rng.random(m.shape) < 0.8)
        z = xyz[..., 2][fly]
        xyz[fly] *= (1.0 + rng.uniform(0.2, 0.8, z.size) * (1000.0 / z - 1.0))[:, None]
    veg = vegetation_mask(sc.image, ClassicalParams())
    big, leaflet = sc.labels == 1, sc.labels == 2
    ring = big & ~ndi.binary_erosion(big)
    edges, _ = _surface_edges(xyz, veg, ClassicalParams())
    assert np.count_nonzero(edges & leaflet) == 0
    assert np.count_nonzero(edges & ring) > 0.7 * np.count_nonzero(ring)
    edges_before, _ = _surface_edges(xyz, veg, ClassicalParams(outline_jump_px=0))
    assert np.count_nonzero(ndi.binary_dilation(edges_before) & leaflet) > 0.7 * np.count_nonzero(leaflet)


def test_stalk_stub_is_cut_a_free_tip_stays() -> None:
    from service.core.detection.classical import ClassicalParams, _cut_stalk_stubs

    # full resolution, 0.25 mm per pixel: a leaf 50 x 25 mm whose mask took in 10 mm of its 3 mm stalk;
    # the stalk goes on outside the mask for 2 mm, into a stem 3 mm thick; at the leaf's other end a
    # pointed tip 2 mm wide
    h, w = 200, 400
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    leaf = ((cc - 200) / 100) ** 2 + ((rr - 100) / 50) ** 2 < 1
    stalk_in = (np.abs(rr - 100) < 6) & (cc >= 60) & (cc < 105)
    stalk_out = ((np.abs(rr - 100) < 6) & (cc >= 52) & (cc < 60)) | (np.abs(cc - 46) < 6)
    tip = (np.abs(rr - 100) < 4) & (cc >= 295) & (cc < 330)
    mask = leaf | stalk_in | tip
    p = ClassicalParams()

    def cut(m: np.ndarray, veg: np.ndarray) -> np.ndarray:
        masks = m[None].copy()
        _cut_stalk_stubs(masks, veg, 0.25, p)
        return masks[0]

    out = cut(mask, mask | stalk_out)
    assert not (out & stalk_in & (cc < 95)).any()  # the stub is gone ...
    assert (out & tip).sum() == tip.sum()  # ... the free tip is whole
    assert (out & leaf).sum() >= 0.99 * leaf.sum()
    # vegetation that ends within a few pixels (the leaf's own unassigned tip pixels) is no stalk
    assert (cut(mask, mask | (stalk_out & (cc >= 57))) & stalk_in).sum() == stalk_in.sum()
    # nothing outside the mask: nothing is cut
    np.testing.assert_array_equal(cut(mask, mask), mask)


def test_lost_tip_grows_back_a_stalk_and_a_neighbour_do_not() -> None:
    from service.core.detection.classical import ClassicalParams, _grow_free_tips

    # full resolution: a leaf 200 x 100 px whose upsampled mask stops 25 px short of its pointed tip;
    # at the other end its stalk runs on into a stem; along its side an undetected piece of vegetation
    # of a neighbour that ends free; a second mask lies below
    h, w = 240, 420
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    leaf = ((cc - 200) / 100) ** 2 + ((rr - 100) / 50) ** 2 < 1
    tip = (cc >= 300) & (cc < 325) & (np.abs(rr - 100) < 0.25 * (325 - cc))
    stalk = (np.abs(rr - 100) < 3) & (cc >= 60) & (cc < 101) | ((np.abs(cc - 62) < 4) & (rr < 100))
    side = ((cc - 200) / 30) ** 2 + ((rr - 160) / 12) ** 2 < 1
    side &= ~leaf
    other = ((cc - 200) / 60) ** 2 + ((rr - 215) / 18) ** 2 < 1
    other &= ~leaf & ~side
    mask = leaf & (cc < 300)
    veg = leaf | tip | stalk | side | other
    p = ClassicalParams()

    def grow(masks: np.ndarray, veg: np.ndarray, reach: int = 30) -> np.ndarray:
        out = masks.copy()
        _grow_free_tips(out, veg, reach, p)
        return out

    out = grow(np.stack([mask, other]), veg)
    assert (out[0] & tip).sum() >= 0.95 * tip.sum()  # the tip is back ...
    assert not (out[0] & stalk & (cc < 97)).any()  # ... the stalk goes on into the stem: not taken
    assert not (out[0] & side).any()  # a neighbour's piece along the side is no tip
    np.testing.assert_array_equal(out[1], other)  # the other mask holds its pixels
    # a tip longer than the reach goes on beyond it: it may be a stem, so it stays out
    assert not (grow(np.stack([mask, other]), veg, reach=10)[0] & tip & (cc > 305)).any()
    # with the vegetation ending at the mask, nothing grows
    np.testing.assert_array_equal(grow(np.stack([mask, other]), mask | other), np.stack([mask, other]))


def test_full_resolution_refinements_keep_the_demo_scene_whole(scene) -> None:  # type: ignore[no-untyped-def]
    # the two optional full-resolution steps (tip growth, stub cut) on a scene with stems and overlaps
    p = ClassicalParams(tip_grow_full=True, stub_cut_full=True)
    det = ClassicalDetector(p).detect(scene.image, scene.cloud)
    rp = recall_precision(det, scene.labels, iou_threshold=0.5)
    assert rp.recall == 1.0 and rp.precision == 1.0
    assert match_detections(det, scene.labels, iou_threshold=0.5).ious.min() > 0.85
    assert not (det.masks.sum(axis=0) > 1).any()  # no pixel in two masks


def _shadow_scene(
    k: float = 20000.0, side: int = 1, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A leaf behind (z 600 mm) and a nearer leaf (z 400 mm) overlapping it, seen by a camera with a
    projector on its right (``side`` +1; -1 mirrors the scene): the projector cannot light the leaf
    behind just left of the nearer leaf's edge, a band k (1/400 - 1/600) px wide without depth, with a
    few scattered points. Returns (z, xyz, vegetation, near leaf, shadow band), camera frame."""
    rng = np.random.default_rng(seed)
    h, w, fx = 120, 200, 500.0
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    far = (rr - 60) ** 2 / 45**2 + (cc - 80) ** 2 / 70**2 < 1.0
    near = (rr - 60) ** 2 / 35**2 + (cc - 120) ** 2 / 45**2 < 1.0
    z = np.where(near, 400.0, np.where(far, 600.0, 900.0)) + rng.normal(0, 0.3, (h, w))
    width = k * (1 / 400 - 1 / 600)  # 16.7 px for the default k
    left_edge = np.argmax(near, axis=1)  # each row's first near pixel (0 where none)
    band = far & ~near & (cc < left_edge[:, None]) & (cc >= left_edge[:, None] - width)
    band &= near.any(axis=1)[:, None]
    z[band & (rng.random((h, w)) > 0.03)] = np.nan  # 3 % of the shadowed leaf keeps a point
    # other scenes' holes: random drop-outs, and runs between surfaces at random widths
    z[rng.random((h, w)) < 0.002] = np.nan
    if side < 0:
        z, near, band, far = z[:, ::-1].copy(), near[:, ::-1], band[:, ::-1], far[:, ::-1]
    x = (cc - w / 2) * z / fx
    y = (rr - h / 2) * z / fx
    xyz = np.stack([x, y, z], axis=-1)
    return z, xyz, far | near, near, band


def test_projector_shadow_law_is_found_from_the_scan_itself() -> None:
    from service.core.detection.classical import projector_shadow_model

    p = ClassicalParams(shadow_min_runs=10)
    for side in (1, -1):
        z, *_ = _shadow_scene(k=20000.0, side=side)
        model = projector_shadow_model(z, p)
        assert model is not None
        assert model[0] == side
        assert model[1] == pytest.approx(20000.0, rel=0.08)
    # no shadows (holes only at random): no law
    z, *_ = _shadow_scene()
    z = np.where(np.isnan(z), 400.0, z)
    z[np.random.default_rng(1).random(z.shape) < 0.01] = np.nan
    assert projector_shadow_model(z, p) is None


def test_projector_shadow_on_the_leaf_behind_is_cut_from_the_nearer_leafs_mask() -> None:
    from service.core.detection.classical import _cut_projector_shadows

    p = ClassicalParams(shadow_min_runs=10)
    z, xyz, veg, near, band = _shadow_scene()
    assert band.sum() > 500
    own_hole = np.zeros_like(near)
    own_hole[55:60, 115:125] = True  # a hole inside the nearer leaf (a stem's shadow on it) stays
    z[own_hole] = np.nan
    xyz[own_hole] = np.nan
    masks = np.stack([near | band, veg & ~near & ~band])  # the nearer leaf took the shadow along
    _cut_projector_shadows(masks, z, xyz, veg, p)
    assert not masks[0][band].any()
    assert np.array_equal(masks[0], near)  # its own hole stays, and nothing else goes
    assert np.array_equal(masks[1], veg & ~near & ~band)  # the leaf behind casts no shadow here
    # without the shadow's few points taken along, the runs between them stay in the mask
    masks = np.stack([near | band])
    _cut_projector_shadows(masks, z, xyz, veg, ClassicalParams(shadow_min_runs=10, shadow_far_max_share=0.0))
    assert masks[0][band].any()
    # where the leaf behind has its depth, nothing is a shadow
    masks = np.stack([near | band])
    _cut_projector_shadows(masks, np.where(band, 600.0, z), xyz, veg, p)
    assert np.array_equal(masks[0], near | band)
