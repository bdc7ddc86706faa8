"""Plane fitting for leaf point sets (pure numpy).

Plane convention: ``normal @ p + offset_mm = 0`` with ``normal`` a unit (3,) vector.

* ``fit_plane``: MSAC (truncated-quadratic cost ``sum(min(r^2, t^2))``) on minimal 3-point samples.
  Hypotheses are generated and scored in batches (one (M, 3) @ (3, B) matrix product scores B planes
  on a random scoring subset of M <= 2048 points); the number of iterations adapts to the best inlier
  ratio w found so far, k = log(1 - confidence) / log(1 - w^3), capped by ``max_iterations``, checked
  after every ``chunk`` hypotheses of a batch (early termination; the samples of a batch are drawn at
  once, so the random stream is the same whatever the stop; their planes are computed for the whole
  batch in one pass). The best hypothesis is refined by least squares (eigenvectors of the inliers'
  scatter, all points), re-selecting inliers up to three times (LO step); the inliers' sum and scatter
  are those of all points (computed once) minus those of the few outliers, so no refit gathers the
  inliers. The degeneracy test (collinear or coincident points) uses the same all-points scatter.
* ``fit_leaf_plane``: the method "leafgrow" used for leaves. ``fit_plane`` first (robust to outliers),
  then iteratively re-weighted least squares with an adaptive band ``max(threshold, 3 * 1.4826 * MAD)``
  of the residuals, so that a curved leaf keeps all its points and the plane is the leaf's own
  least-squares plane (its natural-state reference plane), while points far off the leaf stay out.
* ``fit_plane_pca``: CloudCompare-style best-fit plane: least squares through every point.

Failures (fewer than 3 points, non-finite input, collinear/coincident points) return a falsy
``FitFailure(reason)``, never raise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class PlaneFit:
    normal: np.ndarray  # (3,) unit vector
    offset_mm: float  # normal @ p + offset_mm = 0
    inliers: np.ndarray  # (N,) bool
    rms_mm: float  # RMS distance of the inliers to the plane
    n_iterations: int
    method: str

    def __bool__(self) -> bool:
        return True

    def distances(self, points: np.ndarray) -> np.ndarray:
        """Signed distances (N,) in mm of ``points`` (N, 3) to the plane."""
        return np.asarray(points, dtype=np.float64) @ self.normal + self.offset_mm

    @property
    def inlier_ratio(self) -> float:
        return float(self.inliers.mean()) if self.inliers.size else float("nan")


@dataclass(frozen=True)
class FitFailure:
    reason: str

    def __bool__(self) -> bool:
        return False


class PlaneFitter(Protocol):
    def __call__(
        self, points: np.ndarray, *, threshold_mm: float, rng: np.random.Generator
    ) -> PlaneFit | FitFailure: ...


def _check(points: np.ndarray) -> np.ndarray | FitFailure:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        return FitFailure(f"points must be (N, 3), got {p.shape}")
    if p.shape[0] < 3:
        return FitFailure(f"need at least 3 points, got {p.shape[0]}")
    if not np.isfinite(p).all():
        return FitFailure("points contain NaN or inf")
    return p


def _lsq(p: np.ndarray) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Least-squares plane (normal, offset, singular values) or None when degenerate."""
    n_pts = p.shape[0]
    c = np.ones(n_pts) @ p / n_pts  # BLAS sums: much faster than axis reductions on (N, 3)
    cov = p.T @ p - n_pts * np.outer(c, c)  # callers pass centred points, so this stays accurate
    w, v = np.linalg.eigh(cov)  # ascending
    s = np.sqrt(np.clip(w, 0.0, None))
    scale = s[2]
    if not np.isfinite(scale) or scale <= 1e-12 or s[1] <= 1e-6 * scale:
        return None
    n = v[:, 0]
    return n, float(-n @ c), s[::-1]


def degenerate_points(points: np.ndarray) -> FitFailure | None:
    """The failure every fitter here returns for ``points`` (N, 3) mm that do not span a plane (fewer
    than 3, non-finite, collinear or coincident), or None when they do."""
    p = _check(points)
    if isinstance(p, FitFailure):
        return p
    n_pts = p.shape[0]
    if _lsq(p - np.ones(n_pts) @ p / n_pts) is None:
        return FitFailure("degenerate points (collinear or coincident)")
    return None


