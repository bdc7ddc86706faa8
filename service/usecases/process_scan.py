"""The scan pipeline: read -> detect -> measure -> track -> growth & alerts -> persist.

Called by the Celery task ``scans.process`` and by the in-process pool with the same arguments. Safe to
run twice (at-least-once delivery): a scan already done at this pipeline version is a no-op, results are
replaced inside one transaction that holds the plant's row lock, so a redelivered or duplicated task
never duplicates observations or leaf tracks. No database session is held while detecting and fitting.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from sqlalchemy import update

from service.adapters import scan_io
from service.adapters.detectors import get_detector
from service.adapters.errors import ScanFormatError
from service.adapters.fitters import measure, measure_points
from service.adapters.storage import Storage, StorageError, make_storage
from service.config import Settings
from service.core.camera_estimate import scan_camera_center
from service.core.points_view import render_view
from service.core.types import ScanMeasurement
from service.db.base import utcnow
from service.db.models import Scan
from service.db.repositories import scans as scans_repo
from service.db.session import session_scope
from service.metrics import observe_scan
from service.usecases import leases, memory
from service.usecases.alerting import SceneView, Sightline
from service.usecases.ingest_scan import FILE_FIELDS
from service.usecases.jobs import JobBuffer, is_transient
from service.usecases.persist import persist_results

log = logging.getLogger("leafgrow.pipeline")

STAGES = {  # stage -> progress percent when it starts
    "reading": 5.0,
    "detecting": 20.0,
    "measuring": 50.0,
    "tracking": 80.0,
    "alerts": 90.0,
    "done": 100.0,
}


class BadScan(ValueError):
    """The scan's files cannot be processed: permanent failure, never retried."""


@dataclass
class Timer:
    seconds: dict[str, float] = field(default_factory=dict)
    _t: float = field(default_factory=time.perf_counter)
    _stage: str | None = None

    def start(self, stage: str) -> None:
        now = time.perf_counter()
        if self._stage is not None:
            self.seconds[self._stage] = round(self.seconds.get(self._stage, 0.0) + now - self._t, 4)
        self._stage, self._t = stage, now


def mark_for_reprocess(scan: Scan) -> None:
    scan.status = "queued"
    scan.stage = "queued"
    scan.progress = 0.0
    scan.error = None
    scan.attempts = 0  # a fresh run: the crash-loop cap counts from here
    scan.lease_owner = scan.lease_expires_at = scan.last_sent_at = None
    scan.send_count = 0
    scan.updated_at = utcnow()


def _set_stage(url: str, scan_id: str, stage: str) -> None:
    """Progress of a scan being processed; never touches one a concurrent duplicate already finished."""
    with session_scope(url) as s:
        s.execute(
            update(Scan)
            .where(Scan.id == scan_id, Scan.status == "processing")
            .values(stage=stage, progress=STAGES[stage], updated_at=utcnow())
        )


OUT_OF_MEMORY = ("out of memory: processing this scan needed more than this worker's memory ceiling of "
                 "{mb:,} MB (LEAFGROW_WORKER_MAX_MEMORY_MB)")


@dataclass(frozen=True)
class _Inputs:
    keys: dict[str, str]
    units: str
    camera: dict[str, Any] | None
    farm_id: str
    options: dict[str, Any]


