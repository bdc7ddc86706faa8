"""Per-region decisions: which regions are leaves, their stems stripped, their tips kept.

Per region: an opening scaled to its own half-width strips attached stem stubs; its thin ends come back
up to a distance, its free pointed tip in full, and the root of its stalk is cut (:func:`with_free_tips`).
Stem pieces are rejected by their 3D shape (narrow and elongated), or without a cloud by 2D width and
elongation; branched pieces by compactness; small regions (young leaflets) are kept only when they stand
alone and are compact and wider than a petiole (:func:`lone_leaflet`). What sticks out of a kept
region's leaf surface is cut off; small rejected pieces that lie on a kept region's surface rejoin it
(:func:`rejoin_fragments`).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from .params import ClassicalParams, RegionParams, RejoinParams, StemPieceParams, TipParams
from .shape import axes_2d, axis_frame, ellipse_fill, end_taper, pca_normal, shape_3d
from .surface import off_surface_trimmed


def accept_regions(
    lab: np.ndarray,
    opened: np.ndarray,
    veg: np.ndarray,
    stem_radius: float,
    pitch: float,
    p: ClassicalParams,
    xyz: np.ndarray | None,
) -> tuple[np.ndarray, list[int], list[float]]:
    """Strip attached stems from each region, reject stem pieces; returns (new labels, kept ids, scores).

    Per region: an opening with a disk of ``strip_ratio`` x its own half-width cuts attached stem and
    petiole stubs (the largest piece is kept, its edges restored: :func:`with_free_tips`); then the
    region is rejected when it is tiny, mostly stubs, or stem-like (:func:`_stem_piece`). A region
    smaller than ``min_area_px`` (down to ``min_isolated_area_px``) is kept only as a young leaflet:
    standing alone (at most ``isolated_max_contact`` of its outer ring on other regions), hanging from
    at most ``small_max_stalks`` thin attachments, compact in 2D (its 3D shape would be depth noise).
    The score is how well a region fills its inertia ellipse (leaves are compact, debris is not).

    lab : (h, w) int32 regions; opened : the vegetation after the stem-removing opening; veg : the
    vegetation; stem_radius : that opening's radius (px); pitch : mm per pixel (NaN: unknown); xyz :
    (h, w, 3) smoothed cloud, mm, NaN off the surfaces, or None.
    """
    rp = p.regions
    out = np.zeros_like(lab)
    ids: list[int] = []
    scores: list[float] = []
    if int(lab.max()) == 0:
        return out, ids, scores
    # specks of a few pixels (the watershed's leftovers at edges) do not stop a leaf's tip from ending free
    speck = np.bincount(lab.ravel()) < rp.min_isolated_area_px
    speck[0] = False
    for k, sl0 in enumerate(ndi.find_objects(lab), start=1):
        if sl0 is None:
            continue
        pad = 2
        sl = (
            slice(max(sl0[0].start - pad, 0), min(sl0[0].stop + pad, lab.shape[0])),
            slice(max(sl0[1].start - pad, 0), min(sl0[1].stop + pad, lab.shape[1])),
        )
        m = lab[sl] == k
        area = int(m.sum())
        if area < rp.min_isolated_area_px:
            continue
        small = area < rp.min_area_px
        standing = _standing(m, lab[sl], k, veg[sl], pitch, rp)
        if standing is None:
            continue
        lone, maybe_leaflet, stalks = standing
        dt = ndi.distance_transform_edt(m)
        thick = float(dt.max())
        r = rp.strip_ratio * thick
        if r >= 1.0:
            m = _stripped(m, dt, r, lab[sl], k, veg[sl], speck, p.tips)
            area = int(m.sum())
            if area < rp.min_isolated_area_px:
                continue
        if not small and not lone and np.count_nonzero(m & opened[sl]) < rp.min_core_fraction * area:
            continue  # mostly stem stubs around a small junction blob
        ev, elong2d, major = axes_2d(m)
        width3d, elong3d = (float("nan"), float("nan"))
        if xyz is not None and (not small or maybe_leaflet):
            width3d, elong3d = shape_3d(xyz[sl][m])
        fill = ellipse_fill(area, ev)
        minor_mm = 4.0 * np.sqrt(max(ev[0], 0.0)) * pitch  # the 2D width
        leaflet = (
            maybe_leaflet
            and elong2d <= rp.leaflet_max_elongation
            and minor_mm >= rp.leaflet_min_width_mm
            and elong3d <= rp.leaflet_max_elongation_3d  # NaN (too few 3D points): not a leaflet
            and fill >= rp.leaflet_min_fill
        )
        # a young leaflet (compact, wider than a petiole, alone, not a long 3D cylinder) is kept as it is
        if not (leaflet or lone):
            if small:
                # a few points across, the 3D shape is depth noise: the 2D shape decides
                if (maybe_leaflet and stalks > rp.small_max_stalks) or elong2d > rp.small_max_elongation:
                    continue
            elif _stem_piece(
                m, major, elong2d, minor_mm, width3d, elong3d, thick, stem_radius, pitch, p.stem_pieces
            ):
                continue
        if fill < rp.min_fill:
            continue  # branched or ragged: stem junctions, debris
        if xyz is not None and not small and p.surface.surface_out_mm > 0:
            m = off_surface_trimmed(m, xyz[sl], p.surface)
        scores.append(float(np.clip(0.4 + 0.6 * fill, 0.0, 1.0)))
        ids.append(k)
        out[sl][m] = k
    return out, ids, scores


def _standing(
    m: np.ndarray, lab: np.ndarray, k: int, veg: np.ndarray, pitch: float, p: RegionParams
) -> tuple[bool, bool, int] | None:
    """(a lone leaflet, maybe a young leaflet, number of thin attachments) of region ``k`` (``m``) of
    ``lab`` by what surrounds it: its outer ring (2 px) on other regions (the contact) and on vegetation
    ``veg`` (its stalks, 8-connected pieces), all (h, w); None when it is small and neither (a fragment
    of a leaf, or a piece of the stem network). pitch : mm per pixel (NaN: unknown)."""
    area = int(m.sum())
    contact, stalks = 0.0, 0
    if area < p.leaflet_max_area_px:
        ring = ndi.binary_dilation(m, iterations=2) & ~m
        others = np.count_nonzero((lab != 0) & (lab != k) & ring)
        contact = others / max(int(ring.sum()), 1)
        stalks = int(ndi.label(ring & veg, structure=np.ones((3, 3)))[1])
    lone = bool(
        p.lone_max_contact > 0
        and area < p.leaflet_max_area_px
        and contact <= p.lone_max_contact
        and stalks <= p.lone_max_stalks
        and np.isfinite(pitch)
        and lone_leaflet(m, pitch, p)
    )
    # a compact leaflet standing alone is judged by its own shape later, not by the stalk count
    maybe_leaflet = bool(
        area < p.leaflet_max_area_px and contact <= p.isolated_max_contact and np.isfinite(pitch)
    )
    # otherwise a small region is a young leaflet only when it stands alone (background or petioles
    # around it; one that touches other regions is a fragment of a leaf) and hangs from at most one
    # stalk (a piece of the stem network has vegetation leaving it in several places)
    alone = contact <= p.isolated_max_contact and stalks <= p.small_max_stalks
    if area < p.min_area_px and not maybe_leaflet and not lone and not alone:
        return None
    return lone, maybe_leaflet, stalks


def _stripped(
    m: np.ndarray,
    dt: np.ndarray,
    r: float,
    lab: np.ndarray,
    k: int,
    veg: np.ndarray,
    speck: np.ndarray,
    p: TipParams,
) -> np.ndarray:
    """Region ``k`` (``m``, its distance transform ``dt``) after an opening with a disk of ``r`` px: its
    core (the largest piece deeper than ``r``) with its edges and tips restored (:func:`with_free_tips`).
    lab : the regions, veg : the vegetation (all (h, w)); speck : (ids,) bool, regions too small to
    stop a tip from ending free."""
    core = dt > r
    cl, n = ndi.label(core)
    if n > 1:
        sizes = np.bincount(cl.ravel())
        sizes[0] = 0
        core = cl == int(np.argmax(sizes))
    near = ndi.distance_transform_edt(~core)
    stalk = veg & (lab == 0)
    other = veg & (lab != k) & ~speck[lab]
    return with_free_tips(m, near, r, stalk, other, p)


def _stem_piece(
    m: np.ndarray,
    major: np.ndarray,
    elong2d: float,
    minor_mm: float,
    width3d: float,
    elong3d: float,
    thick: float,
    stem_radius: float,
    pitch: float,
    p: StemPieceParams,
) -> bool:
    """Whether the region ``m`` (not small) is a stem piece by its shape.

    With 3D points (``width3d``, ``elong3d`` finite): narrower than ``stem_max_width_mm`` and more
    elongated than ``stem_min_elongation``, unless its widest inscribed disk (2 ``thick`` px) makes it a
    leaf; or a long narrow 2D band (elongation ``elong2d``, width ``minor_mm``) that is no tilted
    lanceolate leaf (compact enough in 3D and tapering along its ``major`` axis). Without: elongated
    more than ``max_elongation`` or thinner than the stem (``stem_radius``, px).
    """
    if not np.isfinite(width3d):
        return bool(elong2d > p.max_elongation or thick < stem_radius + 0.5)
    disk_leaf = 2.0 * thick * pitch >= p.leaf_min_disk_mm and elong2d <= p.leaf_disk_max_elongation
    if width3d < p.stem_max_width_mm and elong3d > p.stem_min_elongation and not disk_leaf:
        return True
    # flying pixels at the stem's sides inflate its 3D width: a long, narrow 2D band is a stem
    return bool(
        elong2d > p.stem_band_elongation
        and minor_mm < p.stem_max_width_mm
        and not (
            elong3d <= p.band_leaf_max_elongation_3d
            and width3d <= p.band_leaf_max_width_mm
            and end_taper(m, major) <= p.band_leaf_max_taper
        )
    )


def lone_leaflet(m: np.ndarray, pitch: float, p: RegionParams) -> bool:
    """The 2D shape test of a region that stands alone (``RegionParams.lone_*``): not too elongated,
    wide enough, filling its inertia ellipse. m : (h, w) bool region; pitch : mm per pixel."""
    ev, elong2d, _major = axes_2d(m)
    return bool(
        elong2d <= p.lone_max_elongation
        and 4.0 * np.sqrt(max(ev[0], 0.0)) * pitch >= p.lone_min_width_mm
        and ellipse_fill(int(m.sum()), ev) >= p.lone_min_fill
    )


def with_free_tips(
    m: np.ndarray, near: np.ndarray, r: float, stalk: np.ndarray, other: np.ndarray, p: TipParams
) -> np.ndarray:
    """The region ``m`` after the opening that strips its attached stems: its core's pixels restored up to
    ``r`` x (1 + ``tip_restore_ratio``) + 1.5 px, then its leaf tip restored in full and the root of its
    stalk cut (``free_tips``, ``stub_cut``).

    near : distance (px) to the region's core (its pixels deeper than ``r``); stalk : vegetation no region
    holds (stems and petioles); other : vegetation outside the region. All (h, w), cropped 2 px around
    the region.

    The stalk's side: the end of the region's long axis where it touches the stalk (none found: either
    end). A piece beyond the restored distance is the tip, and comes back, when it ends free (touches no
    ``other`` vegetation), has ``tip_min_px`` to ``tip_max_share`` x the region's pixels, reaches at most
    ``tip_max_reach`` x the half-length beyond the core, and its centroid lies at the other end of the
    long axis (beyond ``tip_end_ratio`` of the half-length from the centre, within ``tip_axis_ratio`` of
    the half-width of the axis): a long pointed tip, which the distance limit cut. A stem segment that
    ends free lies along a side, at the stalk's end, or is longer. With ``stub_cut``, what
    the restoration added beyond the body (the core restored by ``r`` + 1.5 px) and touches the stalk
    goes: the root of the stalk, which would lengthen the leaf by several mm.
    """
    ring = np.ones((3, 3), bool)
    restored = m & (near <= r * (1.0 + p.tip_restore_ratio) + 1.5)
    body = m & (near <= r + 1.5)
    rr, cc = np.nonzero(body)
    if rr.size < 10:
        return restored
    centre, axis, across, half, half_w = axis_frame(np.stack([rr, cc], axis=1).astype(np.float64))
    touch = ndi.binary_dilation(stalk, ring)
    base = np.argwhere(restored & touch)
    base_side = float(np.sign(np.mean((base - centre) @ axis))) if len(base) else 0.0
    out = restored.copy()
    if p.stub_cut:
        sl, ns = ndi.label(restored & ~body, structure=ring)
        if ns:
            hit = np.zeros(ns + 1, bool)
            hit[np.unique(sl[touch & (sl > 0)])] = True
            hit[0] = False
            out &= ~hit[sl]
    if not p.free_tips:
        return out
    ends = ndi.binary_dilation(other & ~m, ring)
    # the region lies 2 px inside its crop, so only a piece cut by the image border reaches the frame:
    # it may run on out of view
    ends[[0, -1], :] = True
    ends[:, [0, -1]] = True
    area = int(m.sum())
    pl, n = ndi.label(m & ~restored, structure=ring)
    for k in range(1, n + 1):
        piece = pl == k
        size = int(piece.sum())
        if size < p.tip_min_px or size > p.tip_max_share * area or (ends & piece).any():
            continue
        if float(near[piece].max()) > p.tip_max_reach * half:
            continue  # longer than a tip: a stem segment along the axis
        pc = np.argwhere(piece).mean(axis=0) - centre
        t, u = float(pc @ axis), float(pc @ across)
        if abs(t) < p.tip_end_ratio * half or abs(u) > p.tip_axis_ratio * half_w:
            continue
        if base_side != 0.0 and np.sign(t) == base_side:
            continue
        out |= piece
    return out


def rejoin_fragments(
    lab_all: np.ndarray, lab: np.ndarray, ids: list[int], xyz: np.ndarray, p: RejoinParams
) -> np.ndarray:
    """Give small rejected pieces of a leaf back to the kept region they continue.

    The split into regions cuts a leaf at false boundaries too (a shadow, a fold, noise next to a stem
    lying on it); the small pieces cut off that way are rejected as fragments and the leaf comes out
    short. A rejected region of ``lab_all`` (all regions before acceptance) with ``rejoin_min_area_px``
    to ``rejoin_max_area_px`` pixels, not elongated (2D axis ratio <= ``rejoin_max_elongation``: not a
    stem segment), joins the kept region of ``lab`` it touches most when its points (smoothed cloud
    ``xyz``) lie within ``rejoin_plane_mm`` (median) of the plane of that region's band (``rejoin_band_px``
    wide) along their common boundary: the same surface, no step to another leaf.
    lab_all, lab : (h, w) int32 labels (the same ids); xyz : (h, w, 3) mm, NaN off the surfaces.
    """
    kept = np.zeros(int(lab_all.max()) + 1, bool)
    kept[np.asarray(ids, dtype=np.int64)] = True
    rejected = np.where(kept[lab_all], 0, lab_all)
    if not rejected.any():
        return lab
    out = lab.copy()
    objs = ndi.find_objects(rejected)
    pad = int(np.ceil(p.rejoin_band_px)) + 2
    for k, sl0 in enumerate(objs, start=1):
        if sl0 is None:
            continue
        sl = (
            slice(max(sl0[0].start - pad, 0), sl0[0].stop + pad),
            slice(max(sl0[1].start - pad, 0), sl0[1].stop + pad),
        )
        m = rejected[sl] == k
        area = int(m.sum())
        if area < p.rejoin_min_area_px or area >= p.rejoin_max_area_px:
            continue
        if axes_2d(m)[1] > p.rejoin_max_elongation:
            continue
        ring = ndi.binary_dilation(m, structure=np.ones((3, 3))) & ~m
        nb = lab[sl][ring]
        nb = nb[nb > 0]
        if nb.size == 0:
            continue
        j = int(np.bincount(nb).argmax())
        band = (lab[sl] == j) & (ndi.distance_transform_edt(~m) <= p.rejoin_band_px)
        q = xyz[sl][band]
        q = q[np.isfinite(q).all(axis=1)].astype(np.float64)
        r = xyz[sl][m]
        r = r[np.isfinite(r).all(axis=1)].astype(np.float64)
        if len(q) < 10 or len(r) < 3:
            continue
        c, nrm = pca_normal(q)
        if float(np.median(np.abs((r - c) @ nrm))) > p.rejoin_plane_mm:
            continue
        out[sl][m] = j
    return out
