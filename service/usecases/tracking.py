"""The tracking step: link a scan's leaves to the plant's leaf tracks (:mod:`service.core.tracking`), keep the
track rows and their cached growth models up to date, and rebuild a track after a manual correction.

Called with the plant's row locked (:func:`service.db.repositories.plants.lock`), inside the caller's
transaction."""

from __future__ import annotations

from collections.abc import Iterable
from typing import cast

from sqlalchemy.orm import Session

from service.core.tracking import (
    TRACKER_UNRELIABLE_FLAGS,
    Assignment,
    LeafDetection,
    TrackingParams,
    TrackState,
    track_scan,
    updated_tracks,
)
from service.core.types import ScanMeasurement
from service.core.types import finite_or_none as _f
from service.db.models import Leaf, Plant, Scan
from service.db.repositories import leaves as leaves_repo
from service.db.repositories import scans as scans_repo
from service.usecases.growth_models import cached_leaf_model


def _nan(x: float | None) -> float:
    """Unknown values go to the tracker as NaN (never as 0, which would look like a real size)."""
    return float("nan") if x is None else float(x)


def _state(lf: Leaf) -> TrackState:
    nan = float("nan")
    return TrackState(
        track_id=lf.id,
        centroid_mm=tuple(_nan(c) for c in lf.centroid_mm),  # type: ignore[arg-type, union-attr]
        normal=tuple(_nan(c) for c in (lf.normal or (nan, nan, nan))),  # type: ignore[arg-type]
        length_mm=_nan(lf.length_mm), width_mm=_nan(lf.width_mm),
        last_seen_scan=lf.last_seen_scan_index,
        status=lf.status if lf.status in ("active", "inactive") else "inactive",
        axis=tuple(_nan(c) for c in (lf.axis or (nan, nan, nan))),  # type: ignore[arg-type]
    )  # fmt: skip


def track(s: Session, plant: Plant, scan: Scan, result: ScanMeasurement,
          scan_index: int) -> tuple[dict[int, tuple[str, float]], dict[int, Assignment]]:
    """Assign each valid detection to a leaf track; create new tracks. Returns index -> (leaf id, confidence),
    and index -> the tracker's assignment. ``scan_index``: the scan's
    :func:`service.db.repositories.scans.scan_index` (with the farm's ``AlertRules.visit_minutes`` the
    tracker counts visits)."""
    leaves = leaves_repo.tracks(s, plant.id)
    tracks = [_state(lf) for lf in leaves if lf.centroid_mm is not None]
    detections = [LeafDetection.from_measurement(i, m) for i, m in enumerate(result.leaves)]
    outcome = track_scan(tracks, detections, scan_index=scan_index)
    by_id = {lf.id: lf for lf in leaves}
    born: dict[int, str] = {}  # detection index -> the new leaf's id

    def new_id(detection_index: int) -> str:
        leaf = leaves_repo.add(s, plant, first_seen_at=scan.captured_at)
        by_id[leaf.id] = leaf
        born[detection_index] = leaf.id
        return leaf.id

    new_states = updated_tracks(tracks, detections, outcome, new_id)
    out: dict[int, tuple[str, float]] = {}
    state_by_id = {t.track_id: t for t in new_states}
    for a in outcome.assignments:
        tid = a.track_id if a.track_id is not None else born[a.detection_index]
        out[a.detection_index] = (tid, float(a.confidence))
    for tid, st in state_by_id.items():
        lf = by_id.get(tid)
        if lf is None:
            continue
        lf.status = st.status
        lf.centroid_mm = [_f(c) for c in st.centroid_mm]
        lf.normal = [_f(c) for c in st.normal]
        lf.length_mm = _f(st.length_mm)
        lf.width_mm = _f(st.width_mm)
        lf.axis = [_f(c) for c in st.axis]
        lf.last_seen_scan_index = int(st.last_seen_scan)
    for tid, _conf in out.values():
        lf = by_id[tid]
        if lf.first_seen_at is None or lf.first_seen_at > scan.captured_at:
            lf.first_seen_at = scan.captured_at
        if lf.last_seen_at is None or lf.last_seen_at < scan.captured_at:
            lf.last_seen_at = scan.captured_at
    return out, {a.detection_index: a for a in outcome.assignments}


def drop_empty_tracks(s: Session, plant_id: str) -> None:
    """Tracks whose every observation was replaced by a reprocess are removed (no ghost leaves)."""
    leaves_repo.drop_empty(s, plant_id)


def refresh_models(s: Session, leaf_ids: Iterable[str]) -> None:
    """Fit and cache the length growth model of the leaves this scan touched, so reading growth curves
    never waits for curve fitting (other metrics are fitted on first read and cached)."""
    leaves = {lf.id: lf for lf in leaves_repo.by_ids(s, set(leaf_ids))}
    for leaf_id, obs in leaves_repo.observations_of(s, leaves).items():
        cached_leaf_model(leaves[leaf_id], obs, "length_mm")


def rebuild_track(s: Session, leaf: Leaf, *, visit_minutes: float) -> None:
    """Rebuild a track's state from its observations after a correction, as the tracker would have left it
    (the rule in :mod:`service.core.tracking`): place and normal from the latest observation; size and
    axis from the latest one that was measured and has none of ``TRACKER_UNRELIABLE_FLAGS`` (cut off by
    the border, occluded, unmeasured); active unless unseen for ``inactive_after_scans`` scans (visits,
    with the farm's ``visit_minutes``)."""
    obs = leaves_repo.observations(s, leaf.id)
    if not obs:
        leaf.first_seen_at = leaf.last_seen_at = None
        return
    last = obs[-1]
    leaf.first_seen_at, leaf.last_seen_at = obs[0].captured_at, last.captured_at
    leaf.centroid_mm = [c if c is not None else 0.0 for c in last.centroid_mm]
    leaf.normal = cast("list[float]", list(last.normal)) if last.normal else None
    reliable = [o for o in obs if o.length_mm is not None and not (set(o.flags or ()) & TRACKER_UNRELIABLE_FLAGS)]
    sized = reliable[-1] if reliable else last
    leaf.length_mm, leaf.width_mm = sized.length_mm, sized.width_mm
    with_axis = [o for o in reliable if o.axis and all(a is not None for a in o.axis)]
    leaf.axis = list(with_axis[-1].axis or ()) if with_axis else None
    leaf.last_seen_scan_index = scans_repo.scan_index(s, leaf.plant_id, last.captured_at, visit_minutes)
    newest = scans_repo.latest_scan_index(s, leaf.plant_id, visit_minutes)  # the plant's latest scan
    unseen = newest - leaf.last_seen_scan_index
    leaf.status = "active" if unseen < TrackingParams().inactive_after_scans else "inactive"
