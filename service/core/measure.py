"""Per-leaf and per-scan measurement: mask -> 3D points -> clean -> plane -> project -> sizes.

One leaf (``measure_leaf``), after Xing et al. ("Look how they have grown"):

1. Points of the mask, NaN (missing) pixels dropped; on organized scans the mask border is eroded by
   ``erosion_px`` for the plane fit and the cleaning (border pixels carry mixed depths and mask errors).
2. Cleaning (``cleaning``): depth-jump graph on the pixel grid (kNN statistics + radius graph for
   unorganized points); the main connected part is kept.
3. Plane: the method's ``PlaneFitter`` on at most ``max_fit_points`` cleaned points, its normal towards
   the camera. Method "leafgrow" on organized scans projects instead on the leaf's natural reference
   plane, perpendicular to the area-weighted mean surface normal (the fitter is then only its fallback):
   for a narrow leaf bent more than it is wide (maize) a least-squares plane turns into the bending plane
   and swaps depth into width; the mean-normal plane does not.
4. Along-ray denoising (organized): a local linear range fit in a ``denoise_window`` window moves each
   point along its camera ray. Eroded border pixels whose range agrees with the interior's wider fit are
   put back (``ring_grow_iterations`` passes, so thin tips grow back); flying pixels are not.
5. Filling (organized): the mask decides the outline. Every mask pixel whose depth is missing or was
   rejected counts for the areas and extents at the local fit's range, where that fit rests on enough kept
   pixels (``fill_min_support``); beyond its reach, where its camera ray meets the leaf's quadric surface
   (``_surface_range``), else a quadratic of the range in pixel coordinates (``_quadratic_range``).
6. Sizes (``leaf_size``): length / width = extents along / across the projection's main axis (organized:
   each end from its ``end_pixels`` outermost pixels plus the expected sub-pixel gap to the outline;
   unorganized: + half a point spacing), surface length along the midrib (never below the length), areas
   from pixel footprints with slopes averaged over ``gradient_window`` pixels.

Quality: ``inlier_ratio`` = share of the cleaned points within ``threshold_mm`` of the final plane,
``rms_mm`` their RMS distance to it; flags in ``types.LEAF_FLAGS``. ``length_sigma_mm`` /
``width_sigma_mm``: 1 sigma of the extent, sqrt(2 x per-end variance), each end combining pixel
quantization (step / sqrt(12), step = one pixel's in-plane size along the axis there), outline placement
(``mask_sigma_px`` x step) and the residual depth noise moved into the plane (sigma_range x
sqrt(8 / (w (w + 1))) x sin(view angle); unorganized: the plane rms). It does not cover occlusion,
truncation or an end placed by the fill ('end_filled'). Degenerate input gives NaNs with
'too_few_points' or 'fit_failed', never an exception.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from functools import partial
from typing import Any

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from service.core import cleaning, leaf_size
from service.core.camera_estimate import scan_camera_center
from service.core.masks import dilate_square, erode, extract_leaf, leaf_regions
from service.core.plane import PlaneFit, PlaneFitter, degenerate_points, fit_leaf_plane, fit_plane_pca
from service.core.types import PIPELINE_VERSION, LeafMeasurement, ScanCloud, ScanMeasurement


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays: the same products and differences as ``np.cross``
    (bit-identical), without its generic axis handling and temporaries."""
    out = np.empty_like(a)
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    np.subtract(a1 * b2, a2 * b1, out=out[:, 0])
    np.subtract(a2 * b0, a0 * b2, out=out[:, 1])
    np.subtract(a0 * b1, a1 * b0, out=out[:, 2])
    return out


