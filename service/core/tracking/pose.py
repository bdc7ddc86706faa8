"""Rigid pose correction: the previous->current scan motion from leaf centroids, without correspondences.

The robot's pose jitters between scans (a small rigid motion) while the plant grows (leaves move a few
mm outward and up, and get larger), so the motion is estimated robustly: hypotheses are the identity,
the pure translation implied by every size-compatible (track, detection) pair within ``max_shift_mm``,
and RANSAC rigid motions from 3 such pairs (Kabsch); each is scored with a truncated quadratic (MSAC)
on the nearest-neighbour distances of the moved track centroids; the best is refined by a few rounds
of one-to-one assignment plus Huber-weighted Kabsch (translation only when the paired centroids are
nearly collinear or the rotation is implausibly large). The identity is kept unless the estimate
explains clearly more: growth is not pose jitter.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linear_sum_assignment

from service.core.tracking.params import TrackingParams
from service.core.tracking.types import BIG


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of the rotation matrix ``R`` (3, 3) in degrees."""
    c = (float(np.trace(R)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def weighted_kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transform (4, 4) with dst ~ R @ src + t for paired points (K, 3), weights (K,)."""
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    w = np.ones(len(src)) if w is None else np.asarray(w, dtype=float)
    w = w / max(float(w.sum()), 1e-12)
    cs = w @ src
    cd = w @ dst
    H = (src - cs).T @ ((dst - cd) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    D = np.diag([1.0, 1.0, d])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T


def apply_transform(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Points ``p`` (..., 3) moved by the rigid transform ``T`` (4, 4)."""
    return np.asarray(p, dtype=float) @ T[:3, :3].T + T[:3, 3]


def _translation(t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _msac_score(src_t: np.ndarray, dst: np.ndarray, tau: float) -> float:
    d2 = ((src_t[:, None, :] - dst[None, :, :]) ** 2).sum(-1).min(axis=1)
    return float(np.maximum(0.0, 1.0 - d2 / tau**2).sum())


def _fit_pairs(src: np.ndarray, dst: np.ndarray, w: np.ndarray, params: TrackingParams) -> np.ndarray:
    """Weighted rigid fit of paired points, translation only when rotation is ill-posed or implausible."""
    wn = w / max(float(w.sum()), 1e-12)
    trans = _translation(wn @ dst - wn @ src)
    if len(src) < 3:
        return trans
    c = src - wn @ src
    sv = np.sqrt(np.maximum(np.linalg.eigvalsh((c * wn[:, None]).T @ c), 0.0))  # ascending
    if sv[1] < params.pose.min_spread_mm:
        return trans
    T = weighted_kabsch(src, dst, w)
    if rotation_angle_deg(T[:3, :3]) > params.pose.max_rotation_deg:
        return trans
    return T


def estimate_rigid_transform(
    src: np.ndarray,
    dst: np.ndarray,
    *,
    src_size: np.ndarray | None = None,
    dst_size: np.ndarray | None = None,
    params: TrackingParams | None = None,
) -> tuple[np.ndarray, int]:
    """Robust rigid transform (4, 4) mapping track centroids ``src`` (N, 3) mm onto detections ``dst``
    (M, 3) mm without known correspondences. Sizes (N,), (M,) (NaN = unknown) restrict the tentative
    pairs. Returns (T, number of one-to-one inlier pairs). Identity when nothing can be estimated.
    """
    p = params or TrackingParams()
    src = np.asarray(src, dtype=float).reshape(-1, 3)
    dst = np.asarray(dst, dtype=float).reshape(-1, 3)
    if len(src) == 0 or len(dst) == 0:
        return np.eye(4), 0
    tau = p.pose.inlier_mm
    best_T, best = _best_hypothesis(src, dst, _tentative_pairs(src, dst, src_size, dst_size, p), p)
    T, n_in = _refined(best_T, src, dst, p)
    if _msac_score(apply_transform(T, src), dst, tau) < 0.9 * best:
        T = best_T
    # prefer "no motion" unless the estimate explains clearly more (growth is not pose jitter)
    if _msac_score(src, dst, tau) >= (1.0 - p.pose.identity_margin) * _msac_score(
        apply_transform(T, src), dst, tau
    ):
        T = np.eye(4)
    return T, n_in


def _tentative_pairs(
    src: np.ndarray,
    dst: np.ndarray,
    src_size: np.ndarray | None,
    dst_size: np.ndarray | None,
    p: TrackingParams,
) -> tuple[np.ndarray, np.ndarray]:
    """(track indices, detection indices) of the pairs within ``max_shift_mm`` whose sizes (when both are
    known) are compatible with the size gates, widened a little."""
    cand = np.linalg.norm(dst[None, :, :] - src[:, None, :], axis=2) <= p.pose.max_shift_mm
    if src_size is not None and dst_size is not None:
        ss = np.asarray(src_size, dtype=float)[:, None]
        ds = np.asarray(dst_size, dtype=float)[None, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = ds / ss
        ok = ~np.isfinite(ratio) | (
            (ratio >= p.size.min_size_ratio * 0.8) & (ratio <= p.size.max_size_ratio * 1.25)
        )
        cand &= ok
    pi, pj = np.nonzero(cand)
    return pi, pj


def _best_hypothesis(
    src: np.ndarray, dst: np.ndarray, pairs: tuple[np.ndarray, np.ndarray], p: TrackingParams
) -> tuple[np.ndarray, float]:
    """The best-scoring (MSAC) of the identity, the pure translations of the tentative ``pairs`` and
    RANSAC rigid motions from 3 of them: (T (4, 4), its score)."""
    pi, pj = pairs
    n, m = len(src), len(dst)
    tau = p.pose.inlier_mm
    best_T = np.eye(4)
    best = _msac_score(src, dst, tau)
    # 1-pair translation hypotheses, scored all at once
    if len(pi):
        t = (dst[None, :, :] - src[:, None, :])[pi, pj]  # (H, 3)
        moved = src[None, :, :] + t[:, None, :]  # (H, n, 3)
        d2 = ((moved[:, :, None, :] - dst[None, None, :, :]) ** 2).sum(-1).min(axis=2)  # (H, n)
        scores = np.maximum(0.0, 1.0 - d2 / tau**2).sum(axis=1)
        h = int(np.argmax(scores))
        if scores[h] > best:
            best, best_T = float(scores[h]), _translation(t[h])
    # 3-pair RANSAC rigid hypotheses
    if len(pi) >= 3 and n >= 3 and m >= 3:
        rng = np.random.default_rng(p.pose.seed)
        for _ in range(p.pose.ransac_iterations):
            k = rng.choice(len(pi), size=3, replace=False)
            a, b = pi[k], pj[k]
            if len(set(a.tolist())) < 3 or len(set(b.tolist())) < 3:
                continue
            ds_ = np.linalg.norm(src[a][:, None] - src[a][None], axis=2)
            dd_ = np.linalg.norm(dst[b][:, None] - dst[b][None], axis=2)
            if np.abs(ds_ - dd_).max() > 2.0 * tau:
                continue
            T = _fit_pairs(src[a], dst[b], np.ones(3), p)
            s = _msac_score(apply_transform(T, src), dst, tau)
            if s > best:
                best, best_T = s, T
    return best_T, best


def _refined(T: np.ndarray, src: np.ndarray, dst: np.ndarray, p: TrackingParams) -> tuple[np.ndarray, int]:
    """``T`` refined by rounds of one-to-one assignment + Huber-weighted fit: (T, one-to-one inliers)."""
    tau = p.pose.inlier_mm
    n_in = 0
    for _ in range(p.pose.refine_iterations):
        st = apply_transform(T, src)
        d = np.linalg.norm(st[:, None, :] - dst[None, :, :], axis=2)
        C = np.where(d <= 2.5 * tau, d, BIG)
        r, c = linear_sum_assignment(C)
        keep = C[r, c] < BIG
        r, c = r[keep], c[keep]
        n_in = int((d[r, c] <= tau).sum())
        if len(r) == 0:
            break
        w = np.minimum(1.0, tau / np.maximum(d[r, c], 1e-9))
        T_new = _fit_pairs(src[r], dst[c], w, p)
        done = np.abs(T_new - T).max() < 1e-6
        T = T_new
        if done:
            break
    return T, n_in
