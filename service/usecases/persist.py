"""Writing a scan's results: leaf tracking, observations, plant height, alerts, webhook deliveries.

One short transaction with the plant's row locked (``SELECT ... FOR UPDATE`` on PostgreSQL; SQLite
serialises writers), so two workers finishing the same scan, or two scans of one plant, cannot interleave.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import replace
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from service.config import Settings
from service.core import alerts as alert_rules
from service.core.growth import as_utc
from service.core.tracking import (
    TRACKER_VERSION,
    Assignment,
    LeafDetection,
    TrackState,
    track_scan,
    updated_tracks,
)
from service.core.types import PIPELINE_VERSION, LeafMeasurement, ScanMeasurement
from service.core.types import finite_or_none as _f
from service.db.base import utcnow
from service.db.models import (
    Alert,
    Farm,
    Leaf,
    LeafObservation,
    Plant,
    PlantObservation,
    Scan,
    ScanFile,
    Webhook,
    WebhookDelivery,
)
from service.db.session import session_scope
from service.usecases.dispatch import JobBuffer, get_dispatcher

log = logging.getLogger("leafgrow.pipeline")


def _nan(x: float | None) -> float:
    """Unknown values go to the tracker as NaN (never as 0, which would look like a real size)."""
    return float("nan") if x is None else float(x)


def persist_results(
    url: str,
    scan_id: str,
    result: ScanMeasurement,
    *,
    detector_info: dict[str, Any],
    labels_key: str,
    labels_sha: str,
    labels_size: int,
    timer: Any,
    settings: Settings,
    sightline: Callable[[np.ndarray], list[str]] | None = None,
    extra_files: Sequence[tuple[str, str, str, int]] = (),
) -> str:
    """Write one scan's results in one transaction: observations, tracks, models, alerts, webhook jobs.

    ``sightline(places_mm)`` tells what the camera saw at given places of this scan (see
    :func:`service.core.visibility.line_of_sight`): a leaf track unseen here raises no
    ``leaf_disappeared`` where the camera sees a surface at the leaf's last place (the leaf, undetected),
    nor, unless the farm's rules say ``disappear_if_hidden``, where that place is hidden behind nearer
    leaves (then the alert says so). Without it the rule goes by the scan count alone."""
    jobs = JobBuffer()
    with session_scope(url) as s:
        scan = s.get(Scan, scan_id)
        if scan is None:
            return "missing"
        plant = s.execute(select(Plant).where(Plant.id == scan.plant_id).with_for_update()).scalar_one()
        s.refresh(scan)
        if scan.status == "done" and scan.pipeline_version == PIPELINE_VERSION:
            return "skipped"  # a concurrent duplicate of this task finished first
        farm = s.get(Farm, scan.farm_id)
        assert farm is not None
        rules = alert_rules.AlertRules.from_dict(farm.alert_rules or {})

        # Replace any earlier results of this scan (reprocess, redelivery).
        s.execute(delete(LeafObservation).where(LeafObservation.scan_id == scan.id))
        s.execute(delete(PlantObservation).where(PlantObservation.scan_id == scan.id))
        s.flush()

        # the scan's place in its plant's sequence (of visits, with visit_minutes): the tracker and the
        # leaf_disappeared rule both count from it
        from service.usecases.process_scan import plant_scan_index

        scan_index = plant_scan_index(s, plant.id, scan.captured_at, rules.visit_minutes)
        assignments, matched = _track(s, plant, scan, result, scan_index)
        for idx, leaf in enumerate(result.leaves):
            track_id, conf = assignments.get(idx, (None, None))
            flags = matched[idx].observation_flags(leaf.flags) if idx in matched else leaf.flags
            s.add(_observation(scan, leaf, track_id, conf, result, flags=flags))
        s.add(
            PlantObservation(
                farm_id=scan.farm_id, plant_id=plant.id, scan_id=scan.id, captured_at=scan.captured_at,
                height_mm=_f(result.plant_height_mm), leaf_count=len(result.leaves), pipeline_version=result.version,
            )
        )
        s.flush()
        _drop_empty_tracks(s, plant.id)
        _refresh_models(s, {tid for tid, _ in assignments.values()})

        timer.start("alerts")
        drooped_leaves = {assignments[i][0] for i, a in matched.items() if a.drooped}
        new_alerts = _alerts(s, farm, plant, scan, rules, scan_index, assignments, sightline, drooped_leaves)
        for alert in new_alerts:
            for hook in s.scalars(select(Webhook).where(Webhook.farm_id == farm.id, Webhook.active.is_(True))):
                d = WebhookDelivery(farm_id=farm.id, webhook_id=hook.id, alert_id=alert.id)
                s.add(d)
                s.flush()
                jobs.add("webhooks.deliver", d.id)

        for kind, key, sha, size in (("labels", labels_key, labels_sha, labels_size), *extra_files):
            old = next((f for f in scan.files if f.kind == kind), None)
            if old is None:
                scan.files.append(ScanFile(kind=kind, storage_key=key, sha256=sha, size_bytes=size,
                                           content_type="image/png"))
            else:
                old.sha256, old.size_bytes = sha, size
        timer.start("done")
        scan.status = "done"
        scan.stage = "done"
        scan.progress = 100.0
        scan.error = None
        scan.leaf_count = len(result.leaves)
        scan.plant_height_mm = _f(result.plant_height_mm)
        scan.pipeline_version = result.version
        scan.method = result.method
        scan.params = {**result.params, "tracker_version": TRACKER_VERSION}  # which tracker linked it
        scan.detector = detector_info
        scan.stage_seconds = dict(timer.seconds)
        scan.finished_at = utcnow()
    jobs.flush(get_dispatcher(settings))
    return "done"


def _observation(scan: Scan, m: LeafMeasurement, leaf_id: str | None, conf: float | None,
                 result: ScanMeasurement, *, flags: Sequence[str] | None = None) -> LeafObservation:
    """The observation row of measured leaf ``m``; ``flags``: those to store (default: the measurement's;
    the tracker may add ``drooped`` and ``ambiguous``, :meth:`service.core.tracking.Assignment.observation_flags`)."""
    return LeafObservation(
        farm_id=scan.farm_id, plant_id=scan.plant_id, scan_id=scan.id, leaf_id=leaf_id,
        captured_at=scan.captured_at, label=int(m.label), length_mm=_f(m.length_mm), width_mm=_f(m.width_mm),
        surface_length_mm=_f(m.surface_length_mm), area_mm2=_f(m.area_mm2),
        projected_area_mm2=_f(m.projected_area_mm2), length_sigma_mm=_f(m.length_sigma_mm),
        width_sigma_mm=_f(m.width_sigma_mm), centroid_mm=[_f(c) for c in m.centroid_mm],
        normal=[_f(c) for c in m.normal], axis=[_f(c) for c in m.axis], n_points=int(m.n_points), inlier_ratio=_f(m.inlier_ratio),
        rms_mm=_f(m.rms_mm), flags=list(m.flags if flags is None else flags), match_confidence=conf,
        method=result.method,
        pipeline_version=result.version,
    )


def _track(s: Session, plant: Plant, scan: Scan, result: ScanMeasurement,
           scan_index: int) -> tuple[dict[int, tuple[str, float]], dict[int, Assignment]]:
    """Assign each valid detection to a leaf track; create new tracks. Returns index -> (leaf id, confidence),
    and index -> the tracker's assignment. ``scan_index``: the scan's :func:`plant_scan_index` (with the farm's
    ``AlertRules.visit_minutes`` the tracker counts visits)."""
    leaves = list(s.scalars(select(Leaf).where(Leaf.plant_id == plant.id, Leaf.status != "merged")))
    nan = float("nan")
    tracks = [
        TrackState(
            track_id=lf.id,
            centroid_mm=tuple(_nan(c) for c in lf.centroid_mm),  # type: ignore[arg-type, union-attr]
            normal=tuple(_nan(c) for c in (lf.normal or (nan, nan, nan))),  # type: ignore[arg-type]
            length_mm=_nan(lf.length_mm), width_mm=_nan(lf.width_mm),
            last_seen_scan=lf.last_seen_scan_index,
            status=lf.status if lf.status in ("active", "inactive") else "inactive",
            axis=tuple(_nan(c) for c in (lf.axis or (nan, nan, nan))),  # type: ignore[arg-type]
        )
        for lf in leaves
        if lf.centroid_mm is not None
    ]
    detections = [LeafDetection.from_measurement(i, m) for i, m in enumerate(result.leaves)]
    outcome = track_scan(tracks, detections, scan_index=scan_index)
    by_id = {lf.id: lf for lf in leaves}
    born: dict[int, str] = {}  # detection index -> the new leaf's id

    def new_id(detection_index: int) -> str:
        leaf = Leaf(farm_id=plant.farm_id, plant_id=plant.id, number=plant.next_leaf_number, status="active",
                    first_seen_at=scan.captured_at)
        plant.next_leaf_number += 1
        s.add(leaf)
        s.flush()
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


def _refresh_models(s: Session, leaf_ids: set[str]) -> None:
    """Fit and cache the length growth model of the leaves this scan touched, so reading growth curves
    never waits for curve fitting (other metrics are fitted on first read and cached)."""
    from service.usecases.reports import cached_leaf_model

    for leaf_id in leaf_ids:
        leaf = s.get(Leaf, leaf_id)
        if leaf is None:
            continue
        obs = list(s.scalars(select(LeafObservation).where(LeafObservation.leaf_id == leaf_id)
                             .order_by(LeafObservation.captured_at)))
        cached_leaf_model(leaf, obs, "length_mm")


def _drop_empty_tracks(s: Session, plant_id: str) -> None:
    """Tracks whose every observation was replaced by a reprocess are removed (no ghost leaves)."""
    has_obs = select(LeafObservation.id).where(LeafObservation.leaf_id == Leaf.id).exists()
    for leaf in s.scalars(select(Leaf).where(Leaf.plant_id == plant_id, ~has_obs, Leaf.status != "merged")):
        s.delete(leaf)
    s.flush()


def series_for_leaf(s: Session, leaf_id: str, metric: str = "length_mm") -> list[alert_rules.SeriesPoint]:
    sigma_col = "width_sigma_mm" if metric == "width_mm" else "length_sigma_mm"
    rows = s.scalars(
        select(LeafObservation).where(LeafObservation.leaf_id == leaf_id).order_by(LeafObservation.captured_at)
    )
    return [
        alert_rules.SeriesPoint(
            scan_id=o.scan_id, captured_at=o.captured_at,
            value_mm=float("nan") if getattr(o, metric) is None else float(getattr(o, metric)),
            sigma_mm=float(getattr(o, sigma_col) or 0.0), flags=tuple(o.flags or ()),
            width_mm=float(o.width_mm) if metric == "length_mm" and o.width_mm is not None else float("nan"),
        )
        for o in rows
    ]


def open_alert(s: Session, *, farm_id: str, plant_id: str | None, leaf_id: str | None, scan_id: str | None,
               cand: Any) -> Alert | None:
    """Create an alert unless one is already open for the same leaf (or plant) and kind (no flicker)."""
    key = f"{cand.kind}:{leaf_id or plant_id or farm_id}"
    exists = s.scalar(select(Alert.id).where(Alert.farm_id == farm_id, Alert.dedupe_key == key,
                                             Alert.status == "open"))
    if exists is not None:
        return None
    alert = Alert(farm_id=farm_id, plant_id=plant_id, leaf_id=leaf_id, scan_id=scan_id or cand.scan_id,
                  kind=cand.kind, dedupe_key=key, status="open", message=cand.message,
                  evidence=_jsonable(cand.evidence))
    s.add(alert)
    s.flush()
    return alert


def _jsonable(obj: Any) -> Any:
    import math

    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, datetime):
        return obj.isoformat()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "item"):
        return _jsonable(obj.item())
    return obj


def _alerts(s: Session, farm: Farm, plant: Plant, scan: Scan, rules: Any, scan_index: int,
            assignments: dict[int, tuple[str, float]],
            sightline: Callable[[np.ndarray], list[str]] | None = None,
            drooped_leaves: set[str] | None = None) -> list[Alert]:
    from service.usecases.process_scan import latest_scan_index

    created: list[Alert] = []
    for leaf_id in sorted({tid for tid, _ in assignments.values()}):
        for cand in alert_rules.evaluate_leaf(series_for_leaf(s, leaf_id), rules):
            if cand.scan_id != scan.id:
                continue  # only alerts about this scan's observation
            a = open_alert(s, farm_id=farm.id, plant_id=plant.id, leaf_id=leaf_id, scan_id=scan.id, cand=cand)
            if a:
                created.append(a)
    heights = [
        alert_rules.SeriesPoint(scan_id=o.scan_id, captured_at=o.captured_at,
                                value_mm=float("nan") if o.height_mm is None else o.height_mm, sigma_mm=2.0, flags=())
        for o in s.scalars(select(PlantObservation).where(PlantObservation.plant_id == plant.id)
                           .order_by(PlantObservation.captured_at))
    ]
    if drooped_leaves:
        # one plant-level alert; the evidence names the leaves (L<number>) and keeps their ids
        named = {lf.id: f"L{lf.number}" for lf in s.scalars(select(Leaf).where(Leaf.id.in_(drooped_leaves)))}
        for cand in alert_rules.evaluate_wilting(sorted(named.values()), rules, scan_id=scan.id,
                                                 captured_at=scan.captured_at):
            cand.evidence["leaf_ids"] = sorted(named)
            a = open_alert(s, farm_id=farm.id, plant_id=plant.id, leaf_id=None, scan_id=scan.id, cand=cand)
            if a:
                created.append(a)
    for cand in alert_rules.evaluate_height(heights, rules):
        if cand.scan_id == scan.id:
            a = open_alert(s, farm_id=farm.id, plant_id=plant.id, leaf_id=None, scan_id=scan.id, cand=cand)
            if a:
                created.append(a)
    touched = {tid for tid, _ in assignments.values()}
    latest = scan_index >= latest_scan_index(s, plant.id, rules.visit_minutes)
    if latest:
        seen = dict(s.execute(select(LeafObservation.leaf_id, func.count()).where(
            LeafObservation.plant_id == plant.id, LeafObservation.leaf_id.is_not(None))
            .group_by(LeafObservation.leaf_id)).tuples().all())
        # one alert per disappearance: none for a leaf already reported gone since it was last seen (even if
        # that alert was acknowledged), and the verdict is looked for in the first few scans of its absence
        reported = {lid: at for lid, at in s.execute(
            select(Alert.leaf_id, func.max(Alert.created_at)).where(
                Alert.plant_id == plant.id, Alert.kind == "leaf_disappeared").group_by(Alert.leaf_id)).tuples()}
        gone: list[tuple[Leaf, Any]] = []
        for leaf in s.scalars(select(Leaf).where(Leaf.plant_id == plant.id, Leaf.status != "merged")):
            if leaf.id in touched or scan_index - leaf.last_seen_scan_index > rules.disappear_after_scans + 2:
                continue
            last_report = reported.get(leaf.id)
            if last_report is not None and (leaf.last_seen_at is None or
                                            as_utc(last_report) >= as_utc(leaf.last_seen_at)):
                continue
            for cand in alert_rules.evaluate_disappearance(leaf.last_seen_scan_index, scan_index, rules,
                                                           track_id=f"L{leaf.number}", times_seen=seen.get(leaf.id, 0)):
                gone.append((leaf, cand))
        if gone and sightline is not None:
            places = np.array([[_nan(c) for c in (leaf.centroid_mm or (None, None, None))] for leaf, _ in gone])
            sights = sightline(places)
            kept = []
            for (leaf, cand), sight in zip(gone, sights, strict=True):
                if sight == "surface":
                    continue  # the camera sees a surface right there: most likely the leaf, undetected
                if sight == "hidden" and not rules.disappear_if_hidden:
                    continue  # its place is behind nearer leaves now: it may well still be there
                cand.evidence["line_of_sight"] = sight
                if sight == "hidden":
                    cand = replace(cand, message=cand.message + "; its place is hidden behind other leaves now, "
                                   "so it may still be there")
                kept.append((leaf, cand))
            gone = kept
        for leaf, cand in gone:
            a = open_alert(s, farm_id=farm.id, plant_id=plant.id, leaf_id=leaf.id, scan_id=scan.id, cand=cand)
            if a:
                created.append(a)
    return created
