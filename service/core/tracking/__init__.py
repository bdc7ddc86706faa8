"""Leaf identity over weeks: match each scan's leaves to the plant's leaf tracks (pure: numpy/scipy).

One call per processed scan of one plant::

    result = track_scan(tracks, detections, scan_index=k)
    tracks = updated_tracks(tracks, detections, result, new_id=allocate_id)  # allocate_id(detection_index)

Mask labels and detection order carry no identity: a detection is matched on its 3D centroid, its leaf
plane's normal, its long axis and its size. Per scan:

1. pose: the robot's pose jitters between scans, so the previous->current rigid motion is estimated
   first, without correspondences (:func:`estimate_rigid_transform`);
2. costs: every (detection, track) pair gets a chi-square-like cost against the track's prediction (a
   growing leaflet moves outward and up), in the plant's cylindrical directions, plus orientation and
   size-prior terms, with gates (:func:`cost_matrix`);
3. matching: a one-to-one assignment with a private "new track" alternative per detection, refined by
   the neighbours' motion consensus (:func:`local_motion`) and a pairwise order term (a left/right
   leaflet pair keeps its order);
4. droop: the leaflets of a wilting compound leaf swing down (or back up) together about the stem,
   which the first pass cannot follow: the tracks it leaves over are registered in groups by a rotation
   about a horizontal axis and compete again for the left-over detections;
5. a track missed in the scan is carried along with its matched neighbours' motion.

Each match has a confidence (its likelihood share against every competing explanation of the same
detection and track), says whether the droop pass made it (``drooped``) and whether position and
orientation alone would pair it otherwise (``ambiguous``: the link rests on the size, so its size
change is no evidence of a shrink). Tracks unseen for ``inactive_after_scans`` scans become
``"inactive"``; they stay candidates and come back when seen again. Track states are plain frozen
dataclasses in the frame of the plant's latest scan (see :class:`TrackState` for rebuilding one after a
manual correction).
"""

from service.core.tracking.tracker import (
    TRACKER_UNRELIABLE_FLAGS,
    TRACKER_VERSION,
    Assignment,
    LeafDetection,
    TrackingParams,
    TrackingResult,
    TrackState,
    TrackStatus,
    Vec3,
    _pair_refine,
    _solve,
    cost_matrix,
    droop_geometry,
    estimate_rigid_transform,
    expected_log_growth,
    fit_axis_rotation,
    local_motion,
    plant_axis_point,
    rotation_angle_deg,
    track_scan,
    updated_tracks,
    weighted_kabsch,
)

__all__ = [
    "TRACKER_UNRELIABLE_FLAGS",
    "TRACKER_VERSION",
    "Assignment",
    "LeafDetection",
    "TrackState",
    "TrackStatus",
    "TrackingParams",
    "TrackingResult",
    "Vec3",
    "_pair_refine",
    "_solve",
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
