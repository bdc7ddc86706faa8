"""The organized (pixel-grid) stages of ``measure_leaf``, on the leaf's crop of the image (h, w):

1. :func:`points_of_mask`: the mask's points on the crop; the eroded interior cleaned by depth jumps;
2. :func:`denoise_along_rays`: eroded border pixels whose range agrees with the interior's wider local
   fit are put back (thin tips grow back over several passes), then a local linear range fit in a
   ``denoise_window`` window gives every mask pixel its denoised range along its camera ray;
3. :func:`fill_missing`: mask pixels whose depth is missing or was rejected take the local fit's range,
   beyond its reach the leaf's overall shape (``fill``); they count as leaf for the areas and extents;
4. :func:`footprints`: slopes averaged over ``gradient_window``, the surface tangents per pixel step and
   the pixel footprints, handed on as a :class:`~.sizes.Surface`;
5. :func:`natural_plane` (method "leafgrow"): the plane perpendicular to the area-weighted mean surface
   normal, and :func:`footprint_areas`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from service.core import cleaning, leaf_size
from service.core.masks import dilate_square, erode
from service.core.plane import PlaneFit

from .fill import fill_rays, quadratic_range, surface_range
from .params import MeasureParams
from .sizes import Pixels, RawPoints, Surface, usable_spacing

NAN = float("nan")
# relative range variance of mask pixels filled from the leaf-wide quadratic (no own depth): they count
# in the midrib profile like a one-sided window's fit
_FILL_LEVERAGE = 0.05


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays: the same products and differences as ``np.cross``
    (bit-identical), without its generic axis handling and temporaries."""
    out = np.empty_like(a)
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    np.subtract(a1 * b2, a2 * b1, out=out[:, 0])
    np.subtract(a2 * b0, a0 * b2, out=out[:, 1])
    np.subtract(a0 * b1, a1 * b0, out=out[:, 2])
    return out