def _norm3(a: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis of (..., 3) (einsum: faster than np.linalg.norm here)."""
    return np.sqrt(np.einsum("...k,...k->...", a, a))


NAN = float("nan")
# relative range variance of mask pixels filled from the leaf-wide quadratic (no own depth): they count
# in the midrib profile like a one-sided window's fit
_FILL_LEVERAGE = 0.05
# _surface_range extrapolates the quadric only when it explains the kept points better than their plane
# by at least this F statistic (5 and n - 6 degrees of freedom): noise alone is not bent on into a tip
_QUADRIC_F = 10.0
# ... and only when the (denoised) kept points lie within this RMS of their quadric: a single smooth leaf's
# do, a mask over two leaves' does not, and extending its surface would throw its pixels without depth far
# out. Leaves wavier than a quadric keep the range rule (docs/decisions/0004-surface-fill.md)
_SURFACE_MAX_RMS_MM = 0.5


@dataclass(frozen=True)
class MeasureParams:
    erosion_px: float = 2.0  # mask border erosion before fitting (pixels, Euclidean)
    threshold_mm: float = 2.0  # plane inlier threshold
    min_points: int = 50  # fewer valid points -> 'too_few_points'
    jump_factor: float = 4.0  # grid cleaning: edge cut when > jump_factor x median neighbour distance
    min_jump_mm: float = 3.0  # ... but never below this
    min_component_fraction: float = 0.2  # keep components >= this fraction of the largest
    outlier_k: int = 8  # unorganized: kNN statistical outlier removal
    outlier_std_ratio: float = 2.5
    cluster_radius_factor: float = 3.0  # unorganized: radius graph = factor x median NN distance
    denoise_window: int = 13  # along-ray local linear range fit (organized only), pixels
    gradient_window: int = 21  # window of the slope fit used for pixel footprints (areas, pads)
    ring_grow_iterations: int = 3  # passes putting consistent eroded border pixels back (thin tips grow)
    ring_accept_sigma: float = 4.0  # eroded border pixels put back when within this many sigma
    max_fit_points: int = 5000
    mask_sigma_px: float = 1.5  # outline uncertainty per end, pixels (mask placement, sub-pixel tips)
    low_inlier_ratio: float = 0.5
    occlusion_ring_px: int = 2
    occlusion_margin_mm: float = 10.0
    occlusion_flying_mm: float = 6.0  # own pixels this much farther than a 3x3 neighbour: no range reference
    # flag "soft_end" when at an end of the mask's long image axis (its outermost soft_end_zone) at least
    # soft_end_share of the outline ring continues the leaf's surface (range within soft_end_mm): the mask
    # stops inside a surface, not at a depth edge, so where the leaf ends is the detector's guess (0: off)
    soft_end_share: float = 0.3
    soft_end_mm: float = 5.0
    soft_end_zone: float = 0.08
    max_iterations: int = 1000
    confidence: float = 0.999
    plant_height: bool = True
    # mask pixels whose depth is missing or was rejected (flying pixels at the outline, spikes, holes)
    # count for the areas and extents at the local fit's range, wherever that fit has at least
    # fill_min_support x window^2 kept pixels (the rest: from the leaf's overall shape, _surface_range)
    fill_min_support: float = 0.1
    # flag "depth_filled" when more than this share of the leaf's area pixels had no measured depth (their
    # geometry comes from the fitted surface, not from the camera)
    depth_filled_share: float = 0.5
    # flag "end_filled" when, at either end of the length, fewer than end_measured_min of the points in
    # the outer end_window share of the length have their own measured depth: that end is placed by the
    # fill (a leaf seen nearly edge-on, a tip in a dropout), and its length is then usually short
    end_window: float = 0.15
    end_measured_min: float = 0.2
    # organized: each end of the length and width from its end_pixels outermost pixels (noise-averaged,
    # plus the expected sub-pixel gap to the true outline, leaf_size.end_position)
    end_pixels: int = 12

    def __post_init__(self) -> None:
        if self.end_pixels < 1:
            raise ValueError(f"end_pixels must be at least 1, not {self.end_pixels!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def core_fitters(params: MeasureParams | None = None) -> dict[str, PlaneFitter]:
    """The core's own fitters: 'leafgrow' (MSAC + adaptive LS) and 'pca' (least squares)."""
    p = params or MeasureParams()
    return {
        "leafgrow": partial(fit_leaf_plane, max_iterations=p.max_iterations, confidence=p.confidence),
        "pca": fit_plane_pca,
    }


def _nan_leaf(
    label: int, n: int, flags: Sequence[str], centroid: np.ndarray | None = None
) -> LeafMeasurement:
    c = tuple(float(x) for x in centroid) if centroid is not None else (NAN, NAN, NAN)
    return LeafMeasurement(
        label=int(label), length_mm=NAN, width_mm=NAN, surface_length_mm=NAN, area_mm2=NAN,
        projected_area_mm2=NAN, centroid_mm=c, normal=(NAN, NAN, NAN),  # type: ignore[arg-type]
        n_points=int(n), inlier_ratio=NAN, rms_mm=NAN, length_sigma_mm=NAN, width_sigma_mm=NAN,
        flags=tuple(dict.fromkeys(flags)),
    )  # fmt: skip


@dataclass
class _Extent:
    length: float
    width: float
    s: np.ndarray
    t: np.ndarray
    h: np.ndarray
    s_lo: float
    s_hi: float
    step_len: float
    step_wid: float
    axis3: np.ndarray  # (3,) unit vector along the length, in the cloud's frame


@dataclass(frozen=True)
class _Pixels:
    """Pixel positions of the extent's points, looked up on demand: ``at(idx)`` (K, 2) (col, row)."""

    col: np.ndarray  # (N,) int
    row: np.ndarray  # (N,) int

    def at(self, idx: np.ndarray) -> np.ndarray:
        return np.stack([self.col[idx], self.row[idx]], axis=1).astype(np.float64)


@dataclass(frozen=True)
class _RawPoints:
    """The measured (not denoised) points of the extent's points, looked up on demand: ``at(idx)`` (K, 3),
    NaN where a point's own depth was not kept."""

    grid: np.ndarray  # (h * w, 3) the measured points of the crop
    flat: np.ndarray  # (N,) each extent point's flat pixel index
    kept: np.ndarray  # (N,) bool: its own depth was kept

    def at(self, idx: np.ndarray) -> np.ndarray:
        return np.where(self.kept[idx][:, None], self.grid[self.flat[idx]], np.nan)


def _median_small(v: np.ndarray) -> float:
    """np.median of a short 1D array (its value, without the generic overhead)."""
    v = np.sort(v)
    m = v.size // 2
    return float(v[m]) if v.size % 2 else float(0.5 * (v[m - 1] + v[m]))


def _extent(
    pts: np.ndarray,
    plane: PlaneFit,
    *,
    spacing: float,
    pu: np.ndarray | None,
    pv: np.ndarray | None,
    pix: _Pixels | None = None,
    pts_raw: _RawPoints | None = None,
    end_pixels: int,
) -> _Extent:
    """Length/width extents of ``pts`` (N, 3) on ``plane``. Organized scans (``pu``, ``pv`` (N, 3) tangents
    per column / row step): the pixel steps at the ends; with ``pix`` (the points' pixels) and more than
    2 x 3 x ``end_pixels`` points each end comes from ``leaf_size.end_position`` over its ``end_pixels``
    outermost pixels (``pts_raw``: the measured points), else outermost point + half a step."""
    uv, h, basis = leaf_size.project_on_plane(pts, plane.normal, plane.offset_mm)
    centre, (main, perp) = leaf_size.main_axes(uv)
    q = uv - centre
    s = q @ main
    t = q @ perp
    axis3, perp3 = main @ basis, perp @ basis
    k = min(5, s.size)
    m = max(3 * end_pixels, k)
    use_ends = pix is not None and pu is not None and pv is not None and s.size > 2 * m
    # the m outermost points at each end (sorted outwards), as candidates of both rules
    if s.size > 2 * m:
        cands = [
            np.argpartition(s, m - 1)[:m], np.argpartition(s, s.size - m)[-m:],
            np.argpartition(t, m - 1)[:m], np.argpartition(t, t.size - m)[-m:],
        ]  # fmt: skip
    else:
        o_s, o_t = np.argsort(s), np.argsort(t)
        cands = [o_s[:m], o_s[-m:], o_t[:m], o_t[-m:]]
    if pu is not None and pv is not None:
        # the k outermost at each end (their median step is order-free)
        outer = []
        for cand, coord, hi in zip(cands, (s, s, t, t), (False, True, False, True), strict=True):
            o = (
                np.argpartition(coord[cand], k - 1)[:k]
                if not hi
                else np.argpartition(coord[cand], cand.size - k)[-k:]
            )
            outer.append(cand[o])
        steps = _end_steps4(axis3, perp3, pu, pv, outer)
        pads = [0.5 * x if np.isfinite(x) else 0.5 * spacing for x in steps]
    else:
        pads = [0.5 * spacing] * 4
    s_lo, s_hi = float(s.min()) - pads[0], float(s.max()) + pads[1]
    t_lo, t_hi = float(t.min()) - pads[2], float(t.max()) + pads[3]
    if use_ends:
        assert pix is not None and pu is not None and pv is not None
        ends = []
        for cand, coord, dir3, dirp, hi in zip(
            cands, (s, s, t, t), (axis3, axis3, perp3, perp3), (main, main, perp, perp), (False, True, False, True),
            strict=True,
        ):  # fmt: skip
            # in-plane change per column / row step near this end (median over the candidates)
            grad = np.array([_median_small(pu[cand] @ dir3), _median_small(pv[cand] @ dir3)])
            raw = None if pts_raw is None else (pts_raw.at(cand) @ basis.T - centre) @ dirp
            ends.append(
                leaf_size.end_position(coord[cand], grad, pix.at(cand), hi=hi, k=end_pixels, s_raw=raw)
            )
        if np.isfinite(ends[0]) and np.isfinite(ends[1]):
            s_lo, s_hi = ends[0], ends[1]
        if np.isfinite(ends[2]) and np.isfinite(ends[3]):
            t_lo, t_hi = ends[2], ends[3]
    return _Extent(
        length=s_hi - s_lo, width=t_hi - t_lo, s=s, t=t, h=h, s_lo=s_lo, s_hi=s_hi,
        step_len=pads[0] + pads[1], step_wid=pads[2] + pads[3], axis3=axis3,
    )  # fmt: skip


def _end_filled(ex: _Extent, measured: np.ndarray, params: MeasureParams) -> bool:
    """Whether an end of the length ``ex`` lies where the camera measured almost no depth: fewer than
    ``params.end_measured_min`` of the points within the outer ``params.end_window`` of the length at
    that end have their own depth (``measured`` (N,) bool, per point of ``ex``)."""
    reach = params.end_window * (ex.s_hi - ex.s_lo)
    for at_end in (ex.s <= ex.s_lo + reach, ex.s >= ex.s_hi - reach):
        n = int(at_end.sum())
        if n and int(measured[at_end].sum()) < params.end_measured_min * n:
            return True
    return False


def _end_steps4(
    axis3: np.ndarray, perp3: np.ndarray, pu: np.ndarray, pv: np.ndarray, idx: list[np.ndarray]
) -> list[float]:
    """``_end_steps`` of the four ends at once: the median in-plane pixel step along the axis at the pixels
    idx[0], idx[1] (the length's ends) and perpendicular at idx[2], idx[3] (the width's), with the 2 x 2
    inverses in closed form: the image direction g = J^-1 e has length |column of adj(J)| / |det J|."""
    sizes = [i.size for i in idx]
    ii = np.concatenate(idx)
    a, b = pu[ii] @ axis3, pv[ii] @ axis3  # J = [[a, b], [c, d]]: rows along / across, columns per col / row
    c, d = pu[ii] @ perp3, pv[ii] @ perp3
    det = np.abs(a * d - b * c)
    along = np.repeat([True, True, False, False], sizes)
    ng = np.where(along, np.hypot(d, c), np.hypot(b, a))  # |adj(J) e|
    with np.errstate(divide="ignore", invalid="ignore"):
        step = np.where((det > 0) & (ng > 0), det / ng, NAN)
    out = []
    for part in np.split(step, np.cumsum(sizes)[:-1]):
        fin = part[np.isfinite(part)]
        out.append(_median_small(fin) if fin.size else NAN)
    return out


def _quadratic_range(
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


def _surface_range(
    rng_img: np.ndarray, rays: np.ndarray, known: np.ndarray, at: np.ndarray, min_known: int = 30
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Range (and its column / row slopes) at the ``at`` pixels (K,) where their camera rays meet the
    leaf's surface fitted to the ``known`` pixels' points: a quadratic height h(s, t) over the points'
    least-squares plane (s, t in it), or that plane itself where the curvature is within the noise
    (F test). ``rng_img`` (h, w) ranges and ``rays`` (h, w, 3) unit rays from the camera centre (NaN
    where unknown). NaN where a ray misses the surface (grazing, or beyond the fold of the quadric);
    None with fewer than ``min_known`` known points.

    Why the surface before a quadratic of the RANGE in pixel coordinates (``_quadratic_range``, the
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
    ray_b = _fill_rays(rays, in_box)[box]  # the same affine ray model as the area pixels get later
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


def _fill_rays(rays: np.ndarray, where: np.ndarray) -> np.ndarray:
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


def _oriented(plane: PlaneFit, centre: np.ndarray, cam: np.ndarray) -> PlaneFit:
    if plane.normal @ (cam - centre) < 0:
        return PlaneFit(
            -plane.normal, -plane.offset_mm, plane.inliers, plane.rms_mm, plane.n_iterations, plane.method
        )
    return plane


def measure_leaf(
    points: np.ndarray,
    *,
    fitter: PlaneFitter,
    params: MeasureParams,
    rng: np.random.Generator,
    length_fitter: PlaneFitter | None = None,
    width_fitter: PlaneFitter | None = None,
    pixels: np.ndarray | None = None,
    camera_center: np.ndarray | None = None,
    label: int = 0,
    flags: Sequence[str] = (),
    refine_plane: bool = False,
) -> LeafMeasurement:
    """Measure one leaf.

    points : (N, 3) float, mm, may contain NaN rows (missing pixels).
    pixels : (N, 2) int (row, col) image coordinates of the points, for organized scans (enables border
        erosion, grid cleaning, along-ray denoising and pixel-footprint areas); None for unorganized.
    camera_center : (3,) mm, the camera centre in the cloud's frame (default: the origin).
    fitter gives the plane for width/area/normal; ``length_fitter`` / ``width_fitter`` optionally give
    other planes for the length and the width (method "paper").
    refine_plane : organized scans only: replace the main plane's normal by the leaf's area-weighted mean
        surface normal (the "natural reference plane", method leafgrow; see module docstring).
    """
    flags = list(flags)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cam = np.zeros(3) if camera_center is None else np.asarray(camera_center, dtype=np.float64)
    finite = np.isfinite(pts[:, 0] + pts[:, 1] + pts[:, 2])
    n_valid = int(finite.sum())
    min_pts = max(3, int(params.min_points))
    if n_valid < min_pts:
        return _nan_leaf(label, n_valid, [*flags, "too_few_points"])
    organized = pixels is not None and len(pixels) == len(pts)
    pu = pv = pix_ext = var_ext = pts_raw = None
    noise_scale: float | None = None
    if organized:
        assert pixels is not None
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
        eroded = erode(mask, params.erosion_px)
        core = eroded & valid
        if core.sum() < min_pts:
            core = valid
        keep = cleaning.clean_grid(
            grid, core, jump_factor=params.jump_factor, min_jump_mm=params.min_jump_mm,
            min_fraction=params.min_component_fraction,
        )  # fmt: skip
        core_pts = grid[keep]
    else:
        pts_f = pts[finite]
        keep_f = cleaning.clean_points(
            pts_f, k=params.outlier_k, std_ratio=params.outlier_std_ratio,
            radius_factor=params.cluster_radius_factor, min_fraction=params.min_component_fraction,
        )  # fmt: skip
        core_pts = pts_f[keep_f]
    n_core = int(core_pts.shape[0])
    if n_core < min_pts:
        return _nan_leaf(label, n_core, [*flags, "too_few_points"])
    subset: list[np.ndarray] = []

    def fit_points() -> np.ndarray:
        # at most max_fit_points of the cleaned points, drawn on first use (the natural plane needs none)
        if not subset:
            big = n_core > params.max_fit_points
            subset.append(
                core_pts[rng.choice(n_core, size=params.max_fit_points, replace=False)] if big else core_pts
            )
        return subset[0]

    centre = np.ones(n_core) @ core_pts / n_core  # BLAS sums (faster than mean(axis=0))
    # Natural reference plane (organized, refine_plane, one plane): the main plane is the mean-surface-
    # normal plane, which does not depend on the fitted one, so the fitter runs only as its fallback
    # (when the mean normal is undefined). The points must still span a plane, as the fitter requires.
    lazy_main = organized and refine_plane and length_fitter is None and width_fitter is None
    if lazy_main and degenerate_points(core_pts):
        return _nan_leaf(label, n_core, [*flags, "fit_failed"], centroid=centre)

    def fitted(f: PlaneFitter) -> PlaneFit | None:
        res = f(fit_points(), threshold_mm=params.threshold_mm, rng=rng)
        if not res or not isinstance(res, PlaneFit) or not np.isfinite(res.normal).all():
            return None
        return _oriented(res, centre, cam)

    planes: dict[str, PlaneFit] = {}
    for key, f in (("main", fitter), ("length", length_fitter), ("width", width_fitter)):
        if f is None or (key == "main" and lazy_main):
            continue
        fit_k = fitted(f)
        if fit_k is None:
            return _nan_leaf(label, n_core, [*flags, "fit_failed"], centroid=centre)
        planes[key] = fit_k
    main: PlaneFit | None = planes.get("main")

    if organized:
        diff = grid - cam
        rng_img = _norm3(diff)
        rays = diff / rng_img[..., None]
        win = int(params.denoise_window)
        # put eroded border pixels back where their range agrees with the local surface of the kept
        # ones; the window reaches 4 x erosion px (a tip loses erosion / sin(half tip angle) pixels)
        reach = max(win, int(2 * np.ceil(4 * params.erosion_px) + 1))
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
        lev_img = np.empty(rng_img.shape)
        fit, gx, gy, support = cleaning.local_range_fit(
            rng_img, ext, window=win, where=mask, out_leverage=lev_img
        )
        # a mask pixel not kept takes the local fit's range only with enough kept pixels around it
        # (a handful of pixels at a window's corner extrapolate wildly)
        weak = mask & ~ext & (support < params.fill_min_support * win * win)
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
                q = _surface_range(fit, rays, ext, far)
            else:
                # a quadratic extrapolated over more than the known part of the leaf runs away: a
                # plane in pixel coordinates then
                q = _quadratic_range(rng_img, ext, far, linear=2 * int(ext.sum()) < int(mask.sum()))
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
        if int((area_px & ~valid).sum()) > params.depth_filled_share * int(area_px.sum()):
            flags.append("depth_filled")
        ext = area_px
        d_hat = np.where(interior, fit, d_hat)
        no_ray = interior & ~np.isfinite(rays[..., 0])  # missing depth (rejected ones keep their ray)
        if no_ray.any():
            rays = np.where(interior[..., None] & ~np.isfinite(rays), _fill_rays(rays, interior), rays)
        # surface slopes for the footprints: the local slopes averaged over a wider window (slope noise
        # inflates areas; its mean is unbiased)
        gwin = max(win, int(params.gradient_window))
        okg = area_px & np.isfinite(gx) & np.isfinite(gy)
        # one box-filter call over the (3, h, w) stack (size 1 on the stack axis: each image filtered
        # exactly as on its own)
        stack = np.zeros((3, *okg.shape))
        stack[0][okg] = 1.0
        stack[1][okg] = gx[okg]
        stack[2][okg] = gy[okg]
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
        ext_pts = pd_area  # the extents use every area pixel
        c_ext = np.ones(ext_pts.shape[0]) @ ext_pts / ext_pts.shape[0]  # BLAS sums (faster than mean(axis=0))
        spacing = cleaning.neighbour_spacing(pd_grid, ext)
        pu_a, pv_a = leaf_size.grid_tangents(rays, d_hat, gx, gy, area_px, at=area_px)
        pu, pv = pu_a, pv_a
        er, ec = np.nonzero(ext)
        pix_ext = _Pixels(ec, er)
        var_ext = lev_img[ext]
        # the measured points where their own depth was kept (NaN elsewhere): unbiased end positions
        pts_raw = _RawPoints(grid.reshape(-1, 3), er * ww + ec, (good & valid)[ext])
        noise_scale = win * spacing
        cr = _cross3(pu_a, pv_a)
        if refine_plane:
            # natural reference plane: perpendicular to the area-weighted mean surface normal
            towards = np.einsum("ij,ij->i", cr, cam - pd_area)
            nsum = np.sign(towards) @ cr
            if np.isfinite(nsum).all() and np.linalg.norm(nsum) > 0:
                nm = nsum / np.linalg.norm(nsum)
                off = -float(nm @ c_ext)
                # inliers / rms of this plane over the cleaned points are computed below (dist)
                if main is None:
                    main = PlaneFit(nm, off, np.zeros(0, dtype=bool), NAN, 0, "natural")
                else:
                    main = PlaneFit(nm, off, main.inliers, main.rms_mm, main.n_iterations, main.method)
        if main is None:  # mean normal undefined: the fitted plane after all
            main = fitted(fitter)
            if main is None:
                return _nan_leaf(label, n_core, [*flags, "fit_failed"], centroid=centre)
        area = float(_norm3(cr).sum())
        proj_area = float(np.abs(cr @ main.normal).sum())
        r_ext = r_area
        lev = float(np.sqrt(8.0 / (win * (win + 1))))
        noise_end = sigma_r * lev
        mask_sigma = params.mask_sigma_px
    else:
        assert main is not None  # fitted above: the natural plane is for organized scans only
        ext_pts = core_pts
        c_ext = ext_pts.mean(axis=0)
        d1, _ = cKDTree(ext_pts).query(ext_pts, k=2)
        spacing = float(np.median(d1[:, 1]))
        r_ext = ext_pts - cam
        r_ext = r_ext / np.linalg.norm(r_ext, axis=1, keepdims=True)
        noise_end = main.rms_mm
        mask_sigma = 0.0
    if not np.isfinite(spacing) or spacing <= 0:
        spacing = 1.0
    dist = core_pts @ main.normal + main.offset_mm
    inlier_ratio = float(np.mean(np.abs(dist) <= params.threshold_mm))
    rms = float(np.sqrt(np.mean(dist**2)))
    if inlier_ratio < params.low_inlier_ratio:
        flags.append("low_inliers")
    extent = partial(
        _extent,
        ext_pts,
        spacing=spacing,
        pu=pu,
        pv=pv,
        pix=pix_ext,
        pts_raw=pts_raw,
        end_pixels=params.end_pixels,
    )
    ex_main = extent(main)
    ex_len = extent(planes["length"]) if "length" in planes else ex_main
    ex_wid = extent(planes["width"]) if "width" in planes else ex_main
    if pts_raw is not None and _end_filled(ex_len, pts_raw.kept, params):
        flags.append("end_filled")
    if not organized:
        uv, h_pl, _ = leaf_size.project_on_plane(ext_pts, main.normal, main.offset_mm)
        hs = leaf_size.smooth_heights(uv, h_pl)
        lifted = ext_pts + (hs - h_pl)[:, None] * main.normal  # noise normal to the plane removed
        area, proj_area = leaf_size.delaunay_area(uv, lifted, spacing=spacing)
    surf = leaf_size.surface_length(
        ex_len.s, ex_len.t, ex_len.h, ex_len.s_lo, ex_len.s_hi, spacing=spacing, var=var_ext,
        noise_scale_mm=noise_scale,
    )  # fmt: skip
    cos_v = np.clip(np.abs(r_ext @ main.normal), 0.0, 1.0)
    sin_v = float(np.median(np.sqrt(1.0 - cos_v**2)))
    noise_in_plane = noise_end * sin_v

    def sigma(step_pair: float) -> float:
        step = step_pair  # two half-steps = one pixel step per end on average
        per_end = step**2 / 12.0 + (mask_sigma * step) ** 2 + noise_in_plane**2
        return float(np.sqrt(2.0 * per_end))

    return LeafMeasurement(
        label=int(label),
        length_mm=float(ex_len.length),
        width_mm=float(ex_wid.width),
        surface_length_mm=float(max(surf, ex_len.length)) if np.isfinite(surf) else NAN,
        area_mm2=float(area),
        projected_area_mm2=float(proj_area),
        centroid_mm=tuple(float(x) for x in c_ext),  # type: ignore[arg-type]
        normal=tuple(float(x) for x in main.normal),  # type: ignore[arg-type]
        n_points=n_core,
        inlier_ratio=inlier_ratio,
        rms_mm=rms,
        length_sigma_mm=sigma(ex_len.step_len),
        width_sigma_mm=sigma(ex_wid.step_wid),
        flags=tuple(dict.fromkeys(flags)),
        axis=tuple(float(x) for x in ex_len.axis3 / max(float(np.linalg.norm(ex_len.axis3)), 1e-12)),  # type: ignore[arg-type]
    )


def _resolve(
    method: str, fitters: Mapping[str, PlaneFitter]
) -> tuple[PlaneFitter, PlaneFitter | None, PlaneFitter | None]:
    if method == "paper":
        missing = [k for k in ("pyransac3d", "open3d") if k not in fitters]
        if missing:
            raise ValueError(
                f"method 'paper' needs fitters {missing} (pass service.adapters.fitters.get_fitters())"
            )
        return fitters["pyransac3d"], None, fitters["open3d"]
    if method not in fitters:
        raise ValueError(f"unknown method {method!r}; available: {sorted(fitters)} (+ 'paper' with adapters)")
    return fitters[method], None, None


def measure_scan(
    cloud: ScanCloud,
    labels: np.ndarray,
    *,
    method: str = "leafgrow",
    fitters: Mapping[str, PlaneFitter] | None = None,
    params: MeasureParams | None = None,
    seed: int = 0,
    camera_center_mm: np.ndarray | None = None,
) -> ScanMeasurement:
    """Measure every labelled leaf of an organized scan.

    labels : (H, W) int, 0 = background, one value per leaf (same size as ``cloud``).
    camera_center_mm : (3,) float, mm, the camera centre in the cloud's frame; None =
        :func:`scan_camera_center` (callers that need it too compute it once and pass it).
    fitters : name -> PlaneFitter; None = the core's ('leafgrow', 'pca'). Each leaf gets its own
        generator ``default_rng([seed, label])``, so results do not depend on leaf order.
    """
    params = params or MeasureParams()
    fitters = dict(fitters) if fitters is not None else core_fitters(params)
    main, length_f, width_f = _resolve(method, fitters)
    labels = np.asarray(labels)
    if labels.shape != (cloud.height, cloud.width):
        raise ValueError(
            f"labels are {labels.shape[1]}x{labels.shape[0]} but the cloud is {cloud.width}x{cloud.height}"
        )
    # the pose, else the origin, else the pixel grid's pinhole centre
    cam = scan_camera_center(cloud) if camera_center_mm is None else np.asarray(camera_center_mm, np.float64)
    leaves = []
    for lab, box in leaf_regions(labels):
        lp = extract_leaf(
            cloud.xyz, labels, lab, box, camera_center=cam, ring_px=params.occlusion_ring_px,
            margin_mm=params.occlusion_margin_mm, flying_mm=params.occlusion_flying_mm,
            soft_end_share=params.soft_end_share, soft_end_mm=params.soft_end_mm, soft_end_zone=params.soft_end_zone,
        )  # fmt: skip
        leaves.append(
            measure_leaf(
                lp.points,
                fitter=main,
                params=params,
                rng=np.random.default_rng([seed, lab]),
                length_fitter=length_f,
                width_fitter=width_f,
                pixels=lp.pixels,
                camera_center=cam,
                label=lab,
                flags=lp.flags,
                refine_plane=method == "leafgrow",
            )  # fmt: skip
        )
    height = NAN
    if params.plant_height:
        from service.core.height import plant_height

        # without any leaf mask (a depth-only scan) the plant is what stands above the support plane
        leaf_mask = labels > 0
        height = plant_height(
            cloud, leaf_mask if leaf_mask.any() else None, rng=np.random.default_rng([seed, 1 << 30])
        )
    record = {**params.to_dict(), "method": method, "seed": int(seed), "fitters": sorted(fitters)}
    return ScanMeasurement(
        leaves=tuple(leaves),
        plant_height_mm=float(height),
        method=method,
        version=PIPELINE_VERSION,
        params=record,
    )
