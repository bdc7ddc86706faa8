"""3D boundaries between surfaces in an organized cloud, inside the vegetation mask.

Neighbouring points farther apart than a depth jump, or whose smoothed surface normals differ by more
than an angle, lie on two surfaces: the boundary cuts the vegetation mask, which separates overlapping
leaves at different heights. A pixel without a point is a boundary too when the valid points around it
lie on two surfaces (the seam of missing points a depth camera leaves between a stem and the leaf behind
it, which the jump test cannot see). Where the vegetation is only a few pixels thick, a jump to a pixel
on its outline (a flying pixel) is no boundary, so a young leaflet is not eaten away by its own outline.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from .params import BoundaryParams


def surface_edges(
    xyz: np.ndarray, mask: np.ndarray, params: BoundaryParams, depth: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """Pixels on a 3D boundary (depth jump or normal angle jump) inside ``mask``, and the cloud smoothed
    within each surface (NaN off the mask; None when there are too few points).

    xyz : (h, w, 3) float, mm, NaN where invalid; depth : ``ndi.distance_transform_edt(mask)`` when the
    caller has it (computed here otherwise).
    """
    valid = np.isfinite(xyz).all(axis=2)
    dxv = np.linalg.norm(xyz[:, 1:] - xyz[:, :-1], axis=2)  # (h, w-1)
    dyv = np.linalg.norm(xyz[1:] - xyz[:-1], axis=2)  # (h-1, w)
    sel_x = mask[:, 1:] & mask[:, :-1] & np.isfinite(dxv)
    sel_y = mask[1:] & mask[:-1] & np.isfinite(dyv)
    both = np.concatenate([dxv[sel_x], dyv[sel_y]])
    if both.size < 10:
        return np.zeros(mask.shape, bool), None
    if depth is None:
        depth = ndi.distance_transform_edt(mask)
    pitch = float(np.median(both))
    thr = max(params.depth_jump_mm, params.depth_jump_ratio * pitch)
    jx = (np.where(np.isfinite(dxv), dxv, 0.0) > thr) & mask[:, 1:] & mask[:, :-1]
    jy = (np.where(np.isfinite(dyv), dyv, 0.0) > thr) & mask[1:] & mask[:-1]
    edges = _pair_marks(mask.shape, jx, jy)
    uncut = np.zeros(mask.shape, bool)
    if params.outline_jump_px > 0:
        uncut = edges & ~_inner_jumps(jx, jy, depth, params)
    if params.nan_edge_px > 0:
        edges |= _seams(xyz, valid, mask, depth, thr, params)
    sm = _smooth_cloud(xyz, valid & mask & ~edges, params.normal_smooth_px)
    if params.use_normals:
        _mark_normal_jumps(edges, sm, params.normal_jump_deg)
    edges &= mask & ~uncut
    if params.edge_min_px > 1 and edges.any():
        # isolated speckles (a noisy or flying pixel jumps against all its neighbours) are not
        # boundaries: they would punch holes into leaves and split them in the watershed
        el, ne = ndi.label(edges, structure=np.ones((3, 3)))
        big = np.bincount(el.ravel()) >= params.edge_min_px
        big[0] = False
        edges = big[el]
    return edges, sm


def _inner_jumps(jx: np.ndarray, jy: np.ndarray, depth: np.ndarray, params: BoundaryParams) -> np.ndarray:
    """(h, w) bool: the pixels of the jumps ``jx`` (h, w-1), ``jy`` (h-1, w) that cut something.

    Where the vegetation is thin (a young leaflet a few pixels across, at most ``outline_jump_thin_px``
    deep within 4 px), a jump to a pixel within ``outline_jump_px`` of the mask's outline (``depth``: its
    distance transform) is most often a flying pixel (its depth mixed with the background's) and cuts
    nothing off; the cut and its dilation would eat the leaflet away (a wide leaf gets its cut border
    back from its neighbours). Such pixels stay out of the smoothing but are no boundary.
    """
    inner = (depth > params.outline_jump_px) | (
        ndi.maximum_filter(depth, size=9) > params.outline_jump_thin_px
    )
    return _pair_marks(depth.shape, jx & inner[:, 1:] & inner[:, :-1], jy & inner[1:] & inner[:-1])


def _seams(
    xyz: np.ndarray,
    valid: np.ndarray,
    mask: np.ndarray,
    depth: np.ndarray,
    thr: float,
    params: BoundaryParams,
) -> np.ndarray:
    """(h, w) bool: the pixels of ``mask`` without a point (``valid`` false) between two surfaces.

    A stem in front of a leaf, seen through a seam of missing points, joins it without a jump: such a
    pixel is a boundary when the valid points within ``nan_edge_px`` of it lie farther apart than
    ``nan_edge_ratio`` x ``nan_edge_px`` x the jump threshold ``thr`` (mm), and it lies at least
    ``nan_edge_min_depth_px`` deep inside the mask (``depth``): inside vegetation wide at this
    resolution (a leaf behind a stem), not where stems and petioles a few pixels wide meet (a junction
    cut off its stalks by such seams would pass for a young leaflet).
    """
    inval = mask & ~valid
    if not inval.any():
        return inval
    size = 2 * params.nan_edge_px + 1
    has_pt = valid & mask
    spread = np.zeros(mask.shape, np.float32)
    for c in range(3):
        v = xyz[..., c]
        hi = ndi.maximum_filter(np.where(has_pt, v, -np.inf), size=size)
        lo = ndi.minimum_filter(np.where(has_pt, v, np.inf), size=size)
        spread = np.maximum(spread, np.where(np.isfinite(hi) & np.isfinite(lo), hi - lo, 0.0))
    seam = inval & (spread > params.nan_edge_ratio * params.nan_edge_px * thr)
    if params.nan_edge_min_depth_px > 0:
        seam &= depth >= params.nan_edge_min_depth_px
    return seam


def _mark_normal_jumps(edges: np.ndarray, sm: np.ndarray, max_deg: float) -> None:
    """Mark in ``edges`` (h, w) bool, in place, the pixel between two pixels 2 apart (along a row or a
    column) whose normals of the smoothed cloud ``sm`` (h, w, 3) differ by more than ``max_deg``."""
    gx = np.full_like(sm, np.nan)
    gy = np.full_like(sm, np.nan)
    gx[:, 1:-1] = sm[:, 2:] - sm[:, :-2]
    gy[1:-1] = sm[2:] - sm[:-2]
    n = np.cross(gx, gy)
    n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-9)
    good: np.ndarray = np.asarray(np.isfinite(n).all(axis=2))
    n = np.nan_to_num(n)
    cos_t = np.cos(np.deg2rad(max_deg))
    step = 2
    cx = np.abs(np.sum(n[:, step:] * n[:, :-step], axis=2)) < cos_t
    cy = np.abs(np.sum(n[step:] * n[:-step], axis=2)) < cos_t
    cx &= good[:, step:] & good[:, :-step]
    cy &= good[step:] & good[:-step]
    edges[:, step // 2 : -step // 2 or None] |= cx
    edges[step // 2 : -step // 2 or None] |= cy


def _pair_marks(shape: tuple[int, ...], jx: np.ndarray, jy: np.ndarray) -> np.ndarray:
    """Both pixels of each marked horizontal (``jx``, (h, w-1)) and vertical (``jy``, (h-1, w)) pair."""
    out = np.zeros(shape[:2], bool)
    out[:, 1:] |= jx
    out[:, :-1] |= jx
    out[1:] |= jy
    out[:-1] |= jy
    return out


def _smooth_cloud(xyz: np.ndarray, weight: np.ndarray, sigma: float) -> np.ndarray:
    """Normalized-convolution Gaussian smoothing of an organized cloud over ``weight`` > 0 pixels (NaN-
    and mask-aware, so neighbouring surfaces and flying pixels outside the weight do not bleed in).
    Pixels with too little support are NaN."""
    w = weight.astype(np.float32)
    filled = np.where(w[..., None] > 0, np.nan_to_num(xyz), 0.0).astype(np.float32)
    wsum = ndi.gaussian_filter(w, sigma)
    sm = np.stack([ndi.gaussian_filter(filled[..., k], sigma) for k in range(3)], axis=-1)
    sm /= np.maximum(wsum, 1e-6)[..., None]
    sm[~((w > 0) & (wsum > 0.3))] = np.nan
    return sm
