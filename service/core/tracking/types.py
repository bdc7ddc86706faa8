"""The tracker's value types: track states, detections, matches and per-scan results.

Plain frozen dataclasses of floats, strings and tuples with ``to_dict`` / ``from_dict`` (JSON-safe: NaN
as null), so that track states can be stored between scans.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from service.core.types import UNTRUSTED_SIZE_FLAGS, LeafMeasurement

Vec3 = tuple[float, float, float]
TrackStatus = Literal["active", "inactive"]

NAN3: Vec3 = (math.nan, math.nan, math.nan)
BIG = 1e9  # stands for "not allowed" in the cost matrices given to linear_sum_assignment
# Flags under which a detection's size is not trusted for matching (cut off at the border or partly
# hidden). An ``end_filled`` size still counts here (unlike in the alert rules); ``drooped`` is the
# tracker's own verdict on a match (Assignment.drooped), not a measurement flag.
TRACKER_UNRELIABLE_FLAGS = UNTRUSTED_SIZE_FLAGS - {"end_filled", "drooped"}


def vec3(v: Sequence[float] | np.ndarray) -> Vec3:
    """``v`` (3,) as a tuple of floats."""
    a = np.asarray(v, dtype=float).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True)
class TrackState:
    """What the tracker remembers about one leaf track (in the frame of the plant's latest scan).

    centroid_mm : (3,) mm; normal : (3,) unit vector (sign is not meaningful);
    length_mm, width_mm : latest reliable size, mm (NaN when never measured);
    last_seen_scan : index (in the plant's scan sequence) of the last scan the leaf was seen in.

    The tracker keeps every track state in the frame of the plant's latest scan (``updated_tracks``
    moves unmatched tracks by the estimated transform). After a manual correction in the database
    (merge, split, relink of observations), rebuild the state from the track's **latest** observation:
    ``centroid_mm`` and ``normal`` from that observation (in that scan's frame, the frame the next scan
    is compared against when that scan is the plant's latest; otherwise use the latest scan's
    observation or move it with the stored transforms), ``length_mm``/``width_mm`` from the latest
    observation that was valid and has none of ``TRACKER_UNRELIABLE_FLAGS``, ``axis`` from the latest
    such observation that has one (else NaN), ``last_seen_scan`` = that observation's scan index, and
    ``status`` = ``"active"`` if ``latest_scan_index - last_seen_scan < inactive_after_scans`` else
    ``"inactive"``. No other history is kept in a track state, so a rebuilt state is exactly what the
    tracker would have produced.
    """

    track_id: str
    centroid_mm: Vec3
    normal: Vec3
    length_mm: float
    width_mm: float
    last_seen_scan: int
    status: TrackStatus = "active"
    axis: Vec3 = NAN3  # leaf's long (base-tip) direction, unit, sign-less; NaN when unknown

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["centroid_mm"] = list(self.centroid_mm)
        d["normal"] = list(self.normal)
        d["axis"] = [x if math.isfinite(x) else None for x in self.axis]
        for k in ("length_mm", "width_mm"):
            d[k] = d[k] if math.isfinite(d[k]) else None  # JSON-safe
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrackState:
        status = str(d.get("status", "active"))
        if status not in ("active", "inactive"):
            raise ValueError(f"bad track status {status!r}")
        return cls(
            track_id=str(d["track_id"]),
            centroid_mm=vec3(d["centroid_mm"]),
            normal=vec3(d["normal"]),
            length_mm=float(d["length_mm"]) if d.get("length_mm") is not None else math.nan,
            width_mm=float(d["width_mm"]) if d.get("width_mm") is not None else math.nan,
            last_seen_scan=int(d["last_seen_scan"]),
            status="active" if status == "active" else "inactive",
            axis=vec3([math.nan if x is None else x for x in d.get("axis") or NAN3]),
        )


@dataclass(frozen=True)
class LeafDetection:
    """One leaf found in the new scan. ``index`` is the caller's key (e.g. position in the scan's leaves).

    centroid_mm : (3,) mm in the new scan's cloud frame; normal : (3,) unit vector;
    valid : the leaf was measured (size usable); flags : the measurement's quality flags
    (``border``/``occluded`` make the size unreliable for matching and for the track state);
    axis : optional (3,) unit vector along the leaf's length (base->tip or the in-plane major axis,
    sign ignored; ``LeafMeasurement.axis``); it separates neighbouring leaflets (e.g. the left/right
    pair of a compound leaf) far better than the normal does. On a cut-off/hidden detection it is
    the visible part's axis and counts less (``OrientationParams.axis_unreliable_weight``).
    """

    index: int
    centroid_mm: Vec3
    normal: Vec3
    length_mm: float
    width_mm: float
    valid: bool = True
    flags: tuple[str, ...] = ()
    axis: Vec3 = NAN3  # optional: leaf's long direction (unit, sign-less), a strong identity cue

    @classmethod
    def from_measurement(cls, index: int, m: LeafMeasurement) -> LeafDetection:
        return cls(
            index=int(index),
            centroid_mm=vec3(m.centroid_mm),
            normal=vec3(m.normal),
            length_mm=float(m.length_mm),
            width_mm=float(m.width_mm),
            valid=bool(m.valid),
            flags=tuple(m.flags),
            axis=vec3(m.axis),
        )

    @property
    def size_reliable(self) -> bool:
        return (
            self.valid and not (TRACKER_UNRELIABLE_FLAGS & set(self.flags)) and math.isfinite(self.length_mm)
        )

    @property
    def locatable(self) -> bool:
        return bool(np.isfinite(self.centroid_mm).all())


@dataclass(frozen=True)
class Assignment:
    """detection_index -> track_id (None: start a new track), confidence 0..1, cost (chi-square-like)."""

    detection_index: int
    track_id: str | None
    confidence: float
    cost: float
    drooped: bool = False  # matched through the droop pass (its compound leaf swung with its neighbours)
    # by position and orientation alone another track or detection fits better (by more than
    # MatchingParams.ambiguous_margin): the link rests on the size terms, so a size change along it is
    # no evidence of a shrink
    ambiguous: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def observation_flags(self, flags: Sequence[str]) -> tuple[str, ...]:
        """The flags to store with the matched observation: its measurement's ``flags``, plus ``drooped``
        when the droop pass made this match and ``ambiguous`` when its identity is ambiguous by geometry."""
        extra = (("drooped",) if self.drooped else ()) + (("ambiguous",) if self.ambiguous else ())
        return (*flags, *extra)


@dataclass
class TrackingResult:
    """Outcome of one :func:`~service.core.tracking.tracker.track_scan` call.

    transform : (4, 4) float, estimated rigid motion previous-frame -> current-frame (p_cur = T @ p_prev).
    assignments : one per locatable detection (finite centroid).
    skipped_detections : indices of detections that cannot be placed (no finite centroid) or that are
        unmeasured and matched nothing (they start no track).
    unmatched_tracks : ids of tracks not seen in this scan.
    """

    assignments: list[Assignment]
    transform: np.ndarray
    unmatched_tracks: list[str]
    scan_index: int
    skipped_detections: list[int] = field(default_factory=list)
    n_transform_inliers: int = 0
    inactive_after_scans: int = 2
    # unmatched track id -> (3,) mm extra displacement (current frame) from its neighbours' motion
    # (``MatchingParams.gap_carry_motion``), applied by :func:`~service.core.tracking.tracker.updated_tracks`
    carried_mm: dict[str, Vec3] = field(default_factory=dict)

    def track_of(self, detection_index: int) -> str | None:
        for a in self.assignments:
            if a.detection_index == detection_index:
                return a.track_id
        return None

    def to_dict(self) -> dict[str, Any]:
        return {
            "assignments": [a.to_dict() for a in self.assignments],
            "transform": np.asarray(self.transform, dtype=float).tolist(),
            "unmatched_tracks": list(self.unmatched_tracks),
            "scan_index": int(self.scan_index),
            "skipped_detections": list(self.skipped_detections),
            "n_transform_inliers": int(self.n_transform_inliers),
            "inactive_after_scans": int(self.inactive_after_scans),
            "carried_mm": {k: list(v) for k, v in self.carried_mm.items()},
        }
