"""Instance masks -> leaf point sets, without full-image work per leaf.

* ``leaf_regions(labels)``: (label, bounding-box slices) for every label > 0 (scipy.ndimage.find_objects,
  one pass over the image).
* ``extract_leaf(xyz, labels, label, box)``: the leaf's points (N, 3) (NaN kept, so the mask outline is
  known), their global pixel coordinates (N, 2) (row, col), and the context flags:
  - ``border``: the mask touches the image border (the leaf may be cut off);
  - ``occluded``: within ``ring_px`` pixels outside the mask there are at least ``min_pixels`` pixels
    nearer to the camera than the nearest leaf pixel: another leaf nearer by more than 3 mm, or any
    surface nearer by more than ``margin_mm`` (something in front hides part of the leaf), when those
    pixels (in runs of at least ``min_run_px``; lone pixels are flying-pixel artefacts) cut into the
    leaf's convex hull or line at least ``border_fraction`` of its border ring. A
    touching leaf behind this one, or a petiole meeting its base, does not make it occluded. The leaf's
    own range is taken from its solid pixels: a mask pixel more than ``flying_mm`` farther than the
    nearest of its 3 x 3 own neighbours is a flying pixel (mixed with the background) and no reference.
  - ``soft_end`` (with ``soft_end_share`` > 0): at an end of the mask's long image axis (its outermost
    ``soft_end_zone``) at least ``soft_end_share`` of the ring continues the leaf's surface (range within
    ``soft_end_mm`` of the nearest own pixel, :func:`_end_contact`): the mask stops inside a surface.
* ``erode(mask, px)``: pixels whose Euclidean distance to the outside exceeds ``px``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError
from skimage.measure import grid_points_in_poly
from skimage.util import unique_rows

from service.core.leaf_size import main_axes


def _norm3(a: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis of (..., 3) (einsum: faster than np.linalg.norm here)."""
    return np.sqrt(np.einsum("...k,...k->...", a, a))


def _hull_count(own: np.ndarray, front: np.ndarray) -> int:
    """Number of ``front`` pixels inside the convex hull of ``own`` (both (h, w) bool).

    Same hull as ``skimage.morphology.convex_hull_image(own)`` (pixel-edge midpoints as vertices,
    vertices and edges included), but the polygon test runs only over the bounding box of ``front``
    (vertices shifted by whole pixels, which is exact) instead of the whole crop.
    """
    fr, fc = np.nonzero(front)
    if fr.size == 0 or not own.any():
        return 0
    # candidate hull pixels: the first and last pixel of every row and column of the mask
    rows = np.flatnonzero(own.any(axis=1))
    cols = np.flatnonzero(own.any(axis=0))
    r_first = own[rows].argmax(axis=1)
    r_last = own.shape[1] - 1 - own[rows, ::-1].argmax(axis=1)
    c_first = own[:, cols].argmax(axis=0)
    c_last = own.shape[0] - 1 - own[::-1, cols].argmax(axis=0)
    coords = np.concatenate(
        [np.c_[rows, r_first], np.c_[rows, r_last], np.c_[c_first, cols], np.c_[c_last, cols]]
    ).astype(np.float64)
    offsets = np.array([[-0.5, 0.0], [0.5, 0.0], [0.0, -0.5], [0.0, 0.5]])
    coords = unique_rows((coords[:, None, :] + offsets).reshape(-1, 2))
    try:
        hull = ConvexHull(coords)
    except QhullError:
        return 0
    r0, c0 = int(fr.min()), int(fc.min())
    shape = (int(fr.max()) - r0 + 1, int(fc.max()) - c0 + 1)
    inside = grid_points_in_poly(shape, hull.points[hull.vertices] - [r0, c0], binarize=False) >= 1
    return int(np.count_nonzero(inside[fr - r0, fc - c0]))


def dilate_square(m: np.ndarray, r: int) -> np.ndarray:
    """Dilation of (h, w) bool ``m`` by the (2r + 1)^2 square (= ``r`` iterations of the 3 x 3 one,
    outside the array empty), as running ORs along rows then columns."""
    if r <= 0:
        return m.copy()
    h, w = m.shape
    cols = np.zeros((h, w + 2 * r), dtype=bool)
    cols[:, r : r + w] = m
    row_or = cols[:, 0:w].copy()
    for k in range(1, 2 * r + 1):
        row_or |= cols[:, k : k + w]
    rows = np.zeros((h + 2 * r, w), dtype=bool)
    rows[r : r + h] = row_or
    out = rows[0:h].copy()
    for k in range(1, 2 * r + 1):
        out |= rows[k : k + h]
    return out


