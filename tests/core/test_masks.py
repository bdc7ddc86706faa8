import numpy as np

from service.core.masks import erode, extract_leaf, leaf_regions


def _flat_scene(h=40, w=60, z=500.0):
    rr, cc = np.mgrid[0:h, 0:w]
    xyz = np.stack([(cc - w / 2) * z / 1000, (rr - h / 2) * z / 1000, np.full((h, w), z)], -1).astype(
        np.float32
    )
    return xyz


def test_regions_and_border_flag():
    labels = np.zeros((40, 60), np.int32)
    labels[10:20, 10:30] = 3
    labels[0:5, 40:50] = 7
    regions = dict(leaf_regions(labels))
    assert set(regions) == {3, 7}
    xyz = _flat_scene()
    inner = extract_leaf(xyz, labels, 3, regions[3])
    edge = extract_leaf(xyz, labels, 7, regions[7])
    assert inner.points.shape == (200, 3) and inner.flags == ()
    assert set(map(tuple, inner.pixels)) == {(r, c) for r in range(10, 20) for c in range(10, 30)}
    assert "border" in edge.flags


def test_occluded_by_neighbour_in_front_and_by_closer_surface():
    xyz = _flat_scene()
    labels = np.zeros((40, 60), np.int32)
    labels[10:20, 10:30] = 1
    labels[10:20, 30:40] = 2  # touching neighbour at the same depth: hides nothing
    regions = dict(leaf_regions(labels))
    assert "occluded" not in extract_leaf(xyz, labels, 1, regions[1]).flags
    front = xyz.copy()
    front[10:20, 30:40, 2] = 490.0  # leaf 2 lies 10 mm in front of leaf 1: leaf 1 is occluded, not 2
    assert "occluded" in extract_leaf(front, labels, 1, regions[1]).flags
    assert "occluded" not in extract_leaf(front, labels, 2, regions[2]).flags
    labels2 = np.zeros_like(labels)
    labels2[10:20, 10:30] = 1
    xyz2 = xyz.copy()
    xyz2[10:20, 30:33, 2] = 450.0  # unlabelled surface 50 mm nearer, right next to the leaf
    r2 = dict(leaf_regions(labels2))
    assert "occluded" in extract_leaf(xyz2, labels2, 1, r2[1]).flags
    xyz3 = xyz.copy()
    xyz3[10:20, 30:33, 2] = 560.0  # farther background: not an occlusion
    assert "occluded" not in extract_leaf(xyz3, labels2, 1, r2[1]).flags


def test_soft_end_when_the_mask_stops_inside_a_surface():
    # a leaf 10 x 20 px at 450 mm over a background at 500 mm: its outline is a depth edge all round; a
    # mask of its left 14 columns stops inside the leaf's surface at its right end
    xyz = _flat_scene()
    xyz[10:20, 10:30, 2] = 450.0
    whole = np.zeros((40, 60), np.int32)
    whole[10:20, 10:30] = 1
    part = np.zeros_like(whole)
    part[10:20, 10:24] = 1
    for lab, soft in ((whole, False), (part, True)):
        lp = extract_leaf(xyz, lab, 1, dict(leaf_regions(lab))[1], soft_end_share=0.3)
        assert ("soft_end" in lp.flags) == soft
        assert "occluded" not in lp.flags
    assert "soft_end" not in extract_leaf(xyz, part, 1, dict(leaf_regions(part))[1]).flags  # 0: off


def test_flying_outline_pixels_are_no_range_reference():
    # A leaf whose outline column is flying pixels (ranges mixed with what lies behind: 40 mm too far),
    # next to an unlabelled surface at the leaf's own depth: that surface hides nothing, but against the
    # flying pixels it looks 40 mm in front. Only the leaf's solid pixels are its range reference.
    xyz = _flat_scene()
    labels = np.zeros((40, 60), np.int32)
    labels[10:20, 10:30] = 1
    xyz[10:20, 29, 2] = 540.0  # the leaf's own outline column: flying pixels
    xyz[10:20, 30:33, 2] = 500.0  # the surface beside it, at the leaf's depth
    regions = dict(leaf_regions(labels))
    assert "occluded" not in extract_leaf(xyz, labels, 1, regions[1]).flags
    assert "occluded" in extract_leaf(xyz, labels, 1, regions[1], flying_mm=0.0).flags  # the former rule
    # a surface really in front still makes the leaf occluded, flying outline or not
    xyz[10:20, 30:33, 2] = 450.0
    assert "occluded" in extract_leaf(xyz, labels, 1, regions[1]).flags
    # a steep leaf (2 mm deeper per 0.5 mm pixel: 76 degrees) has no flying pixels: same flags either way
    tilted = _flat_scene()
    tilted[..., 2] += 2.0 * np.arange(60)[None, :]
    tilted[10:20, 30:33, 2] = tilted[10:20, 29:30, 2] - 30.0  # a surface 30 mm in front beside it
    a = extract_leaf(tilted, labels, 1, regions[1]).flags
    assert a == extract_leaf(tilted, labels, 1, regions[1], flying_mm=0.0).flags and "occluded" in a


def test_erode_removes_two_rings():
    m = np.zeros((20, 20), bool)
    m[2:18, 2:18] = True
    e = erode(m, 2)
    assert e.sum() == 12 * 12 and e[4:16, 4:16].all()
    assert np.array_equal(erode(m, 0), m)


def test_erode_equals_the_euclidean_distance_transform():
    from scipy import ndimage

    rng = np.random.default_rng(3)
    for px in (0.5, 1.0, 1.5, 2.0, 2.3, 3.0, 4.5, 6.0, 7.5):
        for k in range(8):
            h, w = rng.integers(1, 40, 2)
            m = ndimage.binary_opening(rng.random((h, w)) < 0.75) if k % 2 else rng.random((h, w)) < 0.9
            ref = ndimage.distance_transform_edt(np.pad(m, 1))[1:-1, 1:-1] > px
            assert np.array_equal(erode(m, px), ref), (px, k)
    # a 3 x 3 block: its centre is 2 px from the outside, the others 1 px
    block = np.ones((3, 3), bool)
    assert erode(block, 1.5).sum() == 1 and erode(block, 1.5)[1, 1] and not erode(block, 2).any()


def test_square_dilation_equals_iterated_3x3_dilation():
    from scipy import ndimage

    from service.core.masks import dilate_square

    rng = np.random.default_rng(7)
    for r in (0, 1, 2, 3):
        for _ in range(6):
            h, w = rng.integers(1, 30, 2)
            m = rng.random((h, w)) < 0.1
            ref = ndimage.binary_dilation(m, structure=np.ones((3, 3), bool), iterations=r) if r else m
            assert np.array_equal(dilate_square(m, r), ref), r
    one = np.zeros((7, 7), bool)
    one[0, 0] = True
    assert dilate_square(one, 2).sum() == 9  # clipped at the array's corner
