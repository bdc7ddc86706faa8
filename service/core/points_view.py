"""A picture of an unorganized cloud: an orthographic view with a z-buffer (pure numpy).

A labelled cloud has no camera image; the dashboard and the overlay show this view instead. The view
looks along the cloud's axis of least extent (a plant on a bench, seen from above; a single leaf, seen
face-on), nearest point wins per pixel. Returns the leaf label image (0 = no leaf) and a colour image:
the points' own colours, or grey shading by depth when they have none.
"""

from __future__ import annotations

import numpy as np


def view_axes(xyz: np.ndarray) -> np.ndarray:
    """(3, 3) rows: image right, image down, viewing direction; from the principal axes of ``xyz``
    (N, 3), the viewing direction being the one of least spread."""
    c = xyz.mean(axis=0)
    _, vec = np.linalg.eigh(np.cov((xyz - c).T))
    right, down, view = vec[:, 2], vec[:, 1], vec[:, 0]
    if np.cross(right, down) @ view < 0:
        view = -view
    return np.stack([right, down, view])


def render_view(
    xyz: np.ndarray, labels: np.ndarray, rgb: np.ndarray | None = None, *, size_px: int = 640, dot_px: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(labels (H, W) int32, rgb (H, W, 3) uint8) of the cloud ``xyz`` (N, 3) mm with per-point ``labels``
    (N,) seen along its least-spread axis, the longer image side ``size_px``. ``dot_px`` grows each point
    to a square of that radius (0: chosen from the point density so the surface has no holes)."""
    p = np.asarray(xyz, dtype=np.float64)
    lab = np.asarray(labels).astype(np.int64)
    ok = np.isfinite(p).all(axis=1)
    p, lab = p[ok], lab[ok]
    col = None if rgb is None else np.asarray(rgb, dtype=np.uint8)[ok]
    if p.shape[0] < 3:
        return np.zeros((size_px, size_px), np.int32), np.full((size_px, size_px, 3), 255, np.uint8)
    axes = view_axes(p)
    q = (p - p.mean(axis=0)) @ axes.T
    lo, hi = q[:, :2].min(axis=0), q[:, :2].max(axis=0)
    span = np.maximum(hi - lo, 1e-9)
    scale = (size_px - 8) / float(span.max())
    w = int(np.ceil(span[0] * scale)) + 8
    h = int(np.ceil(span[1] * scale)) + 8
    u = ((q[:, 0] - lo[0]) * scale + 4).astype(np.int64)
    v = ((q[:, 1] - lo[1]) * scale + 4).astype(np.int64)
    if dot_px <= 0:
        # about one point per pixel fills the view; sparser clouds get bigger dots
        per_px = p.shape[0] / max(float(np.unique(v * w + u).size), 1.0)
        dot_px = 0 if per_px >= 1.5 else int(np.clip(np.ceil(1.0 / np.sqrt(max(per_px, 1e-3))) - 1, 0, 4))
    depth = q[:, 2]
    order = np.argsort(-depth, kind="stable")  # far first: nearer points overwrite them
    out_lab = np.zeros((h, w), np.int32)
    zbuf = np.full((h, w), np.inf)
    if col is None:
        d = (depth - depth.min()) / max(float(np.ptp(depth)), 1e-9)
        grey = (200 - 120 * d).astype(np.uint8)
        col = np.stack([grey, grey, grey], axis=1)
    out_rgb = np.full((h, w, 3), 255, np.uint8)
    for dy in range(-dot_px, dot_px + 1):
        for dx in range(-dot_px, dot_px + 1):
            uu, vv = np.clip(u[order] + dx, 0, w - 1), np.clip(v[order] + dy, 0, h - 1)
            # last write wins in numpy fancy assignment: order far -> near, so the nearest point stays
            near = depth[order] < zbuf[vv, uu]
            uu, vv, oi = uu[near], vv[near], order[near]
            zbuf[vv, uu] = depth[oi]
            out_lab[vv, uu] = lab[oi].clip(0, np.iinfo(np.int32).max)
            out_rgb[vv, uu] = col[oi]
    return out_lab, out_rgb