@dataclass(frozen=True)
class LeafPixels:
    label: int
    points: np.ndarray  # (N, 3) float, mm, NaN where the camera saw nothing
    pixels: np.ndarray  # (N, 2) int, (row, col) in the full image
    flags: tuple[str, ...]


def leaf_regions(labels: np.ndarray) -> list[tuple[int, tuple[slice, slice]]]:
    """[(label, (row slice, col slice))] for each label > 0 present in ``labels`` (H, W) int."""
    lab = np.asarray(labels)
    if lab.size == 0:
        return []
    if lab.dtype.kind not in "iu":
        lab = lab.astype(np.int64)
    if lab.min() < 0:
        lab = np.where(lab < 0, 0, lab)
    objs = ndimage.find_objects(lab)
    return [(i + 1, s) for i, s in enumerate(objs) if s is not None]


def _disc_rows(px: float) -> list[int]:
    """Half-widths k(dy) of the disc of pixel offsets within ``px``: |dx| <= k(dy) for dy = -R..R, with
    the disc membership sqrt(dx^2 + dy^2) <= px decided in float64 exactly as the Euclidean distance
    transform compares it (so the erosion equals ``distance_transform_edt(mask) > px``)."""
    r = int(np.floor(px))
    rows = []
    for dy in range(-r, r + 1):
        k = 0
        while np.sqrt(float(dy * dy + (k + 1) * (k + 1))) <= px:
            k += 1
        rows.append(k)
    return rows


def erode(mask: np.ndarray, px: float) -> np.ndarray:
    """Mask pixels farther than ``px`` pixels (Euclidean) from any pixel outside the mask.

    mask : (h, w) bool; outside the array counts as outside the mask. Equal to
    ``distance_transform_edt(pad(mask, 1))[1:-1, 1:-1] > px``; for small ``px`` (<= 6) computed as the
    AND of the disc's shifted copies (row erosions of growing half-width, then shifted rows), which is
    several times faster than the distance transform on leaf crops.
    """
    m = np.asarray(mask, dtype=bool)
    if px <= 0:
        return m.copy()
    if px > 6 or m.ndim != 2:
        padded = np.pad(m, 1)
        dt = ndimage.distance_transform_edt(padded)
        return np.asarray(dt[1:-1, 1:-1] > px)
    rows = _disc_rows(px)
    r = len(rows) // 2
    kmax = max(rows)
    h, w = m.shape
    pad = np.zeros((h + 2 * r, w + 2 * kmax), dtype=bool)
    pad[r : r + h, kmax : kmax + w] = m
    # horizontal erosions: hor[k][i, j] = all of pad[i, j - k .. j + k] (columns of the unpadded image)
    hor = [pad[:, kmax : kmax + w]]
    for k in range(1, kmax + 1):
        hor.append(hor[-1] & pad[:, kmax - k : kmax - k + w] & pad[:, kmax + k : kmax + k + w])
    out = hor[rows[r]][r : r + h].copy()
    for i, k in enumerate(rows):
        if i != r:
            out &= hor[k][i : i + h]
    return out


def _end_contact(
    rows: np.ndarray,
    cols: np.ndarray,
    ring: np.ndarray,
    rng_crop: np.ndarray,
    ir: np.ndarray,
    ic: np.ndarray,
    zone: float,
    same_mm: float,
) -> float:
    """The larger, over the two ends of the mask's long image axis, of the share of the outline ring
    whose surface continues the leaf's (range within ``same_mm`` of the nearest own pixel's).

    rows, cols : the mask's pixels in the crop; ring : (h, w) bool; rng_crop : (h, w) ranges (NaN: none);
    ir, ic : the nearest valid own pixel of every crop pixel. A ring pixel belongs to an end when its
    nearest own pixel lies within ``zone`` x the mask's extent of that end; ring pixels without depth
    count in the share's denominator (they continue nothing).
    """
    if rows.size < 3:
        return 0.0
    own_rc = np.stack([rows, cols], axis=1).astype(np.float64)
    centre, axes = main_axes(own_rc)
    t_own = (own_rc - centre) @ axes[0]
    lo, hi = float(t_own.min()), float(t_own.max())
    span = hi - lo
    if not span > 0:
        return 0.0
    ry, rx = np.nonzero(ring)
    ny, nx = ir[ry, rx], ic[ry, rx]
    t_ring = (np.stack([ny, nx], axis=1) - centre) @ axes[0]
    same = np.abs(np.nan_to_num(rng_crop[ry, rx] - rng_crop[ny, nx], nan=np.inf)) < same_mm
    worst = 0.0
    for end in (t_ring <= lo + zone * span, t_ring >= hi - zone * span):
        n = int(np.count_nonzero(end))
        if n:
            worst = max(worst, float(np.count_nonzero(same & end)) / n)
    return worst


