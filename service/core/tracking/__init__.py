"""Leaf identity over weeks: match each scan's leaves to the plant's leaf tracks (pure: numpy/scipy).

One call per processed scan of one plant::

    result = track_scan(tracks, detections, scan_index=k)
    tracks = updated_tracks(tracks, detections, result, new_id=allocate_id)  # allocate_id(detection_index)

Mask labels and detection order carry no identity: a detection is matched on its 3D centroid, its leaf
plane's normal, its long axis and its size. Per scan (:mod:`.tracker`):

1. :mod:`.pose`: the robot's pose jitters between scans, so the previous->current rigid motion is
   estimated first, without correspondences;
2. :mod:`.costs`: every (detection, track) pair gets a chi-square-like cost against the track's
   prediction (a growing leaflet moves outward and up), in the plant's cylindrical directions, plus
   orientation and size-prior terms, with gates;
3. :mod:`.matching`: a one-to-one assignment with a private "new track" alternative per detection,
   refined by the neighbours' motion consensus and a pairwise order term (a left/right leaflet pair
   keeps its order);
4. :mod:`.droop`: the leaflets of a wilting compound leaf swing down (or back up) together about the
   stem, which the first pass cannot follow: the tracks it leaves over are registered in groups by a
   rotation about a horizontal axis and compete again for the left-over detections;
5. a track missed in the scan is carried along with its matched neighbours' motion.

Each match has a confidence (its likelihood share against every competing explanation of the same
detection and track), says whether the droop pass made it (``drooped``) and whether position and
orientation alone would pair it otherwise (``ambiguous``: the link rests on the size, so its size
change is no evidence of a shrink). Tracks unseen for ``inactive_after_scans`` scans become
``"inactive"``; they stay candidates and come back when seen again. Settings: :mod:`.params`; value
types (plain frozen dataclasses, JSON round trips, rebuilding a track after a manual correction):
:mod:`.types`.
"""

from service.core.tracking.costs import cost_matrix, expected_log_growth, plant_axis_point
from service.core.tracking.droop import droop_geometry, fit_axis_rotation
from service.core.tracking.matching import local_motion
from service.core.tracking.params import (
    DroopParams,
    LocalMotionParams,
    MatchingParams,
    OrientationParams,
    PairParams,
    PoseParams,
    PositionParams,
    SizeParams,
    TrackingParams,
)
from service.core.tracking.pose import estimate_rigid_transform, rotation_angle_deg, weighted_kabsch
from service.core.tracking.tracker import TRACKER_VERSION, track_scan, updated_tracks
from service.core.tracking.types import (
    TRACKER_UNRELIABLE_FLAGS,
    Assignment,
    LeafDetection,
    TrackingResult,
    TrackState,
    TrackStatus,
    Vec3,
)

__all__ = [
    "TRACKER_UNRELIABLE_FLAGS",
    "TRACKER_VERSION",
    "Assignment",
    "DroopParams",
    "LeafDetection",
    "LocalMotionParams",
    "MatchingParams",
    "OrientationParams",
    "PairParams",
    "PoseParams",
    "PositionParams",
    "SizeParams",
    "TrackState",
    "TrackStatus",
    "TrackingParams",
    "TrackingResult",
    "Vec3",
    "cost_matrix",
    "droop_geometry",
    "estimate_rigid_transform",
    "expected_log_growth",
    "fit_axis_rotation",
    "local_motion",
    "plant_axis_point",
    "rotation_angle_deg",
    "track_scan",
    "updated_tracks",
    "weighted_kabsch",
]
