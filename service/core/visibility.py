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
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Sight = Literal["hidden", "surface", "clear", "unknown"]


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