def norm3(a: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis of (..., 3) (einsum: faster than np.linalg.norm here)."""
    return np.sqrt(np.einsum("...k,...k->...", a, a))


@dataclass(frozen=True)
class LeafGrid:
    """A leaf's points on its crop of the pixel grid (h, w).

    mask : (h, w) bool, the leaf's mask pixels; valid : (h, w) bool, those with a finite point;
    points : (h, w, 3) float, mm, the measured points (NaN where not valid); keep : (h, w) bool, the
    cleaned interior (eroded mask, main connected part), the points the planes are fitted to.
    """

    mask: np.ndarray
    valid: np.ndarray
    points: np.ndarray
    keep: np.ndarray


def points_of_mask(
    pts: np.ndarray, finite: np.ndarray, pixels: np.ndarray, params: MeasureParams, *, min_points: int
) -> LeafGrid:
    """The mask's points ``pts`` (N, 3) mm (``finite`` (N,) bool: not NaN) at their ``pixels`` (N, 2) int
    (row, col), on the crop they span; the mask eroded by ``params.erosion_px`` (the whole valid mask when
    fewer than ``min_points`` remain) and cleaned by depth jumps (``cleaning.clean_grid``)."""
    pix = np.asarray(pixels, dtype=np.int64)
    rr, cc = pix[:, 0], pix[:, 1]
    r0, c0 = rr.min(), cc.min()  # column reductions: much faster than pix.min(axis=0)
    rr, cc = rr - r0, cc - c0
    hh, ww = int(rr.max()) + 1, int(cc.max()) + 1
    mask = np.zeros((hh, ww), dtype=bool)
    mask[rr, cc] = True
    valid = np.zeros((hh, ww), dtype=bool)
    valid[rr[finite], cc[finite]] = True
    grid = np.full((hh, ww, 3), np.nan)
    grid.reshape(-1, 3)[(rr * ww + cc)[finite]] = pts[finite]
    core = erode(mask, params.erosion_px) & valid
    if core.sum() < min_points:
        core = valid
    keep = cleaning.clean_grid(
        grid, core, jump_factor=params.jump_factor, min_jump_mm=params.min_jump_mm,
        min_fraction=params.min_component_fraction,
    )  # fmt: skip
    return LeafGrid(mask=mask, valid=valid, points=grid, keep=keep)


@dataclass(frozen=True)
class RangeFit:
    """The along-ray local range fit of a leaf's crop (h, w).

    range : (h, w) mm, each point's distance from the camera centre (NaN without a point); rays : (h, w, 3)
    unit camera rays (NaN without a point); kept : (h, w) bool, the pixels whose own depth is kept (the
    cleaned interior and the border pixels put back); fit, gx, gy : (h, w) the fitted range (mm) and its
    slopes per column / row step (mm / px) over the kept pixels, at every mask pixel (NaN where the
    window holds too few); support : (h, w) the kept pixels in each window; leverage : (h, w) each
    fit's noise variance over the range noise variance; sigma_mm : the robust range noise; tol_mm : the
    put-back tolerance; window : the fit's window, pixels.
    """

    range: np.ndarray
    rays: np.ndarray
    kept: np.ndarray
    fit: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    support: np.ndarray
    leverage: np.ndarray
    sigma_mm: float
    tol_mm: float
    window: int


def denoise_along_rays(leaf: LeafGrid, cam: np.ndarray, params: MeasureParams) -> RangeFit:
    """Put the eroded border back where it agrees with the interior (:func:`_put_back_border`), then fit
    the range of the kept pixels locally (``cleaning.local_range_fit``, window ``denoise_window``) at
    every mask pixel. ``cam`` (3,) mm: the camera centre."""
    diff = leaf.points - cam
    rng_img = norm3(diff)
    rays = diff / rng_img[..., None]
    win = int(params.denoise_window)
    # the put-back window reaches 4 x erosion px (a tip loses erosion / sin(half tip angle) pixels)
    reach = max(win, int(2 * np.ceil(4 * params.erosion_px) + 1))
    kept, sigma_r, tol = _put_back_border(leaf, rng_img, reach, params)
    lev_img = np.empty(rng_img.shape)
    fit, gx, gy, support = cleaning.local_range_fit(
        rng_img, kept, window=win, where=leaf.mask, out_leverage=lev_img
    )
    return RangeFit(
        range=rng_img, rays=rays, kept=kept, fit=fit, gx=gx, gy=gy, support=support, leverage=lev_img,
        sigma_mm=sigma_r, tol_mm=tol, window=win,
    )  # fmt: skip


def _put_back_border(
    leaf: LeafGrid, rng_img: np.ndarray, reach: int, params: MeasureParams
) -> tuple[np.ndarray, float, float]:
    """Eroded border pixels put back where their range (``rng_img`` (h, w) mm) lies within the tolerance
    of the kept pixels' local plane over a ``reach`` window: ``params.ring_grow_iterations`` passes, each
    reaching a window further along thin tips. Returns (kept (h, w) bool, the robust range noise sigma mm,
    the tolerance mm = max(``ring_accept_sigma`` x sigma, half the plane threshold))."""
    mask, valid, keep = leaf.mask, leaf.valid, leaf.keep
    # the noise estimate and the put-back test need the wide fit only, and not at full resolution:
    # it runs on every other row and column (a quarter of the pixels; the window of reach // 2
    # coarse pixels spans the same area), its plane evaluated at each candidate's own position;
    # the noise from its residuals at the coarse kept pixels (plenty for a robust MAD)
    keep_c, rng_c = keep[::2, ::2], rng_img[::2, ::2]
    cand0 = mask & valid & ~keep
    rc, cc0 = np.nonzero(cand0)
    at_c = keep_c.copy()
    at_c[rc // 2, cc0 // 2] = True
    fit_c, gx_c, gy_c, _ = cleaning.local_range_fit(rng_c, keep_c, window=(reach // 2) | 1, where=at_c)
    wide = np.full(rng_img.shape, np.nan)
    i_c, j_c = rc // 2, cc0 // 2
    wide[rc, cc0] = (
        fit_c[i_c, j_c] + 0.5 * gx_c[i_c, j_c] * (cc0 - 2 * j_c) + 0.5 * gy_c[i_c, j_c] * (rc - 2 * i_c)
    )  # fmt: skip
    res_r = (rng_c - fit_c)[keep_c]
    res_r = res_r[np.isfinite(res_r)]
    sigma_r = 1.4826 * float(np.median(np.abs(res_r - np.median(res_r)))) if res_r.size else 0.0
    tol = max(params.ring_accept_sigma * sigma_r, 0.5 * params.threshold_mm)
    ext = keep.copy()
    for it in range(params.ring_grow_iterations):
        cand = mask & valid & ~ext & np.isfinite(wide)
        accept = cand & (np.abs(rng_img - wide) <= tol)
        if not accept.any():
            break
        ext |= accept
        if it + 1 < params.ring_grow_iterations:
            # the next pass grows thin tips a window further; a candidate's fit changes only where
            # pixels were just accepted within its window: refit those, on their bounding box
            # (candidates far off the surface, e.g. flying pixels, cannot come within tol: skipped)
            near = dilate_square(accept, reach // 2) & mask & valid & ~ext
            near &= ~(np.abs(rng_img - wide) > 3.0 * tol)  # NaN (no support yet) stays
            if not near.any():
                break
            rows_n, cols_n = np.flatnonzero(near.any(axis=1)), np.flatnonzero(near.any(axis=0))
            r_a, r_b = max(int(rows_n[0]) - reach // 2, 0), int(rows_n[-1]) + reach // 2 + 1
            c_a, c_b = max(int(cols_n[0]) - reach // 2, 0), int(cols_n[-1]) + reach // 2 + 1
            box_n = (slice(r_a, r_b), slice(c_a, c_b))
            wide = np.full(rng_img.shape, np.nan)
            wide[box_n], _, _, _ = cleaning.local_range_fit(
                rng_img[box_n], ext[box_n], window=reach, where=near[box_n], slopes=False
            )
    return ext, sigma_r, tol


@dataclass(frozen=True)
class Filled:
    """A leaf's crop (h, w) after the fill.

    range : (h, w) mm, the denoised range at the kept pixels and the filled one at the filled pixels;
    rays : (h, w, 3) unit camera rays, also at filled pixels without a point; area : (h, w) bool, the
    area pixels (kept or filled); gx, gy : (h, w) mm / px, the local slopes (NaN where none); leverage :
    (h, w), each range's relative noise variance (1 for a kept pixel's raw range); measured : (h, w)
    bool, the pixels whose own depth was kept and fitted; depth_filled : more than
    ``depth_filled_share`` of the area pixels had no measured depth.
    """

    range: np.ndarray
    rays: np.ndarray
    area: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    leverage: np.ndarray
    measured: np.ndarray
    depth_filled: bool


def fill_missing(leaf: LeafGrid, rf: RangeFit, params: MeasureParams) -> Filled:
    """The mask decides the outline: every mask pixel whose depth is missing or was rejected (flying
    pixels at the outline, spikes, holes) takes the local fit's range where that fit rests on at least
    ``fill_min_support`` x window² kept pixels; beyond its reach (no depth, or a depth that agrees with
    the fill within the put-back tolerance: a thin tip), where its camera ray meets the leaf's quadric
    (``fill.surface_range``), else a quadratic of the range in pixel coordinates
    (``fill.quadratic_range``). Completes ``rf``'s fit, slopes and leverage in place."""
    mask, valid, ext = leaf.mask, leaf.valid, rf.kept
    rng_img, rays, tol, win = rf.range, rf.rays, rf.tol_mm, rf.window
    fit, gx, gy, lev_img = rf.fit, rf.gx, rf.gy, rf.leverage
    # a mask pixel not kept takes the local fit's range only with enough kept pixels around it
    # (a handful of pixels at a window's corner extrapolate wildly)
    weak = mask & ~ext & (rf.support < params.fill_min_support * win * win)
    if weak.any():
        fit[weak] = gx[weak] = gy[weak] = np.nan
    # mask pixels beyond the local fit's reach (depth missing over a wide patch: projector
    # shadow, grazing dropout; or, thin tips, pixels whose own depth agrees with the fill): the
    # leaf's range there from its smooth overall shape, where the pixel's ray meets the quadric
    # of the kept points, else (rays that miss it) from a quadratic in pixel coordinates
    far = mask & ~np.isfinite(fit) & (~valid | ~ext)
    for rule in ("surface", "range"):
        if not far.any():
            break
        if rule == "surface":
            # the denoised ranges of the kept pixels (raw ones, noisy along their rays, tilt the
            # least-squares plane of an obliquely seen leaf)
            q = surface_range(fit, rays, ext, far)
        else:
            # a quadratic extrapolated over more than the known part of the leaf runs away: a
            # plane in pixel coordinates then
            q = quadratic_range(rng_img, ext, far, linear=2 * int(ext.sum()) < int(mask.sum()))
        if q is None:
            continue
        ok_q = np.isfinite(q[0]) & (~valid[far] | (np.abs(rng_img[far] - q[0]) <= tol))
        idx = np.flatnonzero(far)[ok_q]
        fit.flat[idx], gx.flat[idx], gy.flat[idx] = q[0][ok_q], q[1][ok_q], q[2][ok_q]
        lev_img.flat[idx] = _FILL_LEVERAGE
        far &= ~np.isfinite(fit)
    good = ext & np.isfinite(fit)
    d_hat = np.where(good, fit, rng_img)
    # relative noise variance of each point's range: the fit's leverage (1 for a raw range)
    if not good.all():
        lev_img = np.where(ext & ~good, 1.0, lev_img)
    # area pixels: the kept ones plus mask pixels whose depth was missing or rejected (flying
    # pixels, spikes, holes): the mask says leaf there, the surface fit gives the geometry. They
    # count for the extents too.
    interior = mask & ~ext & np.isfinite(fit)
    area_px = ext | interior
    depth_filled = int((area_px & ~valid).sum()) > params.depth_filled_share * int(area_px.sum())
    d_hat = np.where(interior, fit, d_hat)
    no_ray = interior & ~np.isfinite(rays[..., 0])  # missing depth (rejected ones keep their ray)
    if no_ray.any():
        rays = np.where(interior[..., None] & ~np.isfinite(rays), fill_rays(rays, interior), rays)
    return Filled(
        range=d_hat, rays=rays, area=area_px, gx=gx, gy=gy, leverage=lev_img, measured=good & valid,
        depth_filled=depth_filled,
    )  # fmt: skip


