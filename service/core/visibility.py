"""Is a place in the scene visible from the camera? Tells a leaf that is gone from one that is hidden.

A leaf track not matched in a new scan may have been removed (pruned, fallen), or be hidden behind leaves
that grew in front of it, or be there but not detected. The organized cloud answers which: look along the
camera's line of sight to where the leaf was (its track centroid, moved into the new scan's frame) and see
which surfaces the camera measured near that line.

* ``hidden``: a surface lies in front of the place (nearer to the camera by more than ``margin_mm``);
* ``surface``: the camera sees a surface at the place itself (within ``margin_mm`` along the ray): the leaf
  is probably still there but was not detected;
* ``clear``: the line of sight passes the place and ends on something farther away, or on nothing: the
  camera would have seen a leaf there, and there is none;
* ``unknown``: the place is not a finite point.

:func:`view_status` adds the image bounds: a track the tracker predicts (its place moved into the new scan's
frame) outside the camera's image is ``out_of_view``, one behind a nearer surface ``hidden``, else
``visible`` -- only a visible leaf that is not there can have disappeared.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from service.core.types import CameraModel

Sight = Literal["hidden", "surface", "clear", "unknown"]
View = Literal["out_of_view", "hidden", "visible"]


def line_of_sight(
    places_mm: np.ndarray,
    xyz: np.ndarray,
    camera_center_mm: np.ndarray,
    *,
    radius_mm: float = 6.0,
    margin_mm: float = 15.0,
    min_points: int = 5,
    stride: int = 4,
) -> list[Sight]:
    """Classify each place as seen from the camera (see the module docstring).

    places_mm : (K, 3) float, mm, in the cloud's frame.
    xyz : (H, W, 3) float, mm, NaN where missing (the organized scan).
    camera_center_mm : (3,) float, mm, the camera centre in the cloud's frame.
    radius_mm : a measured point counts as on the line of sight when it is this close to the ray (plus
        0.5 % of its distance, for the pixel footprint growing with range).
    margin_mm : along-ray tolerance around the place.
    min_points : so many points are needed to call a surface (a few flying pixels are not one).
    stride : the cloud is read every ``stride`` pixels in both directions.
    """
    places = np.asarray(places_mm, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(camera_center_mm, dtype=np.float64).reshape(3)
    pts = np.asarray(xyz)[::stride, ::stride].reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)].astype(np.float64) - c
    out: list[Sight] = []
    for p in places:
        if not np.isfinite(p).all():
            out.append("unknown")
            continue
        ray = p - c
        depth = float(np.linalg.norm(ray))
        if depth <= margin_mm:
            out.append("unknown")
            continue
        u = ray / depth
        t = pts @ u
        perp2 = np.einsum("ij,ij->i", pts, pts) - t * t
        tol = radius_mm + 0.005 * np.maximum(t, 0.0)
        near = (t > 0) & (perp2 <= tol * tol)
        tn = t[near]
        if int(np.count_nonzero(tn < depth - margin_mm)) >= min_points:
            out.append("hidden")
        elif int(np.count_nonzero(np.abs(tn - depth) <= margin_mm)) >= min_points:
            out.append("surface")
        else:
            out.append("clear")
    return out


def grid_projection(xyz: np.ndarray, *, max_points: int = 4000, seed: int = 0) -> np.ndarray | None:
    """The 3x4 projection matrix P with ``(u, v, 1) ~ P (X, 1)`` of an organized cloud's own pixel grid (a
    direct linear transform on its pixel/point pairs; u, v in pixels of ``xyz``'s grid, pixel centres at
    +0.5), or None when it cannot be told (too few points, a degenerate or non-perspective grid).

    xyz : (H, W, 3) float, mm, NaN where missing.
    """
    valid = np.isfinite(xyz).all(axis=2)
    rows, cols = np.nonzero(valid)
    if rows.size < 50:
        return None
    if rows.size > max_points:
        pick = np.random.default_rng(seed).choice(rows.size, max_points, replace=False)
        rows, cols = rows[pick], cols[pick]
    X = xyz[rows, cols].astype(np.float64)
    u, v = cols + 0.5, rows + 0.5
    mx = X.mean(axis=0)
    sx = np.sqrt(3.0) / max(float(np.linalg.norm(X - mx, axis=1).mean()), 1e-12)
    mu = np.array([u.mean(), v.mean()])
    su = np.sqrt(2.0) / max(float(np.hypot(u - mu[0], v - mu[1]).mean()), 1e-12)
    Xn = np.c_[(X - mx) * sx, np.ones(len(X))]
    un, vn = (u - mu[0]) * su, (v - mu[1]) * su
    z = np.zeros_like(Xn)
    A = np.vstack([np.c_[Xn, z, -un[:, None] * Xn], np.c_[z, Xn, -vn[:, None] * Xn]])
    _, sv, vt = np.linalg.svd(A, full_matrices=False)
    if sv[-2] <= 1e-9 * sv[0]:
        return None
    Pn = vt[-1].reshape(3, 4)
    proj = Xn @ Pn.T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.hypot(proj[:, 0] / proj[:, 2] - un, proj[:, 1] / proj[:, 2] - vn) / su
    if not np.isfinite(err).all() or float(np.median(err)) > 0.5:
        return None
    T = np.array([[su, 0, -su * mu[0]], [0, su, -su * mu[1]], [0, 0, 1.0]])
    S = np.array([[sx, 0, 0, -sx * mx[0]], [0, sx, 0, -sx * mx[1]], [0, 0, sx, -sx * mx[2]], [0, 0, 0, 1.0]])
    P = np.linalg.inv(T) @ Pn @ S
    # sign: points of the grid in front (w > 0)
    w = np.c_[X, np.ones(len(X))] @ P[2]
    out: np.ndarray = P if float(np.median(w)) > 0 else -P
    return out


def camera_projection(camera: CameraModel) -> np.ndarray:
    """The 3x4 projection matrix of ``camera`` (intrinsics, pose camera -> cloud frame): pixels of its image."""
    pose = np.asarray(camera.pose, dtype=np.float64)
    R, t = pose[:3, :3], pose[:3, 3]
    K = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1.0]])
    out: np.ndarray = K @ np.c_[R.T, -R.T @ t]
    return out


def view_status(
    places_mm: np.ndarray,
    xyz: np.ndarray,
    *,
    camera: CameraModel | None = None,
    camera_center_mm: np.ndarray | None = None,
    margin_px: float = 0.0,
    **sight: float,
) -> list[View]:
    """Whether the camera of this scan could have seen each place (a missed track's predicted centroid).

    places_mm : (K, 3) float, mm, in the cloud's frame.
    xyz : (H, W, 3) float, mm, NaN where missing (the organized scan, or every n-th pixel of it).
    camera : the scan's camera (intrinsics in its own image's pixels, pose camera -> cloud frame); None:
        the projection is fitted to ``xyz``'s own pixel grid (:func:`grid_projection`), so a grid read every
        n-th pixel gives the same bounds.
    camera_center_mm : for the depth test (default: the camera's, or the fitted projection's centre).
    margin_px : a place within this many pixels outside the image still counts as in it.
    sight : keyword arguments of :func:`line_of_sight` (``radius_mm``, ``margin_mm``, ...).

    ``out_of_view``: the place projects outside the image, or lies behind the camera; ``hidden``: inside,
    but a nearer surface lies on the line of sight (:func:`line_of_sight`); ``visible`` otherwise
    (also for a non-finite place, or when the projection cannot be told: the caller's rule alone decides).
    """
    places = np.asarray(places_mm, dtype=np.float64).reshape(-1, 3)
    if camera is not None:
        P: np.ndarray | None = camera_projection(camera)
        w_img, h_img = float(camera.width), float(camera.height)
        center = np.asarray(camera.pose, dtype=np.float64)[:3, 3]
    else:
        P = grid_projection(xyz)
        h_img, w_img = float(xyz.shape[0]), float(xyz.shape[1])
        center = None
        if P is not None:
            _, _, vt = np.linalg.svd(P)
            c = vt[-1]
            center = c[:3] / c[3] if abs(c[3]) > 1e-12 else None
    if camera_center_mm is not None:
        center = np.asarray(camera_center_mm, dtype=np.float64)
    out: list[View] = ["visible"] * len(places)
    inside = []
    for k, p in enumerate(places):
        if P is None or not np.isfinite(p).all():
            continue
        q = P @ np.r_[p, 1.0]
        if q[2] <= 0:
            out[k] = "out_of_view"
            continue
        u, v = q[0] / q[2], q[1] / q[2]
        if camera is not None:
            u, v = u + 0.5, v + 0.5  # pixel centres at +0.5, as the grid's
        if not (-margin_px <= u <= w_img + margin_px and -margin_px <= v <= h_img + margin_px):
            out[k] = "out_of_view"
        else:
            inside.append(k)
    if inside and center is not None:
        stride = 4 if xyz.shape[1] > 400 else 1
        kw = {"stride": stride, **sight}
        for k, s in zip(inside, line_of_sight(places[inside], xyz, center, **kw), strict=True):  # type: ignore[arg-type]
            if s == "hidden":
                out[k] = "hidden"
    return out

