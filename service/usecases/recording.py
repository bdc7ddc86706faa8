"""The recording step of persisting a scan: its observations, its plant observation, its files, its row.

Called inside the one transaction of :func:`service.usecases.persist.persist_results`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy.orm import Session

from service.core.tracking import TRACKER_VERSION, Assignment
from service.core.types import LeafMeasurement, ScanMeasurement
from service.core.types import finite_or_none as _f
from service.db.base import utcnow
from service.db.models import LeafObservation, PlantObservation, Scan, ScanFile
from service.db.repositories import observations as observations_repo

StoredFile = tuple[str, str, str, int]
"""(kind, storage key, sha256, size in bytes) of a file the pipeline wrote for a scan (a PNG)."""


def clear_results(s: Session, scan: Scan) -> None:
    """Delete any earlier results of this scan (reprocess, redelivery) before writing them again."""
    observations_repo.delete_scan_results(s, scan.id)


def observation_row(scan: Scan, m: LeafMeasurement, leaf_id: str | None, conf: float | None,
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
    )  # fmt: skip


def record_observations(s: Session, scan: Scan, result: ScanMeasurement,
                        assignments: dict[int, tuple[str, float]], matched: dict[int, Assignment]) -> None:
    """One observation row per measured leaf (linked to its track, with the tracker's flags) and the
    scan's plant observation (height, leaf count)."""
    for idx, leaf in enumerate(result.leaves):
        track_id, conf = assignments.get(idx, (None, None))
        flags = matched[idx].observation_flags(leaf.flags) if idx in matched else leaf.flags
        s.add(observation_row(scan, leaf, track_id, conf, result, flags=flags))
    s.add(
        PlantObservation(
            farm_id=scan.farm_id, plant_id=scan.plant_id, scan_id=scan.id, captured_at=scan.captured_at,
            height_mm=_f(result.plant_height_mm), leaf_count=len(result.leaves), pipeline_version=result.version,
        )
    )
    s.flush()


def record_files(scan: Scan, files: Sequence[StoredFile]) -> None:
    """Attach the pipeline's PNGs (the label image; a labelled cloud's rendered ``view``) to the scan, or
    update the rows of a reprocessed scan."""
    for kind, key, sha, size in files:
        old = next((f for f in scan.files if f.kind == kind), None)
        if old is None:
            scan.files.append(ScanFile(kind=kind, storage_key=key, sha256=sha, size_bytes=size,
                                       content_type="image/png"))
        else:
            old.sha256, old.size_bytes = sha, size


def mark_done(scan: Scan, result: ScanMeasurement, *, detector_info: dict[str, Any],
              stage_seconds: dict[str, float]) -> None:
    """The scan row after a successful run: done, its summary, and what produced it (versions as data)."""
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
    scan.stage_seconds = dict(stage_seconds)
    scan.finished_at = utcnow()
