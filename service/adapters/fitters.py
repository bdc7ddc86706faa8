"""Plane fitters from other libraries, behind the core's ``PlaneFitter`` protocol, and ``measure``.

* ``open3d_fitter``: ``o3d.geometry.PointCloud.segment_plane(distance_threshold, ransac_n=3,
  num_iterations=1000)``, seeded with ``o3d.utility.random.seed`` from the caller's generator.
* ``pyransac3d_fitter``: ``pyrsc.Plane().fit(pts, thresh, maxIteration=1000)`` (the paper's fitter);
  pyransac3d draws from Python's ``random`` module, which is seeded from the generator and restored
  afterwards.
Both return ``PlaneFit`` (inliers as reported by the library, rms of the inlier distances) or a falsy
``FitFailure``.

``get_fitters()`` -> {"leafgrow", "pca", "open3d", "pyransac3d"}; ``measure(cloud, labels, method=...)``
runs ``core.measure.measure_scan`` with them. Method "paper" = pyRANSAC-3D plane for the length and
Open3D plane for the width, as in Xing et al. ``measure_points(xyz, labels, method=...)`` does the same
for labelled unorganized points (``core.cloud_measure``).
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np

from service.core.cloud_measure import PointsParams, measure_labelled_points
from service.core.cloud_measure import core_fitters as points_fitters
from service.core.measure import MeasureParams, core_fitters, measure_scan
from service.core.plane import FitFailure, PlaneFit, PlaneFitter
from service.core.types import ScanCloud, ScanMeasurement

METHODS = ("leafgrow", "open3d", "pyransac3d", "paper", "pca")


def _finish(points: np.ndarray, eq: Any, inliers: Any, method: str, iterations: int) -> PlaneFit | FitFailure:
    eq = np.asarray(eq, dtype=np.float64).ravel()
    if eq.size != 4 or not np.isfinite(eq).all():
        return FitFailure(f"{method} returned no plane")
    norm = float(np.linalg.norm(eq[:3]))
    if norm <= 0:
        return FitFailure(f"{method} returned a zero normal")
    n, d = eq[:3] / norm, float(eq[3] / norm)
    mask = np.zeros(points.shape[0], dtype=bool)
    idx = np.asarray(inliers, dtype=np.int64).ravel()
    if idx.size < 3:
        return FitFailure(f"{method} found fewer than 3 inliers")
    mask[idx] = True
    r = points[mask] @ n + d
    return PlaneFit(n, d, mask, float(np.sqrt(np.mean(r**2))), iterations, method)


def _check(points: np.ndarray) -> np.ndarray | FitFailure:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 3:
        return FitFailure(f"need (N >= 3, 3) points, got {p.shape}")
    if not np.isfinite(p).all():
        return FitFailure("points contain NaN or inf")
    q = p - p.mean(axis=0)
    s = np.linalg.svd(q, compute_uv=False)
    if s[0] <= 1e-12 or s[1] <= 1e-6 * s[0]:
        return FitFailure("degenerate points (collinear or coincident)")
    return p


def open3d_fitter(
    points: np.ndarray, *, threshold_mm: float = 2.0, rng: np.random.Generator, num_iterations: int = 1000
) -> PlaneFit | FitFailure:
    import open3d as o3d

    p = _check(points)
    if isinstance(p, FitFailure):
        return p
    o3d.utility.random.seed(int(rng.integers(0, 2**31 - 1)))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    try:
        eq, inl = pcd.segment_plane(
            distance_threshold=float(threshold_mm), ransac_n=3, num_iterations=num_iterations
        )
    except RuntimeError as exc:
        return FitFailure(f"open3d: {exc}")
    return _finish(p, eq, inl, "open3d", num_iterations)


def pyransac3d_fitter(
    points: np.ndarray, *, threshold_mm: float = 2.0, rng: np.random.Generator, max_iteration: int = 1000
) -> PlaneFit | FitFailure:
    import pyransac3d as pyrsc

    p = _check(points)
    if isinstance(p, FitFailure):
        return p
    state = random.getstate()
    random.seed(int(rng.integers(0, 2**31 - 1)))
    try:
        eq, inl = pyrsc.Plane().fit(p, thresh=float(threshold_mm), maxIteration=max_iteration)
    except (ValueError, IndexError) as exc:
        return FitFailure(f"pyransac3d: {exc}")
    finally:
        random.setstate(state)
    if len(eq) != 4:
        return FitFailure("pyransac3d found no plane")
    return _finish(p, eq, inl, "pyransac3d", max_iteration)


def get_fitters(params: MeasureParams | None = None) -> dict[str, PlaneFitter]:
    """All fitters by method name: leafgrow, pca (core), open3d, pyransac3d (libraries)."""
    fitters = dict(core_fitters(params))
    fitters["open3d"] = open3d_fitter
    fitters["pyransac3d"] = pyransac3d_fitter
    return fitters


def measure(
    cloud: ScanCloud,
    labels: np.ndarray,
    *,
    method: str = "leafgrow",
    seed: int = 0,
    params: MeasureParams | None = None,
    camera_center_mm: np.ndarray | None = None,
) -> ScanMeasurement:
    """``measure_scan`` with every fitter available (methods: leafgrow, open3d, pyransac3d, paper, pca)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    return measure_scan(
        cloud, labels, method=method, fitters=get_fitters(params), params=params, seed=seed,
        camera_center_mm=camera_center_mm,
    )


POINT_METHODS = ("leafgrow", "open3d", "pyransac3d", "pca")


def measure_points(
    xyz: np.ndarray,
    labels: np.ndarray,
    *,
    method: str = "leafgrow",
    seed: int = 0,
    params: PointsParams | None = None,
    plant_height_mm: float = float("nan"),
) -> ScanMeasurement:
    """``measure_labelled_points`` with every fitter available (methods: leafgrow, open3d, pyransac3d,
    pca; 'paper' combines two fitters on image masks and has no labelled-points form)."""
    if method not in POINT_METHODS:
        raise ValueError(f"method {method!r} does not measure labelled points; choose one of {', '.join(POINT_METHODS)}")
    fitters = dict(points_fitters(params))
    fitters["open3d"] = open3d_fitter
    fitters["pyransac3d"] = pyransac3d_fitter
    return measure_labelled_points(
        xyz, labels, method=method, fitters=fitters, params=params, seed=seed, plant_height_mm=plant_height_mm
    )