def footprints(
    leaf: LeafGrid, rf: RangeFit, filled: Filled, cam: np.ndarray, params: MeasureParams
) -> Surface:
    """The area pixels' points (M, 3) mm on their rays at the filled range, with the surface tangents per
    column / row step from the slopes averaged over ``gradient_window`` (slope noise inflates areas;
    its mean is unbiased) and their footprints pu x pv (M, 3) mm², as the :class:`~.sizes.Surface` the
    sizes are measured on. ``cam`` (3,) mm: the camera centre."""
    area_px, rays, d_hat = filled.area, filled.rays, filled.range
    gwin = max(rf.window, int(params.gradient_window))
    okg = area_px & np.isfinite(filled.gx) & np.isfinite(filled.gy)
    # one box-filter call over the (3, h, w) stack (size 1 on the stack axis: each image filtered
    # exactly as on its own)
    stack = np.zeros((3, *okg.shape))
    stack[0][okg] = 1.0
    stack[1][okg] = filled.gx[okg]
    stack[2][okg] = filled.gy[okg]
    wgt, sgx, sgy = ndimage.uniform_filter(stack, size=(1, gwin, gwin), mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        gx = sgx / wgt
        gy = sgy / wgt
    gx = np.where(area_px & np.isfinite(gx), gx, 0.0)
    gy = np.where(area_px & np.isfinite(gy), gy, 0.0)
    # denoised points, at the area pixels only (NaN elsewhere; nothing reads them there)
    pd_grid = np.full(rays.shape, np.nan)
    r_area = rays[area_px]
    pd_area = cam + d_hat[area_px][:, None] * r_area
    pd_grid[area_px] = pd_area
    centroid = np.ones(pd_area.shape[0]) @ pd_area / pd_area.shape[0]  # BLAS sums (faster than mean(axis=0))
    spacing = cleaning.neighbour_spacing(pd_grid, area_px)
    pu, pv = leaf_size.grid_tangents(rays, d_hat, gx, gy, area_px, at=area_px)
    er, ec = np.nonzero(area_px)
    # the measured points where their own depth was kept (NaN elsewhere): unbiased end positions
    raw = RawPoints(leaf.points.reshape(-1, 3), er * area_px.shape[1] + ec, filled.measured[area_px])
    win = rf.window
    lev = float(np.sqrt(8.0 / (win * (win + 1))))  # the denoised range's noise at an end, per range noise
    return Surface(
        points=pd_area, centroid=centroid, spacing=usable_spacing(spacing), rays=r_area,
        noise_end_mm=rf.sigma_mm * lev, mask_sigma_px=params.mask_sigma_px, pu=pu, pv=pv,
        pixels=Pixels(ec, er), raw=raw, leverage=filled.leverage[area_px], noise_scale_mm=win * spacing,
        footprints=cross3(pu, pv),
    )  # fmt: skip


def natural_plane(surface: Surface, cam: np.ndarray, fitted: PlaneFit | None) -> PlaneFit | None:
    """The leaf's natural reference plane: through ``surface``'s centroid, perpendicular to its
    area-weighted mean surface normal (each footprint oriented towards the camera ``cam`` (3,) mm),
    keeping ``fitted``'s inliers, rms and method where given; ``fitted`` itself where the mean normal is
    undefined."""
    assert surface.footprints is not None
    cr = surface.footprints
    towards = np.einsum("ij,ij->i", cr, cam - surface.points)
    nsum = np.sign(towards) @ cr
    if not (np.isfinite(nsum).all() and np.linalg.norm(nsum) > 0):
        return fitted
    nm = nsum / np.linalg.norm(nsum)
    off = -float(nm @ surface.centroid)
    # inliers / rms of this plane over the cleaned points are computed by measure_leaf
    if fitted is None:
        return PlaneFit(nm, off, np.zeros(0, dtype=bool), NAN, 0, "natural")
    return PlaneFit(nm, off, fitted.inliers, fitted.rms_mm, fitted.n_iterations, fitted.method)


def footprint_areas(surface: Surface, normal: np.ndarray) -> tuple[float, float]:
    """(area, projected area) mm²: the pixel footprints' sum, and that of their projections on the plane
    with unit ``normal`` (3,)."""
    assert surface.footprints is not None
    cr = surface.footprints
    return float(norm3(cr).sum()), float(np.abs(cr @ normal).sum())
