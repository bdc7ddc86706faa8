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
from service.core.detection.classical import (
    BoundaryParams,
    RejoinParams,
    SplitParams,
    StemPieceParams,
    SurfaceParams,
    vegetation_mask,
)
from service.core.detection.classical.boundaries import surface_edges
from service.core.detection.classical.regions import rejoin_fragments
from service.core.detection.classical.shape import axes_2d, end_taper
from service.core.detection.classical.split import split_touching
from service.core.detection.classical.surface import off_surface_trimmed, without_far_chunks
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
    out = off_surface_trimmed(m, xyz, SurfaceParams())
    assert out[leaf & ~stub].mean() > 0.99  # the bent leaf is kept whole
    assert out[stub].mean() < 0.05  # the stub is cut
    # nothing off the surface: unchanged
    flat = np.stack([cc, rr, z0], axis=-1)
    np.testing.assert_array_equal(off_surface_trimmed(leaf, flat, SurfaceParams()), leaf)


def test_far_chunk_of_another_surface_is_cut_scattered_flying_pixels_stay() -> None:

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
    out = without_far_chunks(m, xyz, SurfaceParams())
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
    # rule, missed with the rule off; a stem piece standing alone stays rejected
    for length, width in [(26, 8), (28, 7)]:
        small = Leaf(330, 120, length, width, 0.4, 350.0, tilt=(0.2, 0.1))
        sc, det, m = _beside_a_big_leaf(small)
        assert np.count_nonzero(sc.labels == 2) < 200
        assert len(det) == 2 and sorted(m.pairs[:, 1].tolist()) == [1, 2], (length, width)
        assert m.ious.min() > 0.8
        _, _, off = _beside_a_big_leaf(small, params=ClassicalParams().with_overrides(lone_max_contact=0.0))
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

    # a peanut: two discs joined by a shallow neck (~0.84 of their radius)
    h, w = 80, 120
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    core = ((rr - 40) ** 2 + (cc - 40) ** 2 < 26**2) | ((rr - 40) ** 2 + (cc - 68) ** 2 < 26**2)
    neck = 0.5 * np.count_nonzero(core[:, 54])
    assert 0.7 * 26 < neck < 0.95 * 26
    p = SplitParams()
    flat = np.stack([cc, rr, np.zeros_like(cc)], axis=-1)
    # one plane: one region; a fold of 30 degrees at the neck: two; a gentle bend (the same total
    # angle spread over the whole length): one
    assert split_touching(core, p, flat).max() == 1
    fold = flat.copy()
    fold[..., 2] = np.where(cc > 54, (cc - 54) * np.tan(np.deg2rad(30)), 0.0)
    split = split_touching(core, p, fold)
    assert len(np.unique(split[core])) == 2
    assert len(np.unique(split[core & (cc < 50)])) == 1 and len(np.unique(split[core & (cc > 58)])) == 1
    bend = flat.copy()
    bend[..., 2] = 0.5 * np.deg2rad(30) / 80 * (cc - 14) ** 2
    assert split_touching(core, p, bend).max() == 1
    # without a cloud or a brightness image the neck alone decides: one region
    assert split_touching(core, p).max() == 1


def test_two_big_leaves_at_a_clear_neck_and_a_small_angle_are_split() -> None:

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

    p = SplitParams()
    core, rr, cc = peanut(26, 28)
    assert split_touching(core, p, folded(rr, cc, 0.0)).max() == 1
    split = split_touching(core, p, folded(rr, cc, 14.0))
    assert len(np.unique(split[core])) == 2
    assert len(np.unique(split[core & (cc < -4)])) == 1 and len(np.unique(split[core & (cc > 4)])) == 1
    assert split_touching(core, p, folded(rr, cc, 6.0)).max() == 1
    core, rr, cc = peanut(26, 22)  # neck 0.91
    assert split_touching(core, p, folded(rr, cc, 14.0)).max() == 1
    core, rr, cc = peanut(7, 7.5)  # narrow leaflets, neck ~0.84
    assert split_touching(core, p, folded(rr, cc, 14.0)).max() == 1


def test_two_surfaces_by_brightness() -> None:

    h, w = 80, 120
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    core = ((rr - 40) ** 2 + (cc - 40) ** 2 < 26**2) | ((rr - 40) ** 2 + (cc - 68) ** 2 < 26**2)
    p = SplitParams()
    lit = np.where(cc > 54, 100.0, 130.0)  # a leaf in shade lying against a lit one: 23 % darker
    assert len(np.unique(split_touching(core, p, None, lit)[core])) == 2
    shaded = np.where(cc > 54, 120.0, 130.0)  # 8 %: one leaf
    assert split_touching(core, p, None, shaded).max() == 1