def run(scan_id: str, force: bool = False, *, settings: Settings, jobs: JobBuffer) -> str:
    """Process one scan. Returns the final status ('done', 'failed', 'skipped' or 'missing'). The webhook
    jobs of the alerts it opened are in ``jobs`` (committed: the caller sends them).

    The scan is taken with a lease (:mod:`service.usecases.leases`): 'skipped' when it is done, failed, or
    being processed by a live worker. The lease is renewed while it computes and released at the end. A
    transient error puts the scan back in the queue (the caller retries it); ``MemoryError`` (the
    worker's address-space ceiling) fails it once."""
    url = settings.resolved_database_url
    owner = leases.new_owner(settings)
    with session_scope(url) as s:
        scan = s.get(Scan, scan_id)
        if scan is None:
            log.info("scan %s no longer exists; nothing to do", scan_id)
            return "missing"
        dead = scan.lease_owner if leases.dead_local_owner(scan.lease_owner, settings) else None
        now = utcnow()
        if not scans_repo.take_lease(s, scan_id, owner, now, now + timedelta(seconds=settings.lease_s),
                                     force=force, dead_owner=dead):  # fmt: skip
            log.info("scan %s is %s%s; nothing to do", scan_id, scan.status,
                     " (a live worker holds its lease)" if scan.status == "processing" else "")  # fmt: skip
            return "skipped"
        s.refresh(scan)
        inputs = _Inputs(keys={f.kind: f.storage_key for f in scan.files if f.kind in FILE_FIELDS},
                         units=scan.units, camera=scan.camera, farm_id=scan.farm_id,
                         options=dict(scan.input_options or {}))  # fmt: skip  (not earlier outputs)
    try:
        with leases.Heartbeat(settings, scan_id, owner):
            return _run_taken(scan_id, inputs, settings=settings, jobs=jobs)
    except MemoryError:
        _fail(url, scan_id, OUT_OF_MEMORY.format(mb=settings.worker_max_memory_mb))
        _observe("failed", {})
        return "failed"
    except Exception as exc:
        if is_transient(exc):
            _back_to_queue(url, scan_id, owner)
        else:
            _fail(url, scan_id, f"internal error ({type(exc).__name__}): {exc}")
        raise
    finally:
        _release(url, scan_id, owner)


def _back_to_queue(url: str, scan_id: str, owner: str) -> None:
    """After a transient error: queued again and the attempt not counted (its worker did not die), so the
    caller's retry takes it at once; left to the lease running out when the database is away too."""
    try:
        with session_scope(url) as s:
            s.execute(
                update(Scan).where(Scan.id == scan_id, Scan.lease_owner == owner, Scan.status == "processing")
                .values(status="queued", stage="queued", progress=0.0, attempts=Scan.attempts - 1,
                        lease_owner=None, lease_expires_at=None, updated_at=utcnow())
            )  # fmt: skip
    except Exception as exc:  # noqa: BLE001
        leases.relinquish(owner)  # this process's retry or sweeper takes it over without waiting
        log.warning("scan %s: could not put it back in the queue (%s); its lease is given up", scan_id, exc)


def _release(url: str, scan_id: str, owner: str) -> None:
    try:
        with session_scope(url) as s:
            scans_repo.release_lease(s, scan_id, owner)
    except Exception as exc:  # noqa: BLE001 - it runs out by itself
        log.warning("scan %s: could not release its lease (%s)", scan_id, exc)


def _run_taken(scan_id: str, inputs: _Inputs, *, settings: Settings, jobs: JobBuffer) -> str:
    """Process a scan this process holds the lease of."""
    url = settings.resolved_database_url
    storage = make_storage(settings)
    keys, units, camera, farm_id, options = inputs.keys, inputs.units, inputs.camera, inputs.farm_id, inputs.options
    timer = Timer()
    timer.start("reading")
    view: np.ndarray | None = None
    try:
        with _local_files(storage, keys) as files:
            too_big = memory.over_ceiling(memory.estimate(files, camera, units=units, options=options),
                                          settings.worker_max_memory_mb)  # fmt: skip
            if too_big:
                raise BadScan(too_big)
            if _bare_points(files, camera):
                result, labels, view, detector_info = _compute_points(
                    scan_id, files, units, options, settings, timer
                )
                sightline = None
            else:
                result, labels, detector_info, sightline = _compute(scan_id, files, units, camera, settings, timer)
    except BadScan as exc:
        _fail(url, scan_id, str(exc), storage_root=str(storage.root))
        _observe("failed", timer.seconds)
        return "failed"
    except MemoryError:
        raise  # failed by run() with the ceiling in its message
    except Exception as exc:
        if is_transient(exc):
            raise  # retried with backoff by the caller; the sweeper is the last resort
        _fail(url, scan_id, f"internal error ({type(exc).__name__}): {exc}", storage_root=str(storage.root))
        raise
    timer.start("tracking")
    _set_stage(url, scan_id, "tracking")
    labels_key = f"{farm_id}/{scan_id}/labels.png"
    labels_png = _png16(labels)
    storage.put_bytes(labels_key, labels_png)
    extra_files = []
    if view is not None:  # the picture of a cloud without a colour image (dashboard, overlay)
        view_key = f"{farm_id}/{scan_id}/view.png"
        view_png = _png_rgb(view)
        storage.put_bytes(view_key, view_png)
        extra_files.append(("view", view_key, _sha(view_png), len(view_png)))
    status = persist_results(
        url, scan_id, result, detector_info=detector_info, labels_key=labels_key,
        labels_sha=_sha(labels_png), labels_size=len(labels_png),
        timer=timer, jobs=jobs, sightline=sightline, extra_files=extra_files,
    )
    _observe(status, timer.seconds)
    return status