def extract_leaf(
    xyz: np.ndarray,
    labels: np.ndarray,
    label: int,
    box: tuple[slice, slice],
    *,
    camera_center: np.ndarray | None = None,
    ring_px: int = 2,
    min_pixels: int = 3,
    margin_mm: float = 10.0,
    border_fraction: float = 0.07,
    min_run_px: int = 4,
    flying_mm: float = 6.0,
    soft_end_share: float = 0.0,
    soft_end_mm: float = 5.0,
    soft_end_zone: float = 0.08,
) -> LeafPixels:
    """Points, pixels and context flags of one label (see module). xyz : (H, W, 3) mm."""
    h_img, w_img = labels.shape
    r0, r1 = max(box[0].start - ring_px, 0), min(box[0].stop + ring_px, h_img)
    c0, c1 = max(box[1].start - ring_px, 0), min(box[1].stop + ring_px, w_img)
    lab = labels[r0:r1, c0:c1]
    own = lab == label
    pts_crop = xyz[r0:r1, c0:c1]
    rows, cols = np.nonzero(own)
    points = pts_crop[rows, cols].astype(np.float64)
    pixels = np.stack([rows + r0, cols + c0], axis=1)
    flags: list[str] = []
    if box[0].start == 0 or box[1].start == 0 or box[0].stop == h_img or box[1].stop == w_img:
        flags.append("border")
    ring = dilate_square(own, ring_px) & ~own
    occluded = soft_end = False
    if ring.any():
        # Hidden means something borders the mask *in front of* it: another leaf or any surface nearer to
        # the camera than the leaf's own nearest pixel by margin_mm. A neighbour behind it hides nothing.
        c = np.zeros(3) if camera_center is None else np.asarray(camera_center, dtype=np.float64)
        # ranges of the leaf's and the ring's pixels only (nothing else is read)
        near_px = own | ring
        rng_crop = np.full(own.shape, np.nan)
        rng_crop[near_px] = _norm3(pts_crop[near_px] - c)  # float32 - float64 upcasts exactly
        own_valid = own & np.isfinite(rng_crop)
        if flying_mm > 0 and own_valid.any():
            # a flying pixel at the outline (its range mixed with what lies behind the leaf) is no
            # reference for the leaf's own range: against it, the leaf's real neighbours would look
            # in front of it. Own pixels farther than the nearest own pixel of their 3 x 3 window by
            # more than flying_mm are left out of the reference (unless that would leave none).
            lo = ndimage.minimum_filter(np.where(own_valid, rng_crop, np.inf), size=3, mode="nearest")
            solid = own_valid & ~(rng_crop - lo > flying_mm)
            if solid.any():
                own_valid = solid
        cand = ring & np.isfinite(rng_crop)
        if own_valid.any() and cand.any():
            ir, ic = ndimage.distance_transform_edt(~own_valid, return_distances=False, return_indices=True)
            if soft_end_share > 0:
                share = _end_contact(rows, cols, ring, rng_crop, ir, ic, soft_end_zone, soft_end_mm)
                soft_end = share >= soft_end_share
            near = rng_crop[ir[cand], ic[cand]]
            closer = near - rng_crop[cand] > margin_mm
            other = (lab[cand] != 0) & (lab[cand] != label)
            # another leaf in front counts at a smaller depth margin than background clutter
            closer |= other & (near - rng_crop[cand] > min(margin_mm, 3.0))
            front = np.zeros_like(ring)
            front[cand] = closer
            # isolated pixels are sensor artefacts (flying pixels at depth edges), not an occluder
            n_f = int(np.count_nonzero(front))
            if n_f < min_run_px:
                front[...] = False  # no run can be long enough
            elif n_f:
                comp, n_comp = ndimage.label(front, structure=np.ones((3, 3), bool))
                sizes = np.bincount(comp.ravel())
                front &= (sizes >= min_run_px)[comp]
            # Occluded when the things in front cut into the leaf's outline (they lie inside its convex
            # hull: a stem crossing it, a leaf overlapping it) or line a good part of its border; a
            # petiole merely touching the base does neither.
            n_front = int(front.sum())
            occluded = n_front >= max(min_pixels, border_fraction * int(ring.sum()))
            if not occluded and n_front >= min_pixels:
                occluded = _hull_count(own, front) >= min_pixels
    if occluded:
        flags.append("occluded")
    if soft_end:
        flags.append("soft_end")
    return LeafPixels(label=int(label), points=points, pixels=pixels, flags=tuple(flags))