def fit_plane_pca(
    points: np.ndarray, *, threshold_mm: float = 2.0, rng: np.random.Generator | None = None
) -> PlaneFit | FitFailure:
    """Least-squares best-fit plane through all ``points`` (N, 3) mm (CloudCompare 'best fit plane').

    ``inliers`` marks points within ``threshold_mm`` (for reporting only; every point is used).
    ``rng`` is accepted for the PlaneFitter protocol and unused.
    """
    p = _check(points)
    if isinstance(p, FitFailure):
        return p
    centre = p.mean(axis=0)
    res = _lsq(p - centre)
    if res is None:
        return FitFailure("degenerate points (collinear or coincident)")
    n, d, _ = res
    d -= float(n @ centre)
    r = p @ n + d
    return PlaneFit(n, d, np.abs(r) <= threshold_mm, float(np.sqrt(np.mean(r**2))), 0, "pca")


def _eig_plane(cov: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, float] | None:
    """(normal, offset) of the least-squares plane with centroid ``c`` and scatter ``cov`` (3, 3), or
    None when degenerate (the same test as ``_lsq``)."""
    w, v = np.linalg.eigh(cov)
    s = np.sqrt(np.clip(w, 0.0, None))
    if not np.isfinite(s[2]) or s[2] <= 1e-12 or s[1] <= 1e-6 * s[2]:
        return None
    n = v[:, 0]
    return n, float(-n @ c)


def fit_plane(
    points: np.ndarray,
    *,
    threshold_mm: float = 2.0,
    rng: np.random.Generator,
    max_iterations: int = 1000,
    confidence: float = 0.999,
    batch: int = 64,
    chunk: int = 8,
    max_score_points: int = 2048,
) -> PlaneFit | FitFailure:
    """Robust plane through ``points`` (N, 3) mm: batched MSAC + least-squares LO refit (see module)."""
    p = _check(points)
    if isinstance(p, FitFailure):
        return p
    n_pts = p.shape[0]
    t2 = float(threshold_mm) ** 2
    centre = np.ones(n_pts) @ p / n_pts
    pc = p - centre  # centred for numerical stability; offsets are converted back at the end
    if n_pts > max_score_points:  # random scoring subset (with replacement: O(M), not O(N))
        score_pts = pc[rng.integers(0, n_pts, size=max_score_points)]
    else:
        score_pts = pc
    # all points' sum and scatter: the degeneracy test now, the inliers' moments in the LO step later
    sum_all = np.ones(n_pts) @ pc
    scat_all = pc.T @ pc
    c_all = sum_all / n_pts
    if _eig_plane(scat_all - n_pts * np.outer(c_all, c_all), c_all) is None:
        return FitFailure("degenerate points (collinear or coincident)")
    m = score_pts.shape[0]
    best_cost = np.inf
    best_n = np.zeros(3)
    best_d = 0.0
    needed = float(max_iterations)
    done = 0
    log_fail = math.log(max(1e-12, 1.0 - confidence))
    while done < min(needed, max_iterations):
        b = int(min(batch, max_iterations - done))
        idx = rng.integers(0, m, size=(b, 3))
        # The batch's samples are drawn at once (one generator call: the random stream does not depend
        # on when the loop stops) and their planes computed at once, but scored in chunks of ``chunk``
        # hypotheses, so that the adaptive count k stops the search at the first chunk boundary past k
        # instead of at the batch's end (at a typical leaf inlier ratio k is ~5-20, far below 64).
        a0 = score_pts[idx[:, 0]]
        u, v = score_pts[idx[:, 1]] - a0, score_pts[idx[:, 2]] - a0
        nrm_b = np.empty((b, 3))
        np.subtract(u[:, 1] * v[:, 2], u[:, 2] * v[:, 1], out=nrm_b[:, 0])
        np.subtract(u[:, 2] * v[:, 0], u[:, 0] * v[:, 2], out=nrm_b[:, 1])
        np.subtract(u[:, 0] * v[:, 1], u[:, 1] * v[:, 0], out=nrm_b[:, 2])
        length_b = np.sqrt(np.einsum("ij,ij->i", nrm_b, nrm_b))
        ok_b = length_b > 1e-9
        with np.errstate(invalid="ignore", divide="ignore"):
            nrm_b /= length_b[:, None]
        off_b = -np.einsum("ij,ij->i", nrm_b, a0)
        for lo in range(0, b, chunk):
            if done >= min(needed, max_iterations):
                break
            hi = min(lo + chunk, b)
            done += hi - lo
            ok = ok_b[lo:hi]
            if not ok.any():
                continue
            nrm, off = nrm_b[lo:hi], off_b[lo:hi]
            if not ok.all():
                nrm, off = nrm[ok], off[ok]
            r = score_pts @ nrm.T  # (m, b')
            r += off
            r *= r
            np.minimum(r, t2, out=r)
            cost = r.sum(axis=0)
            j = int(np.argmin(cost))
            if cost[j] < best_cost:
                best_cost = float(cost[j])
                best_n, best_d = nrm[j], float(off[j])
                best_w = float(np.count_nonzero(r[:, j] < t2)) / m
                denom = math.log(max(1e-12, 1.0 - best_w**3)) if best_w < 1.0 else -np.inf
                needed = 0.0 if denom == -np.inf else min(float(max_iterations), log_fail / denom)
    if best_cost == np.inf:
        return FitFailure("no non-degenerate 3-point sample found")
    n, d = best_n, best_d
    # LO: least-squares refit on the inliers, re-select, up to three times. The inliers' scatter is
    # that of all points minus that of the outliers (few), so no refit gathers the inliers.
    r_all = pc @ n + d  # residuals of all points to the current (n, d), reused for the final RMS
    inl = np.abs(r_all) <= threshold_mm
    n_in = int(np.count_nonzero(inl))
    for _ in range(3):
        if n_in < 3:
            break
        out_pts = np.compress(~inl, pc, axis=0)  # = pc[~inl], several times faster
        c = (sum_all - np.ones(out_pts.shape[0]) @ out_pts) / n_in
        cov = scat_all - out_pts.T @ out_pts - n_in * np.outer(c, c)
        res = _eig_plane(cov, c)
        if res is None:
            break
        n, d = res
        r_all = pc @ n + d
        new = np.abs(r_all) <= threshold_mm
        if np.array_equal(new, inl):
            break
        inl = new
        n_in = int(np.count_nonzero(inl))
    if n_in < 3:
        return FitFailure("fewer than 3 inliers")
    r = r_all[inl]
    offset = d - float(n @ centre)
    return PlaneFit(n, offset, inl, float(np.sqrt(np.mean(r**2))), done, "msac")