@contextlib.contextmanager
def _local_files(storage: Storage, keys: dict[str, str]) -> Iterator[dict[str, Path]]:
    """A local path per kind for the readers: the stored files themselves, or temporary downloads of a
    bucket's objects that are removed when the reading is over. A missing file is a ``NotFound`` storage
    error (retried: the storage may be catching up)."""
    with contextlib.ExitStack() as stack:
        yield {kind: stack.enter_context(storage.open_local(key)) for kind, key in keys.items()}


def _observe(status: str, stage_seconds: dict[str, float]) -> None:
    observe_scan(status, stage_seconds)


def _compute(
    scan_id: str, files: dict[str, Any], units: str, camera: dict[str, Any] | None, settings: Settings, timer: Timer
) -> tuple[ScanMeasurement, np.ndarray, dict[str, Any], Sightline]:
    url = settings.resolved_database_url
    cam_path = files.get("camera")
    try:
        cloud = scan_io.load_scan(
            files.get("cloud"), image_path=files.get("image"), depth_path=files.get("depth"),
            camera_path=cam_path, units=units,
        )
    except ScanFormatError as exc:
        raise BadScan(str(exc)) from exc
    except FileNotFoundError as exc:
        raise StorageError(f"storage: scan file missing: {exc}") from exc
    timer.start("detecting")
    _set_stage(url, scan_id, "detecting")
    detector_info: dict[str, Any]
    if "masks" in files:
        try:
            labels = scan_io.load_labels(files["masks"], height=cloud.height, width=cloud.width)
        except ScanFormatError as exc:
            raise BadScan(str(exc)) from exc
        detector_info = {"name": "uploaded-masks", "version": None, "weights_sha256": None}
    else:
        labels = None
        if files.get("cloud") is not None:
            try:
                if scan_io.ply_point_labels(files["cloud"]) is not None:
                    cloud, labels = scan_io.load_scan_with_point_labels(
                        files["cloud"], image_path=files.get("image"), camera_path=cam_path, units=units
                    )
            except ScanFormatError as exc:
                raise BadScan(str(exc)) from exc
        if labels is not None:
            detector_info = {"name": "point-labels", "version": None, "weights_sha256": None}
        else:
            labels, detector_info = _detect(cloud, settings)
    timer.start("measuring")
    _set_stage(url, scan_id, "measuring")
    camera_center_mm = scan_camera_center(cloud)  # once: the measurement and the sight lines both use it
    result = measure(cloud, labels, method=settings.method, seed=settings.seed, camera_center_mm=camera_center_mm)

    # what the camera sees where unseen leaf tracks were, and whether it could see their places at all
    sightline = SceneView(cloud.xyz, camera_center_mm, cloud.camera)
    return result, labels, detector_info, sightline


NO_COLOUR = "no_colour"
"""Scan flag: no colour image and no colour in the cloud, so no leaves were detected (they need masks or
per-point labels); the scan is done with its plant height."""


