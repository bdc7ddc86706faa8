"""The camera centre of an organized cloud, from the cloud itself.

An organized scan pairs every pixel (u, v) with a 3D point X on the ray through that pixel, so the
pixel grid and the points are the correspondences of a pinhole camera: a direct linear transform (DLT)
gives the 3x4 projection matrix P with ``(u, v, 1) ~ P (X, 1)``, and the camera centre is P's null space.
This lets the pipeline denoise along the true viewing rays and judge occlusion even when a scan comes
without its camera pose and is not in the camera's own frame (a world or robot-base frame).
"""

from __future__ import annotations

import numpy as np

from service.core.types import ScanCloud


def estimate_camera_center(
    xyz: np.ndarray, *, max_points: int = 4000, seed: int = 0, max_reprojection_px: float = 0.5
) -> np.ndarray | None:
    """Camera centre (3,) in the cloud's frame, or None when it can't be told (too few or coplanar points,
    or the grid is not a perspective view: median reprojection error above ``max_reprojection_px``, or
    points behind the fitted camera).

    xyz : (H, W, 3) float, mm, NaN where missing (organized cloud).
    """
    h, w = xyz.shape[:2]
    valid = np.isfinite(xyz).all(axis=2)
    rows, cols = np.nonzero(valid)
    if rows.size < 50:
        return None
    rng = np.random.default_rng(seed)
    if rows.size > max_points:
        pick = rng.choice(rows.size, max_points, replace=False)
        rows, cols = rows[pick], cols[pick]
    X = xyz[rows, cols].astype(np.float64)
    u = (cols + 0.5).astype(np.float64)
    v = (rows + 0.5).astype(np.float64)
    # Normalise both sides (Hartley) for a well-conditioned DLT.
    mx = X.mean(axis=0)
    sx = np.sqrt(3.0) / max(float(np.sqrt(((X - mx) ** 2).sum(axis=1)).mean()), 1e-12)
    Xn = np.c_[(X - mx) * sx, np.ones(len(X))]
    mu = np.array([u.mean(), v.mean()])
    su = np.sqrt(2.0) / max(float(np.sqrt((u - mu[0]) ** 2 + (v - mu[1]) ** 2).mean()), 1e-12)
    un, vn = (u - mu[0]) * su, (v - mu[1]) * su
    z = np.zeros_like(Xn)
    A = np.vstack([np.c_[Xn, z, -un[:, None] * Xn], np.c_[z, Xn, -vn[:, None] * Xn]])
    _, s, vt = np.linalg.svd(A, full_matrices=False)
    if s[-2] <= 1e-9 * s[0]:
        return None  # degenerate (e.g. every point on one plane)
    P = vt[-1].reshape(3, 4)
    # The fit must be a real pinhole view of these points: small reprojection error (pixels) and every
    # point in front of the camera. An orthographic or otherwise non-perspective grid fails here.
    proj = Xn @ P.T
    w_ = proj[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.hypot(proj[:, 0] / w_ - un, proj[:, 1] / w_ - vn) / su
    if not np.isfinite(err).all() or float(np.median(err)) > max_reprojection_px:
        return None
    depth_sign = np.sign(w_) * np.sign(np.linalg.det(P[:, :3]))
    if float((depth_sign > 0).mean()) < 0.95:
        return None  # the "camera" would be behind the scene
    _, _, vc = np.linalg.svd(P)
    c = vc[-1]
    if abs(c[3]) < 1e-12:
        return None  # centre at infinity: not a pinhole view
    center = c[:3] / c[3] / sx + mx
    return center if np.isfinite(center).all() else None


def scan_camera_center(cloud: ScanCloud) -> np.ndarray:
    """The camera centre (3,) mm of a scan in its cloud's frame: the pose's translation when the camera is
    known; else the origin (Zivid-style exports are in the camera frame), unless the pixel grid shows a
    clean pinhole camera clearly away from the origin (a scan in a world or robot-base frame)."""
    if cloud.camera is not None:
        return np.asarray(cloud.camera.pose, dtype=np.float64)[:3, 3].copy()
    est = estimate_camera_center(cloud.xyz)
    if est is not None:
        pts = cloud.xyz[cloud.valid][::97].astype(np.float64)
        if pts.size and np.linalg.norm(est) > 0.05 * float(np.median(np.linalg.norm(pts - est, axis=1))):
            return est
    return np.zeros(3)