def test_seam_of_missing_points_between_two_surfaces_is_a_boundary() -> None:

    # a leaf at 800 mm and a stem lying 60 mm in front of it, 1 mm per pixel, with a seam of missing
    # points between them (as a depth camera leaves along an occluding edge)
    h, w = 40, 60
    rr, cc = np.mgrid[0:h, 0:w].astype(np.float64)
    z = np.full((h, w), 800.0) + 0.2 * cc  # a slightly tilted leaf
    z[(rr >= 10) & (rr < 16)] = 740.0
    mask = np.ones((h, w), bool)
    for seam_px, params in [(1, BoundaryParams()), (2, BoundaryParams(nan_edge_px=2))]:
        xyz = np.stack([cc, rr, z], axis=-1).astype(np.float32)
        seam = (rr >= 16) & (rr < 16 + seam_px)
        xyz[seam] = np.nan
        holes = (rr >= 28) & (rr < 28 + seam_px) & (cc >= 20) & (cc < 40)  # inside the leaf itself
        xyz[holes] = np.nan
        edges, _ = surface_edges(xyz, mask, params)
        assert edges[seam].mean() > 0.9, seam_px  # the seam separates the stem from the leaf
        assert not edges[holes].any(), seam_px  # holes on one surface cut nothing
        edges_off, _ = surface_edges(xyz, mask, BoundaryParams(nan_edge_px=0))
        assert not edges_off[seam].any()  # (what the jump test alone sees: nothing)
    # where thin stems meet (vegetation a few pixels wide) a seam is no boundary: a junction cut off
    # its stalks would pass for a young leaflet
    xyz = np.stack([cc, rr, z], axis=-1).astype(np.float32)
    seam = rr == 16
    xyz[seam] = np.nan
    band = (rr >= 15) & (rr < 18)  # stem row, seam, leaf row: the seam is 2 pixels deep inside
    assert surface_edges(xyz, band, BoundaryParams())[0][seam].mean() > 0.9
    deep3 = BoundaryParams(nan_edge_min_depth_px=3.0)
    assert not surface_edges(xyz, band, deep3)[0][seam].any()
    assert surface_edges(xyz, (rr >= 13) & (rr < 20), deep3)[0][seam].mean() > 0.9


def test_small_rejected_piece_on_the_leaf_surface_rejoins_it() -> None:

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
    out = rejoin_fragments(lab_all, lab, [1], xyz, RejoinParams())
    assert (out[tip] == 1).all()  # the tip is the leaf's again
    assert (out[other] == 0).all()  # another surface is not
    assert (out[stem] == 0).all()  # nor an elongated stem piece (touching or not)
    assert (out[leaf & ~tip] == 1).all()
    assert other.sum() >= 20 and 20 <= stem.sum() < RejoinParams().rejoin_max_area_px
    # the same piece on the leaf's own surface would have rejoined it
    z[other] -= 10.0
    out2 = rejoin_fragments(lab_all, lab, [1], np.stack([cc, rr, z], axis=-1), RejoinParams())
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
        no_disk = ClassicalParams(stem_pieces=StemPieceParams(leaf_min_disk_mm=1e3))
        wide = ClassicalDetector(no_disk).detect(sc.image, sc.cloud)
        assert len(wide) == 0


def test_end_taper_tells_a_leaf_from_a_stem_piece() -> None:
    lance = leaf_mask(Leaf(100, 60, 120, 14, 0.3, 800.0), 120, 200)
    band = stem_mask(Stem(30, 30, 170, 90, 8, 800.0), 120, 200)
    assert end_taper(lance, axes_2d(lance)[2]) < 0.45 < 0.55 < end_taper(band, axes_2d(band)[2])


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
    no_free_tips = ClassicalParams().with_overrides(tips={"free_tips": False, "stub_cut": False})
    old = ClassicalDetector(no_free_tips).detect(image, cloud)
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
    edges, _ = surface_edges(xyz, veg, BoundaryParams())
    assert np.count_nonzero(edges & leaflet) == 0
    assert np.count_nonzero(edges & ring) > 0.7 * np.count_nonzero(ring)
    edges_before, _ = surface_edges(xyz, veg, BoundaryParams(outline_jump_px=0))
    assert np.count_nonzero(ndi.binary_dilation(edges_before) & leaflet) > 0.7 * np.count_nonzero(leaflet)
