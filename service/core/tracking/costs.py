"""Matching costs of (detection, track) pairs: chi-square-like, with gates (``inf``: not allowed).

* position: the residual to the track's *predicted* position, split into the plant's cylindrical
  directions around its vertical axis (``up``; the axis through ``plant_axis_xy`` or the median leaf
  centroid): radial, tangential, vertical, each with its own sigma. A growing leaflet moves outward and
  up in proportion to its growth, so the prediction is ``centroid + dL * (radial_per_mm * outward +
  up_per_mm * up)`` with ``dL`` the pair's length growth, and the sigmas widen with ``dL``. A cut-off or
  hidden detection's centroid is its visible part's: it gets an extra sigma in proportion to the
  track's length;
* orientation: the sign-less angle between plane normals, and between long axes when both sides know
  one (a cut-off/hidden detection's axis is its visible part's: down-weighted, never gating);
* size: the log length ratio against a size-dependent growth prior (young leaves grow fast, mature
  ones not at all); shrinking is gated unless the detection's size is untrusted (``border``/``occluded``);
* an inactive track pays a reactivation penalty and is gated more widely.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from service.core.tracking.params import TrackingParams
from service.core.tracking.pose import apply_transform
from service.core.tracking.types import LeafDetection, TrackState


def leaf_size(length: float, width: float) -> float:
    """A leaf's size for the size prior (mm): sqrt(length x width), the length when the width is
    unknown, NaN when neither is known."""
    if math.isfinite(length) and math.isfinite(width) and length > 0 and width > 0:
        return math.sqrt(length * width)
    if math.isfinite(length) and length > 0:
        return length
    return math.nan


def unit_rows(a: np.ndarray) -> np.ndarray:
    """The rows of ``a`` (K, 3) scaled to unit length (NaN rows for zero or NaN ones)."""
    nrm = np.linalg.norm(a, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return a / nrm


def expected_log_growth(
    length_mm: np.ndarray, gap: np.ndarray, *, params: TrackingParams | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Size prior: (expected log length ratio, its sigma), each (N,), after ``gap`` (N,) scans for
    leaves of ``length_mm`` (N,) (NaN length: no growth expected, young-leaf sigma)."""
    p = params or TrackingParams()
    L = np.asarray(length_mm, dtype=float).copy()
    g = np.asarray(gap, dtype=float)
    unknown = ~np.isfinite(L)
    L[unknown] = p.size.growth_mid_mm
    total = np.zeros_like(L)
    frac_max = np.zeros_like(L)
    for k in range(int(np.max(g, initial=1))):
        step = p.size.growth_max_log / (
            1.0 + np.exp(np.clip((L - p.size.growth_mid_mm) / p.size.growth_width_mm, -50, 50))
        )
        step = np.where(k < g, step, 0.0)
        frac_max = np.maximum(frac_max, step / p.size.growth_max_log)
        total += step
        L = L * np.exp(step)
    sd = (p.size.sigma_log_size + p.size.sigma_log_size_young * np.minimum(1.0, 3.0 * frac_max)) * np.sqrt(g)
    return total, sd


def plant_axis_point(points: np.ndarray, *, params: TrackingParams | None = None) -> np.ndarray:
    """A point (3,) on the plant's vertical axis: ``params.plant_axis_xy`` when given (z = 0), else
    the coordinate-wise median of the leaf centroids ``points`` (N, 3) mm (leaves spiral around the
    stem, so their median is near it)."""
    p = params or TrackingParams()
    if p.plant_axis_xy is not None:
        return np.array([p.plant_axis_xy[0], p.plant_axis_xy[1], 0.0])
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    return np.median(pts, axis=0) if len(pts) else np.zeros(3)


def cost_matrix(
    tracks: Sequence[TrackState],
    detections: Sequence[LeafDetection],
    *,
    scan_index: int,
    transform: np.ndarray | None = None,
    params: TrackingParams | None = None,
    moved: bool = False,
    shift: np.ndarray | None = None,
    support: np.ndarray | None = None,
) -> np.ndarray:
    """(M detections, N tracks) chi-square-like matching costs after moving the tracks by ``transform``;
    ``inf`` where a gate fails.

    moved : the tracks' positions are already predictions (the droop pass moved them): no growth-motion
    displacement (growth then only widens the position sigmas) and no reactivation penalty.
    shift : (N, 3) mm, an extra displacement per track added to the prediction (the local motion
    consensus of the neighbouring tracks, :func:`~service.core.tracking.matching.local_motion`);
    support : (N,) in [0, 1], how much of that shift is backed by neighbours: the growth part of the
    position sigmas shrinks by ``1 - local_sigma_shrink * support``."""
    return cost_terms(
        tracks, detections, scan_index=scan_index, transform=transform, params=params,
        moved=moved, shift=shift, support=support,
    )[0]  # fmt: skip


