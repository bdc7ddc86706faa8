"""3D cuts of a region or mask that the 2D stages cannot see (with a cloud).

What sticks out of a region's leaf surface (a quadratic height field over its best plane) by more than
a few mm is an attached stem or petiole piece, and is cut off. At full resolution, connected pieces of a
mask whose points lie far from the instance (another surface seen at its boundary, which the working
cloud had no smoothed points for) go too; scattered flying pixels stay for the measurement's own
cleaning.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

from service.core.detection.base import masks_to_boxes

from .params import SurfaceParams


def off_surface_trimmed(m: np.ndarray, xyz: np.ndarray, p: SurfaceParams) -> np.ndarray:
    """The region ``m`` without what sticks out of its leaf surface (an attached stem or petiole piece).

    The pixels :func:`_off_surface_pixels` finds are dropped and the largest 8-connected piece is kept,
    unless that would drop half the region (then ``m`` as is). m : (h, w) bool; xyz : (h, w, 3) mm
    (NaN where unknown; such pixels stay).
    """
    off = _off_surface_pixels(m, xyz, p)
    if off is None or not off.any():
        return m
    keep = m & ~off
    lab, n = ndi.label(keep, structure=np.ones((3, 3)))
    if n > 1:
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        keep = lab == int(np.argmax(sizes))
    if keep.sum() < 0.5 * m.sum():
        return m
    return keep


def _off_surface_pixels(m: np.ndarray, xyz: np.ndarray, p: SurfaceParams) -> np.ndarray | None:
    """(h, w) bool: the pixels of ``m`` whose points stick out of its leaf surface, or None (fewer than 30
    points, or no plane). A quadratic height field over the region's best plane (trimmed PCA) is fitted
    to its points within 4 x ``surface_out_mm`` of that plane (refitted on the ``surface_trim_pct``
    nearest), and a pixel is off when its point lies farther than max(``surface_out_mm``,
    ``surface_out_rms`` x the fit's RMS) from it. m : (h, w) bool; xyz : (h, w, 3) mm (NaN: not off)."""
    pts = xyz[m].astype(np.float64)
    ok = np.isfinite(pts).all(axis=1)
    if np.count_nonzero(ok) < 30:
        return None
    q = pts[ok]
    # the plane first (trimmed PCA): a quadratic could bend towards a chunk of another surface
    sub = q
    c, evec = q.mean(axis=0), np.eye(3)
    for _ in range(3):
        c = sub.mean(axis=0)
        evec = np.linalg.eigh(np.cov((sub - c).T))[1]
        r = np.abs((sub - c) @ evec[:, 0])
        sub = sub[r <= np.percentile(r, 80)]
        if sub.shape[0] < 30:
            return None
    loc = (q - c) @ evec[:, ::-1]  # a, b in the plane, h along the normal
    a, b, h = loc[:, 0], loc[:, 1], loc[:, 2]
    design = np.stack([np.ones_like(a), a, b, a * a, a * b, b * b], axis=1)
    use = np.abs(h) <= 4.0 * p.surface_out_mm  # bent leaves deviate from their plane by a few mm
    if np.count_nonzero(use) < 30:
        return None
    res = h
    for pct in p.surface_trim_pct:
        coef = np.linalg.lstsq(design[use], h[use], rcond=None)[0]
        res = np.abs(h - design @ coef)
        use = res <= np.percentile(res, pct)
    rms = float(np.sqrt(np.mean(res[use] ** 2)))
    off_pt = np.zeros(pts.shape[0], bool)
    off_pt[np.nonzero(ok)[0]] = res > max(p.surface_out_mm, p.surface_out_rms * rms)
    off = np.zeros_like(m)
    off[m] = off_pt
    return off


def cut_far_chunks(masks: np.ndarray, xyz: np.ndarray, p: SurfaceParams) -> None:
    """Take out of each mask, in place, the connected pieces whose points lie far from the instance
    (:func:`without_far_chunks`, within the mask's box). masks : (N, H, W) bool; xyz : (H, W, 3) mm."""
    for i, (x0, y0, x1, y1) in enumerate(masks_to_boxes(masks).astype(int)):
        masks[i, y0:y1, x0:x1] = without_far_chunks(masks[i, y0:y1, x0:x1], xyz[y0:y1, x0:x1], p)


def without_far_chunks(m: np.ndarray, xyz: np.ndarray, p: SurfaceParams) -> np.ndarray:
    """The mask ``m`` without connected pieces of pixels whose 3D points lie far from the instance.

    Far: more than max(``far_chunk_min_mm``, ``far_chunk_ratio`` x the median distance) from the median
    point (``_far_pixels``). Only pieces of >= ``far_chunk_min_px`` such pixels go (another surface seen
    at the boundary); scattered flying pixels stay for the measurement's own cleaning. m : (h, w) bool;
    xyz : (h, w, 3) mm.
    """
    far = _far_pixels(m, xyz, p)
    if far is None or np.count_nonzero(far) < p.far_chunk_min_px:
        return m
    fl, n = ndi.label(far, structure=np.ones((3, 3)))
    big = np.bincount(fl.ravel()) >= p.far_chunk_min_px
    big[0] = False
    return m & ~big[fl]


def _far_pixels(m: np.ndarray, xyz: np.ndarray, p: SurfaceParams) -> np.ndarray | None:
    """(h, w) bool: the pixels of ``m`` whose 3D points lie farther than max(``far_chunk_min_mm``,
    ``far_chunk_ratio`` x the median distance) from the mask's median point; None with fewer than 30
    points."""
    ok = m & np.isfinite(xyz).all(axis=2)
    if np.count_nonzero(ok) < 30:
        return None
    pts = xyz[ok].astype(np.float64)
    d = np.linalg.norm(pts - np.median(pts, axis=0), axis=1)
    thr = max(p.far_chunk_min_mm, p.far_chunk_ratio * float(np.median(d)))
    far = np.zeros_like(m)
    far[ok] = d > thr
    return far
