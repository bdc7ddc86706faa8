"""Plant height above the soil / pot / bench plane (pure numpy).

Assumptions: the scan sees the plant and, around it, the surface it stands on; that support surface
is the largest plane (MSAC, ``threshold_mm``) among the non-plant points. Non-plant points are the
valid pixels outside ``plant_mask`` (or, without a mask, the non-green pixels: excess green
2G - R - B <= 20). The plane's normal is oriented towards the plant (the side holding most plant
points), i.e. against gravity for an upright plant. Plant points without a mask are the green pixels,
or, without colour, every point more than ``threshold_mm`` above the plane.

height = maximum signed distance of the plant points above that plane (mm); NaN when no support plane
with at least ``min_ground_points`` inliers (and ``min_ground_fraction`` of the candidates) exists or
there are no plant points above it.
"""

from __future__ import annotations

import numpy as np

from service.core.plane import PlaneFit, fit_plane
from service.core.types import ScanCloud


def _median_is_negative(d: np.ndarray) -> bool:
    """``np.median(d) < 0`` for finite (N,) ``d``, N >= 1, by counting (O(N), no partition): with k
    values below zero the median is negative when k > N / 2; when k == N / 2 (even N) the two middle
    values are the largest negative and the smallest non-negative one, and their mean decides."""
    n = d.size
    neg = d < 0
    k = int(np.count_nonzero(neg))
    if 2 * k > n:
        return True
    if 2 * k < n or k == 0:
        return False
    lo, hi = float(d[neg].max()), float(d[~neg].min())
    return bool(np.mean([lo, hi]) < 0)


def plant_height(
    cloud: ScanCloud,
    plant_mask: np.ndarray | None = None,
    *,
    rng: np.random.Generator,
    threshold_mm: float = 5.0,
    min_ground_points: int = 200,
    min_ground_fraction: float = 0.15,
    max_points: int = 20000,
) -> float:
    """Plant height in mm (see module). plant_mask : (H, W) bool or None."""
    xyz = cloud.xyz
    h, w = xyz.shape[:2]
    # the support plane is found on a regular sub-grid of the image (enough points, O(max_points))
    step = max(1, int(np.sqrt(h * w / (4.0 * max_points))))
    sub = xyz[::step, ::step]
    valid_s = np.isfinite(sub[..., 0] + sub[..., 1] + sub[..., 2])
    green = green_s = None
    if cloud.rgb is not None:
        rgb = cloud.rgb.astype(np.int16)
        green = (2 * rgb[..., 1] - rgb[..., 0] - rgb[..., 2]) > 20
        green_s = green[::step, ::step]
    plant_idx: np.ndarray | None
    if plant_mask is not None:
        pm = np.asarray(plant_mask, dtype=bool)
        plant_idx = np.flatnonzero(pm)
        ground_cand = valid_s & ~pm[::step, ::step]
        if green_s is not None:
            ground_cand &= ~green_s
    elif green is not None and green_s is not None:
        plant_idx = np.flatnonzero(green)
        ground_cand = valid_s & ~green_s
    else:
        plant_idx = None
        ground_cand = valid_s
    cand_idx = np.flatnonzero(ground_cand)
    if cand_idx.size < min_ground_points:
        return float("nan")
    if cand_idx.size > max_points:  # random subset (with replacement: O(max_points))
        cand_idx = cand_idx[rng.integers(0, cand_idx.size, size=max_points)]
    # gather only the chosen sub-grid points (the same points as indexing all candidates first)
    rows_s, cols_s = np.divmod(cand_idx, ground_cand.shape[1])
    cand = sub[rows_s, cols_s].astype(np.float64)
    fit = fit_plane(cand, threshold_mm=threshold_mm, rng=rng, max_iterations=500)
    if not isinstance(fit, PlaneFit):
        return float("nan")
    n_in = int(fit.inliers.sum())
    if n_in < min(min_ground_points, cand.shape[0]) or n_in < min_ground_fraction * cand.shape[0]:
        return float("nan")
    if plant_idx is not None:
        pp = np.take(xyz.reshape(-1, 3), plant_idx, axis=0).astype(np.float64)
        # a point's distance is finite exactly when its coordinates are (mm values cannot overflow):
        # filtering the distances is the same as filtering the points first, at a third of the work
        d = pp @ fit.normal + fit.offset_mm
        d = d[np.isfinite(d)]
        if d.size == 0:
            return float("nan")
        if _median_is_negative(d):
            d = -d
    else:
        allp = sub[valid_s].astype(np.float64)
        d = allp @ fit.normal + fit.offset_mm
        above, below = int((d > threshold_mm).sum()), int((d < -threshold_mm).sum())
        if below > above:
            d = -d
        full = xyz.reshape(-1, 3).astype(np.float64) @ (fit.normal if below <= above else -fit.normal)
        off = fit.offset_mm if below <= above else -fit.offset_mm
        d = full + off
        d = d[np.isfinite(d) & (d > threshold_mm)]
    if d.size == 0 or d.max() <= 0:
        return float("nan")
    return float(d.max())