def fit_leaf_plane(
    points: np.ndarray,
    *,
    threshold_mm: float = 2.0,
    rng: np.random.Generator,
    max_iterations: int = 1000,
    confidence: float = 0.999,
) -> PlaneFit | FitFailure:
    """Method "leafgrow": MSAC start, then least squares with an adaptive residual band (see module)."""
    start = fit_plane(
        points, threshold_mm=threshold_mm, rng=rng, max_iterations=max_iterations, confidence=confidence
    )
    if not start:
        return start
    assert isinstance(start, PlaneFit)
    p = np.asarray(points, dtype=np.float64)
    centre = p.mean(axis=0)
    pc = p - centre
    n = start.normal
    d = start.offset_mm + float(n @ centre)
    inl = start.inliers
    for _ in range(4):
        r = pc @ n + d
        r_in = r[inl]
        med = float(np.median(r_in))
        mad = 1.4826 * float(np.median(np.abs(r_in - med)))
        spread = float(np.sqrt(np.mean((r_in - med) ** 2)))
        band = max(threshold_mm, 3.0 * max(mad, spread))
        new = np.abs(r - med) <= band
        n_new = int(new.sum())
        if n_new < 3:
            break
        res = _lsq(pc[new])
        if res is None:
            break
        n, d, _ = res
        changed = int(np.count_nonzero(new != inl))
        inl = new
        if changed <= 0.002 * n_new:
            break
    r = pc @ n + d
    r_in = r[inl]
    offset = d - float(n @ centre)
    return PlaneFit(n, offset, inl, float(np.sqrt(np.mean(r_in**2))), start.n_iterations, "leafgrow")