def cost_terms(
    tracks: Sequence[TrackState],
    detections: Sequence[LeafDetection],
    *,
    scan_index: int,
    transform: np.ndarray | None = None,
    params: TrackingParams | None = None,
    moved: bool = False,
    shift: np.ndarray | None = None,
    support: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`cost_matrix` plus the position residuals (M, N, 3) mm of every pair against its
    prediction *without* ``shift``, the tracks' positions (N, 3) in the current frame, and the cost
    without the size prior's terms and gate (M, N): position and orientation only."""
    p = params or TrackingParams()
    T = np.eye(4) if transform is None else np.asarray(transform, dtype=float)
    m, n = len(detections), len(tracks)
    if m == 0 or n == 0:
        return np.full((m, n), np.inf), np.full((m, n, 3), np.nan), np.zeros((n, 3)), np.full((m, n), np.inf)
    tc = apply_transform(T, np.array([t.centroid_mm for t in tracks], dtype=float))
    inactive = np.array([t.status == "inactive" for t in tracks])
    # scans since last seen (up to max_gap_scans): the residual cap and the size prior grow with the gap
    gap = np.array([max(1, scan_index - t.last_seen_scan) for t in tracks], dtype=float)[None, :]
    gap = np.minimum(gap, p.position.max_gap_scans)
    maha2, maha2_cost, res, res0 = _position_terms(tracks, detections, tc, p, moved, shift, support)
    gate = np.where(inactive, p.position.reactivate_gate_sigmas, p.position.gate_sigmas)[None, :]
    penalty = 0.0 if moved else np.where(inactive, p.matching.reactivation_penalty, 0.0)[None, :]
    cost = maha2_cost + penalty
    ok = (maha2 <= gate**2) & (np.linalg.norm(res, axis=2) <= p.position.max_residual_mm * np.sqrt(gap))
    normal_cost, axis_cost, orientation_ok = _orientation_terms(tracks, detections, T, p)
    cost = cost + normal_cost
    cost = cost + axis_cost
    ok &= orientation_ok
    geo = np.where(ok, cost, np.inf)
    size_cost, size_ok = _size_terms(tracks, detections, gap, p)
    cost = cost + size_cost
    ok &= size_ok
    cost = np.where(ok, cost, np.inf)
    return cost, res0, tc, geo


def _position_terms(
    tracks: Sequence[TrackState],
    detections: Sequence[LeafDetection],
    tc: np.ndarray,
    p: TrackingParams,
    moved: bool,
    shift: np.ndarray | None,
    support: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(squared Mahalanobis distance of each pair's position residual (M, N) for the gate, the same with
    the cost's sigmas, the residual (M, N, 3) mm with ``shift``, the residual without it), the tracks
    at ``tc`` (N, 3) mm in the current frame."""
    m, n = len(detections), len(tracks)
    dc = np.array([d.centroid_mm for d in detections], dtype=float)
    tl = np.array([t.length_mm for t in tracks], dtype=float)[None, :]
    dl_len = np.array([d.length_mm for d in detections], dtype=float)
    # mm of length growth; for a cut-off/hidden detection its (too small) length is a lower bound
    grow = np.nan_to_num(np.maximum(dl_len[:, None] - tl, 0.0))  # (m, n)
    up, u, tang = _cylinder_directions(tc, dc, p)
    pred = np.broadcast_to(tc[None, :, :], (m, n, 3)).copy()
    pos = p.position
    if pos.growth_motion and not moved:
        # growing leaflets move outward from the stem (and up) roughly in proportion to their growth
        pred = pred + grow[:, :, None] * (
            pos.radial_per_mm * u[None, :, :] + pos.up_per_mm * up[None, None, :]
        )
    if not pos.growth_motion:
        grow = np.zeros_like(grow)
    res0 = dc[:, None, :] - pred  # (m, n, 3)
    res = res0
    gs = grow
    if shift is not None:
        sh = np.nan_to_num(np.asarray(shift, dtype=float).reshape(n, 3))
        res = res0 - sh[None, :, :]
    if support is not None:
        sup = np.clip(np.nan_to_num(np.asarray(support, dtype=float).reshape(n)), 0.0, 1.0)
        gs = grow * (1.0 - p.local.local_sigma_shrink * sup)[None, :]
    r_rad = np.einsum("mnk,nk->mn", res, u)
    r_tan = np.einsum("mnk,nk->mn", res, tang)
    r_up = res @ up
    yv = np.zeros((1, n))
    if pos.unreliable_sigma_per_length > 0:
        # a cut-off/hidden detection's centroid is its visible part's: off by up to half a leaf
        unrel_d = np.array([not d.size_reliable for d in detections])[:, None]
        yv = yv + np.where(unrel_d, np.nan_to_num(pos.unreliable_sigma_per_length * tl) ** 2, 0.0)
    s_rad = np.sqrt(pos.sigma_radial_mm**2 + yv + (pos.growth_sigma_radial * gs) ** 2)
    s_tan = np.sqrt(pos.sigma_tangential_mm**2 + yv + (pos.growth_sigma_tangential * gs) ** 2)
    s_up = np.sqrt(pos.sigma_vertical_mm**2 + yv + (pos.growth_sigma_vertical * gs) ** 2)
    maha2 = (r_rad / s_rad) ** 2 + (r_tan / s_tan) ** 2 + (r_up / s_up) ** 2
    maha2_cost = maha2
    if support is not None and p.local.local_base_shrink > 0:
        # where neighbours explain the common motion, the rest (the leaf's place in its group) is
        # known better: the cost's sigmas shrink by 1 - local_base_shrink x support (not the gate's)
        f = (1.0 - p.local.local_base_shrink * sup)[None, :]
        maha2_cost = maha2 / f**2
    return maha2, maha2_cost, res, res0


def _cylinder_directions(
    tc: np.ndarray, dc: np.ndarray, p: TrackingParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(up (3,), outward (N, 3), tangential (N, 3)): unit directions at the tracks ``tc`` (N, 3) around
    the plant's vertical axis (through ``plant_axis_xy``, or near the detections ``dc``)."""
    up = np.asarray(p.up, dtype=float)
    up = up / np.linalg.norm(up)
    axis = plant_axis_point(dc, params=p)
    rad = tc - axis[None, :]
    rad = rad - (rad @ up)[:, None] * up[None, :]
    rn = np.linalg.norm(rad, axis=1, keepdims=True)
    any_h = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    u = np.where(rn > 1e-6, rad / np.maximum(rn, 1e-6), any_h / np.linalg.norm(any_h))  # (n, 3) outward
    return up, u, np.cross(up[None, :], u)


def _orientation_terms(
    tracks: Sequence[TrackState], detections: Sequence[LeafDetection], T: np.ndarray, p: TrackingParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(normal-angle cost (M, N), long-axis cost (M, N), both gates passed (M, N) bool), the tracks'
    normals and axes turned by ``T`` (4, 4). Unknown normals or axes cost nothing and never gate; a
    cut-off/hidden detection's axis is down-weighted and never gates."""
    o = p.orientation
    tn = unit_rows(np.array([t.normal for t in tracks], dtype=float) @ T[:3, :3].T)
    dn = unit_rows(np.array([d.normal for d in detections], dtype=float))
    cosang = np.abs(dn @ tn.T)  # normals are sign-less
    ang = np.degrees(np.arccos(np.clip(cosang, 0.0, 1.0)))
    ang_ok = np.isfinite(ang)
    normal_cost = np.where(ang_ok, (np.nan_to_num(ang) / o.sigma_angle_deg) ** 2, 0.0)
    ok = ~ang_ok | (ang <= o.gate_angle_deg)
    ta = unit_rows(np.array([t.axis for t in tracks], dtype=float) @ T[:3, :3].T)
    da = unit_rows(np.array([d.axis for d in detections], dtype=float))
    with np.errstate(invalid="ignore"):
        aang = np.degrees(np.arccos(np.clip(np.abs(da @ ta.T), 0.0, 1.0)))
    aok = np.isfinite(aang)
    rel_d = np.array([d.size_reliable for d in detections])[:, None]
    aw = np.where(rel_d, 1.0, o.axis_unreliable_weight)
    axis_cost = np.where(aok, aw * (np.nan_to_num(aang) / o.sigma_axis_deg) ** 2, 0.0)
    ok &= ~(aok & rel_d) | (aang <= o.gate_axis_deg)
    return normal_cost, axis_cost, ok


def _size_terms(
    tracks: Sequence[TrackState], detections: Sequence[LeafDetection], gap: np.ndarray, p: TrackingParams
) -> tuple[np.ndarray, np.ndarray]:
    """(size cost (M, N), size gates passed (M, N) bool): each pair's log size ratio against the size
    prior of the track's length after ``gap`` (1, N) scans. A cut-off/hidden size may look smaller
    (no cost, no gate) but not larger."""
    tl = np.array([t.length_mm for t in tracks], dtype=float)
    ts = np.array([leaf_size(t.length_mm, t.width_mm) for t in tracks])[None, :]
    ds = np.array([leaf_size(d.length_mm, d.width_mm) for d in detections])[:, None]
    reliable = np.array([d.size_reliable for d in detections])[:, None]
    exp_lr, sd_lr = expected_log_growth(tl, gap[0], params=p)
    with np.errstate(invalid="ignore", divide="ignore"):
        lr = np.log(ds / ts)
    lr_ok = np.isfinite(lr)
    dev = np.nan_to_num(lr) - exp_lr[None, :]
    dev = np.where(reliable, dev, np.maximum(dev, 0.0))
    size_cost = np.where(lr_ok, (dev / sd_lr[None, :]) ** 2, 0.0)
    lo, hi = math.log(p.size.min_size_ratio), math.log(p.size.max_size_ratio) + math.log(2.0) * (gap - 1)
    return size_cost, ~lr_ok | (((lr >= lo) | ~reliable) & (lr <= hi))
