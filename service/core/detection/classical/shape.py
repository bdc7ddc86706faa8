"""Shape measures of 2D regions and 3D point sets shared by the classical detector's stages."""

from __future__ import annotations

import numpy as np


def axes_2d(m: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """(ascending eigenvalues (2,) of the pixel covariance, px^2; major / minor axis ratio; the major
    axis, a unit (row, col) vector) of the mask ``m`` (2D PCA); the identity (ratio 1, axis along the
    rows) for 2 pixels or fewer."""
    rr, cc = np.nonzero(m)
    cov = np.cov(np.stack([rr, cc]).astype(np.float64)) if rr.size > 2 else np.eye(2)
    ev, vec = np.linalg.eigh(cov)  # ascending
    return ev, float(np.sqrt(ev[1] / max(ev[0], 1e-9))), vec[:, 1]


def axis_frame(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """(centre, long axis, the axis across it (unit (row, col) vectors), half-length, half-width along
    them) of the pixel coordinates ``xy`` (n, 2), n >= 2."""
    centre = xy.mean(axis=0)
    axis = np.linalg.eigh(np.cov((xy - centre).T))[1][:, 1]
    across = np.array([-axis[1], axis[0]])
    half = 0.5 * float(np.ptp((xy - centre) @ axis))
    half_w = 0.5 * float(np.ptp((xy - centre) @ across))
    return centre, axis, across, half, half_w


def end_taper(m: np.ndarray, axis: np.ndarray) -> float:
    """Pixels in the two end tenths of the mask ``m`` along its 2D principal ``axis`` (``axes_2d``),
    averaged, over those of its fullest tenth: ~0.2-0.45 for a leaf that narrows to its ends, ~0.55-0.8
    for a stem piece."""
    rr, cc = np.nonzero(m)
    xy = np.stack([rr, cc], axis=1).astype(np.float64)
    t = (xy - xy.mean(axis=0)) @ axis
    span = float(t.max() - t.min()) + 1.0
    counts = np.bincount(np.clip(((t - t.min()) / span * 10).astype(int), 0, 9), minlength=10)
    return float(counts[[0, 9]].mean() / max(int(counts.max()), 1))


def ellipse_fill(area: int, ev: np.ndarray) -> float:
    """How much of its inertia ellipse (eigenvalues ``ev`` of the pixel covariance, ``axes_2d``) a region
    of ``area`` pixels fills, at most 1: compact leaves fill it, branched or ragged pieces do not."""
    return min(1.0, area / max(4.0 * np.pi * np.sqrt(max(ev[0], 1e-9) * ev[1]), 1.0))


def pca_normal(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid (3,), unit normal (3,)) of the least-squares plane of ``points`` (K, 3), K >= 3."""
    c = points.mean(axis=0)
    return c, np.linalg.eigh(np.cov((points - c).T))[1][:, 0]


def shape_3d(points: np.ndarray) -> tuple[float, float]:
    """(width_mm, elongation) of a 3D point set from a robust PCA: width = 4 sqrt(lambda2) (the extent of
    an elliptic patch), elongation = sqrt(lambda1 / lambda2). NaN, NaN for fewer than 10 points."""
    pts = points[np.isfinite(points).all(axis=1)].astype(np.float64)
    if pts.shape[0] < 10:
        return float("nan"), float("nan")
    med = np.median(pts, axis=0)
    d = np.linalg.norm(pts - med, axis=1)
    pts = pts[d <= np.percentile(d, 95)]  # drop flying pixels / stray points
    ev = np.sort(np.linalg.eigvalsh(np.cov(pts.T)))[::-1]
    return float(4.0 * np.sqrt(max(ev[1], 0.0))), float(np.sqrt(ev[0] / max(ev[1], 1e-9)))
