"""Shared value types of the measurement core (pure: numpy only).

Every module of the core, the adapters, the workers, the CLI and the benchmarks exchange these.
Units are in the names: ``*_mm`` millimetres, ``*_mm2`` square millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

PIPELINE_VERSION = "0.3.4"
"""Version of the whole measurement pipeline; stored on every observation. Bump when results change."""


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera. ``pose`` maps camera coordinates to the cloud's (world) frame: p_w = R p_c + t.

    Camera frame: x right, y down, z forward (OpenCV convention), in mm.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))  # (4, 4) float, camera -> world

    def to_dict(self) -> dict[str, Any]:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
            "pose": np.asarray(self.pose, dtype=float).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraModel:
        pose = np.asarray(d.get("pose", np.eye(4)), dtype=float)
        return cls(
            fx=float(d["fx"]),
            fy=float(d["fy"]),
            cx=float(d["cx"]),
            cy=float(d["cy"]),
            width=int(d["width"]),
            height=int(d["height"]),
            pose=pose,
        )


@dataclass(frozen=True)
class ScanCloud:
    """An organized scan: one 3D point per image pixel.

    xyz : (H, W, 3) float32, mm, NaN where the camera saw nothing.
    rgb : (H, W, 3) uint8 or None.
    camera : the intrinsics/pose when known (needed for unorganized inputs, optional otherwise).
    """

    xyz: np.ndarray
    rgb: np.ndarray | None = None
    camera: CameraModel | None = None

    @property
    def height(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def width(self) -> int:
        return int(self.xyz.shape[1])

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: pixels with a finite 3D point."""
        return np.isfinite(self.xyz).all(axis=2)


LEAF_FLAGS = (
    "border",  # mask touches the image border: the leaf may be cut off (truncated)
    "occluded",  # another leaf's mask or a depth-closer surface borders the mask: partly hidden
    "too_few_points",  # fewer valid points than the minimum: no measurement
    "fit_failed",  # the plane fit failed (degenerate points)
    "low_inliers",  # less than half the points are plane inliers: curled or noisy leaf
    "depth_filled",  # most of the leaf had no measured depth (shadow, dropout): its shape comes from the fit
    "end_filled",  # an end of the length had almost no measured depth (seen edge-on, dropout): usually short
    "soft_end",  # at an end the mask stops inside a continuous surface, not at a depth edge: where the leaf
    # ends there is the detector's guess (a stalk or a neighbour at the same depth, or the leaf going on);
    # its size is trusted: the flag is stored and shown, no rule treats it differently
    "drooped",  # (set by the tracker) its compound leaf swung down or up with its neighbours since the last
    # scan -- wilting or recovering -- so the leaf is seen bent or folded: its size is not its own
    "ambiguous",  # (set by the tracker) by position and orientation another leaf fits this observation
    # better: its link to the leaf rests on its size, so it raises no shrink alert (its size is trusted)
)
# flags under which a leaf's size is not to be trusted (cut off, partly hidden, not measured, an end
# placed by the fill, or a drooping compound leaf): such sizes raise no alert and stay out of growth
# models; the tracker counts all but end_filled and drooped ones less
# (service.core.tracking.TRACKER_UNRELIABLE_FLAGS; drooped is its own verdict, set after matching)
UNTRUSTED_SIZE_FLAGS = frozenset({"border", "occluded", "too_few_points", "fit_failed", "end_filled", "drooped"})


@dataclass(frozen=True)
class LeafMeasurement:
    """One leaf's measurements in one scan. NaN values mean "could not be measured" (see flags)."""

    label: int  # mask value, or detection index + 1
    length_mm: float
    width_mm: float
    surface_length_mm: float
    area_mm2: float
    projected_area_mm2: float
    centroid_mm: tuple[float, float, float]  # in the cloud's coordinates
    normal: tuple[float, float, float]  # fitted plane's unit normal
    n_points: int
    inlier_ratio: float
    rms_mm: float
    length_sigma_mm: float
    width_sigma_mm: float
    flags: tuple[str, ...] = ()
    axis: tuple[float, float, float] = (float("nan"), float("nan"), float("nan"))  # unit, along the length

    @property
    def valid(self) -> bool:
        return not ({"too_few_points", "fit_failed"} & set(self.flags)) and bool(np.isfinite(self.length_mm))

    def to_dict(self) -> dict[str, Any]:
        return {
            "label": int(self.label),
            "length_mm": _f(self.length_mm),
            "width_mm": _f(self.width_mm),
            "surface_length_mm": _f(self.surface_length_mm),
            "area_mm2": _f(self.area_mm2),
            "projected_area_mm2": _f(self.projected_area_mm2),
            "centroid_mm": [_f(c) for c in self.centroid_mm],
            "normal": [_f(c) for c in self.normal],
            "n_points": int(self.n_points),
            "inlier_ratio": _f(self.inlier_ratio),
            "rms_mm": _f(self.rms_mm),
            "length_sigma_mm": _f(self.length_sigma_mm),
            "width_sigma_mm": _f(self.width_sigma_mm),
            "flags": list(self.flags),
            "axis": [_f(c) for c in self.axis],
        }


@dataclass(frozen=True)
class ScanMeasurement:
    """All leaves of one scan plus per-scan values."""

    leaves: tuple[LeafMeasurement, ...]
    plant_height_mm: float  # NaN when no soil/pot plane was found
    method: str
    version: str = PIPELINE_VERSION
    params: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "leaves": [leaf.to_dict() for leaf in self.leaves],
            "plant_height_mm": _f(self.plant_height_mm),
            "leaf_count": len(self.leaves),
            "method": self.method,
            "version": self.version,
            "params": self.params,
        }


def finite_or_none(x: float | None) -> float | None:
    """JSON- and database-safe float: None, NaN and inf become None."""
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


_f = finite_or_none
