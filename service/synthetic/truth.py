"""Ground-truth geometry of one leaflet (independent of the camera)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .plant import LeafletState


def _r(x: float, nd: int = 3) -> float:
    return round(float(x), nd)


def leaf_truth(leaf: LeafletState) -> dict[str, Any]:
    """True sizes of a leaflet, world frame, mm.

    length_mm / width_mm / area_mm2 : flattened (the leaflet pressed flat).
    projected_* : the leaflet as it stands, projected on its area-weighted best plane (what an ideal
    plane-projection method measures): length along the projected base->tip direction, width across.
    surface_length_mm : arc length along the (bent) midrib.
    centroid_mm : area-weighted centroid of the whole surface. normal : best-plane normal, adaxial side.
    midrib_direction / azimuth_deg / elevation_deg : orientation of the base -> tip chord.
    bend_per_mm / cup_per_mm : curvature along / across the midrib (1/mm).
    """
    g = leaf.geometry
    proj = g.projected_size()
    pts, wts = g.dense_samples(120, 21)
    centroid = (pts * wts[:, None]).sum(0) / wts.sum()
    base = g.world_points(np.array(0.0), np.array(0.0))
    tip = g.world_points(np.array(1.0), np.array(0.0))
    chord = (tip - base) / max(float(np.linalg.norm(tip - base)), 1e-9)
    return {
        "leaf_id": leaf.leaf_id,
        "compound_id": leaf.compound_id,
        "length_mm": _r(g.length_mm),
        "width_mm": _r(g.true_width_mm()),
        "area_mm2": _r(g.true_area_mm2(), 2),
        "projected_length_mm": _r(proj["length_mm"]),  # type: ignore[arg-type]
        "projected_width_mm": _r(proj["width_mm"]),  # type: ignore[arg-type]
        "projected_area_mm2": _r(proj["area_mm2"], 2),  # type: ignore[arg-type]
        "surface_length_mm": _r(g.surface_length_mm()),
        "centroid_mm": [_r(c) for c in centroid],
        "normal": [_r(c, 5) for c in np.asarray(proj["normal"])],
        "bend_per_mm": _r(g.bend, 6),
        "cup_per_mm": _r(g.cup, 6),
        "base_mm": [_r(c) for c in base],
        "tip_mm": [_r(c) for c in tip],
        "midrib_direction": [_r(c, 5) for c in chord],  # unit base -> tip chord
        "azimuth_deg": _r(np.degrees(np.arctan2(chord[1], chord[0])), 2),
        "elevation_deg": _r(np.degrees(np.arcsin(np.clip(chord[2], -1, 1))), 2),  # above horizontal
        "events": leaf.events,
    }