def _bare_points(files: dict[str, Any], camera: dict[str, Any] | None) -> bool:
    """An unorganized cloud with no camera and no masks: measured from its per-point labels."""
    if files.get("cloud") is None or camera is not None or "masks" in files:
        return False
    try:
        return not scan_io.has_grid(files["cloud"], image_path=files.get("image"))
    except ScanFormatError as exc:
        raise BadScan(str(exc)) from exc
    except FileNotFoundError as exc:
        raise StorageError(f"storage: scan file missing: {exc}") from exc


def _compute_points(
    scan_id: str, files: dict[str, Any], units: str, options: dict[str, Any], settings: Settings, timer: Timer
) -> tuple[ScanMeasurement, np.ndarray, np.ndarray, dict[str, Any]]:
    """A labelled unorganized cloud: each label measured in 3D; the view replaces the camera image."""
    url = settings.resolved_database_url
    try:
        table = scan_io.read_cloud_points(files["cloud"], units=units, options=options)
    except ScanFormatError as exc:
        raise BadScan(str(exc)) from exc
    except FileNotFoundError as exc:
        raise StorageError(f"storage: scan file missing: {exc}") from exc
    if table.labels is None or not (table.labels > 0).any():
        raise BadScan("cloud: an unorganized cloud without a camera needs per-point leaf labels (none found)")
    timer.start("measuring")
    _set_stage(url, scan_id, "measuring")
    method = settings.method if settings.method != "paper" else "leafgrow"
    result = measure_points(table.xyz, table.labels, method=method, seed=settings.seed)
    params = {**result.params, "units": table.units + (" (detected)" if table.units_detected else ""),
              "label_source": table.label_source, "format": table.fmt}  # fmt: skip
    result = ScanMeasurement(leaves=result.leaves, plant_height_mm=result.plant_height_mm, method=result.method,
                             version=result.version, params=params)  # fmt: skip
    labels, view = render_view(table.xyz, table.labels, table.rgb)
    info = {"name": "point-labels", "version": None, "weights_sha256": None, "source": table.label_source}
    return result, labels, view, info


def _detect(cloud: Any, settings: Settings) -> tuple[np.ndarray, dict[str, Any]]:
    if cloud.rgb is None:
        # depth only: nothing to detect leaves in; the scan still gets its plant height
        info = {"name": "none", "version": None, "weights_sha256": None, "flags": [NO_COLOUR],
                "note": "no_colour: leaves need masks or labels"}  # fmt: skip
        return np.zeros((cloud.height, cloud.width), np.int32), info
    detector = _cached_detector(settings.detector, str(settings.detector_weights or ""), settings.detector_params)
    detections = detector.detect(cloud.rgb, cloud)
    info = detections.info()
    params = detector.info().get("params") if hasattr(detector, "info") else None
    if params is not None:  # the parameters it ran with are data too (LEAFGROW_DETECTOR_PARAMS)
        info["params"] = params
    return detections.to_label_image(), info


_DETECTORS: dict[tuple[str, str, str], Any] = {}


def _cached_detector(name: str, weights: str, params: dict[str, Any] | None = None) -> Any:
    key = (name, weights, json.dumps(params or {}, sort_keys=True))
    if key not in _DETECTORS:
        _DETECTORS[key] = get_detector(name, weights or None, params=params or None)
    return _DETECTORS[key]


def _fail(url: str, scan_id: str, message: str, *, storage_root: str | None = None) -> None:
    """Mark a scan being processed as failed (a finished duplicate is left alone)."""
    if storage_root:
        message = message.replace(storage_root.rstrip("/") + "/", "<storage>/")
    with session_scope(url) as s:
        s.execute(
            update(Scan)
            .where(Scan.id == scan_id, Scan.status == "processing")
            .values(status="failed", stage="failed", error=message[:2000], finished_at=utcnow(),
                    updated_at=utcnow())
        )
    log.warning("scan %s failed: %s", scan_id, message)


def _png16(labels: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.asarray(labels).astype(np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


def _png_rgb(rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.asarray(rgb, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()
