"""Where the local range fit does not reach: mask pixels without a usable depth placed on the leaf's
overall shape.

``surface_range``: where each pixel's camera ray meets a quadratic height surface over the plane of the
measured points (or that plane, where the curvature is within the noise); ``quadratic_range``: a
quadratic of the range in pixel coordinates, the fallback where a ray misses the surface or the measured
points are no one smooth surface; ``fill_rays``: camera rays for pixels without a point.
"""

from __future__ import annotations

import math

import numpy as np

# surface_range extrapolates the quadric only when it explains the kept points better than their plane
# by at least this F statistic (5 and n - 6 degrees of freedom): noise alone is not bent on into a tip
_QUADRIC_F = 10.0
# ... and only when the (denoised) kept points lie within this RMS of their quadric: a single smooth leaf's
# do, a mask over two leaves' does not, and extending its surface would throw its pixels without depth far
# out. Leaves wavier than a quadric keep the range rule (docs/decisions/0004-surface-fill.md)
_SURFACE_MAX_RMS_MM = 0.5


def quadratic_range(
    d: np.ndarray, known: np.ndarray, at: np.ndarray, min_known: int = 30, *, linear: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Range (and its column / row slopes) at the ``at`` pixels (K,) from a least-squares quadratic
    d = c0 + c1 x + c2 y + c3 x^2 + c4 x y + c5 y^2 over the ``known`` pixels of the range image ``d``
    (h, w) mm (``linear``: the first three terms only, for extrapolating far beyond the known part);
    None with fewer than ``min_known`` known pixels or a degenerate (e.g. one-row) support."""
    rr, cc = np.nonzero(known & np.isfinite(d))
    if rr.size < min_known:
        return None
    step = max(1, rr.size // 4000)  # a regular subset of the kept pixels: six coefficients
    rr, cc = rr[::step], cc[::step]
    r_c, c_c = float(rr.mean()), float(cc.mean())
    scale = max(float(np.ptp(rr)), float(np.ptp(cc)), 1.0)

    def design(r: np.ndarray, c: np.ndarray) -> np.ndarray:
        x, y = (c - c_c) / scale, (r - r_c) / scale
        terms = [np.ones_like(x), x, y] if linear else [np.ones_like(x), x, y, x * x, x * y, y * y]
        return np.stack(terms, axis=1)

    a = design(rr.astype(np.float64), cc.astype(np.float64))
    coef, _, rank, _ = np.linalg.lstsq(a, d[rr, cc], rcond=None)
    if rank < a.shape[1]:
        return None
    if linear:
        coef = np.r_[coef, 0.0, 0.0, 0.0]
    r2, c2 = np.nonzero(at)
    x, y = (c2 - c_c) / scale, (r2 - r_c) / scale
    val = design(r2.astype(np.float64), c2.astype(np.float64)) @ coef[: a.shape[1]]
    dx = (coef[1] + 2 * coef[3] * x + coef[4] * y) / scale  # per column step
    dy = (coef[2] + coef[4] * x + 2 * coef[5] * y) / scale  # per row step
    return val, dx, dy


def surface_range(
    rng_img: np.ndarray, rays: np.ndarray, known: np.ndarray, at: np.ndarray, min_known: int = 30
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Range (and its column / row slopes) at the ``at`` pixels (K,) where their camera rays meet the
    leaf's surface fitted to the ``known`` pixels' points: a quadratic height h(s, t) over the points'
    least-squares plane (s, t in it), or that plane itself where the curvature is within the noise
    (F test). ``rng_img`` (h, w) ranges and ``rays`` (h, w, 3) unit rays from the camera centre (NaN
    where unknown). NaN where a ray misses the surface (grazing, or beyond the fold of the quadric);
    None with fewer than ``min_known`` known points.

    Why the surface before a quadratic of the RANGE in pixel coordinates (``quadratic_range``, the
    fallback where a ray misses the surface): even a flat leaf's range is not polynomial in the pixels
    (its inverse depth is affine), and a leaf that bends away from the camera, so that its tip turns
    grazing and loses its depth, curves on in 3D, which the surface extrapolates and the range polynomial
    does not (docs/decisions/0004-surface-fill.md).
    """
    ok = known & np.isfinite(rng_img)
    rr, cc = np.nonzero(ok)
    if rr.size < min_known:
        return None
    step = max(1, rr.size // 4000)  # a regular subset: six coefficients
    rr, cc = rr[::step], cc[::step]
    p = rng_img[rr, cc, None] * rays[rr, cc]  # the points relative to the camera centre
    c0 = p.mean(axis=0)
    _, sv, vt = np.linalg.svd(p - c0, full_matrices=False)
    if sv[1] < 0.05 * sv[0]:
        return None  # a strip (a few pixel rows) spans no surface to extend
    e1, e2, nrm = vt[0], vt[1], vt[2]
    q = p - c0
    s_k, t_k, h_k = q @ e1, q @ e2, q @ nrm
    scale = max(float(np.ptp(s_k)), float(np.ptp(t_k)), 1.0)

    def design(s_: np.ndarray, t_: np.ndarray) -> np.ndarray:
        return np.stack([np.ones_like(s_), s_, t_, s_ * s_, s_ * t_, t_ * t_], axis=-1)

    a_k = design(s_k / scale, t_k / scale)
    coef, res, rank, _ = np.linalg.lstsq(a_k, h_k, rcond=None)
    n_k = h_k.size
    rss1 = float(res[0]) if res.size else float(np.sum((a_k @ coef - h_k) ** 2))
    rss0 = float(np.sum(h_k**2))  # the plane's (h is measured from it)
    if math.sqrt(rss1 / max(n_k, 1)) > _SURFACE_MAX_RMS_MM:
        return None  # the points are no one smooth surface (a mask over two leaves): nothing to extend
    f_stat = (rss0 - rss1) / 5.0 / max(rss1 / max(n_k - 6, 1), 1e-12)
    if rank < 6 or f_stat < _QUADRIC_F:
        coef = np.zeros(6)  # no curvature the noise does not explain (or a strip): the plane
    # the rays over the targets' bounding box, one pixel wider for the slopes
    ra, ca = np.nonzero(at)
    r_a, r_b = max(int(ra.min()) - 1, 0), min(int(ra.max()) + 2, rng_img.shape[0])
    c_a, c_b = max(int(ca.min()) - 1, 0), min(int(ca.max()) + 2, rng_img.shape[1])
    box = (slice(r_a, r_b), slice(c_a, c_b))
    in_box = np.zeros(at.shape, dtype=bool)
    in_box[box] = True
    ray_b = fill_rays(rays, in_box)[box]  # the same affine ray model as the area pixels get later
    ds, dt, dh = ray_b @ e1 / scale, ray_b @ e2 / scale, ray_b @ nrm
    o_s, o_t, o_h = -(c0 @ e1) / scale, -(c0 @ e2) / scale, -(c0 @ nrm)  # the camera centre
    # the plane's intersection, then Newton steps on f(r) = h(r) - quadric(s(r), t(r))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(np.abs(dh) > 0.05, -o_h / dh, np.nan)
        for _ in range(4):
            s_r, t_r = o_s + r * ds, o_t + r * dt
            f = o_h + r * dh - design(s_r, t_r) @ coef
            dq_ds = coef[1] + 2 * coef[3] * s_r + coef[4] * t_r
            dq_dt = coef[2] + coef[4] * s_r + 2 * coef[5] * t_r
            df = dh - dq_ds * ds - dq_dt * dt
            r = np.where(np.abs(df) > 0.05, r - f / df, np.nan)
    r[~(r > 0)] = np.nan
    gy, gx = np.gradient(r) if min(r.shape) > 1 else (np.full(r.shape, np.nan), np.full(r.shape, np.nan))
    sub = at[box]
    return r[sub], gx[sub], gy[sub]


def fill_rays(rays: np.ndarray, where: np.ndarray) -> np.ndarray:
    """Rays for pixels without a point (missing depth): affine fit of the known rays over the crop."""
    ok = np.isfinite(rays[..., 0])
    out = rays.copy()
    if ok.sum() < 3:
        return out
    rr, cc = np.nonzero(ok)
    step = max(1, rr.size // 2000)  # the rays vary smoothly: a regular subset of 2000 fits as well
    rr, cc = rr[::step], cc[::step]
    a = np.c_[np.ones(rr.size), cc, rr]
    coef, *_ = np.linalg.lstsq(a, rays[rr, cc], rcond=None)
    r2, c2 = np.nonzero(where & ~ok)
    v = np.c_[np.ones(r2.size), c2, r2] @ coef
    out[r2, c2] = v / np.linalg.norm(v, axis=1, keepdims=True)
    return out
