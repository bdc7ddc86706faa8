"""Scan upload (streamed multipart), status, per-scan leaves, delete and reprocess."""

from __future__ import annotations

import math
from typing import Any

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response, StreamingResponse
from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError

from service.adapters.storage import NotFound
from service.api.deps import Admin, Principal, Reader, ReaderOrUploader, Uploader
from service.api.errors import ApiError, not_found
from service.api.schemas import ObservationList, ObservationOut, ScanAccepted, ScanFileOut, ScanOut
from service.db.models import LeafObservation, Plant, Scan
from service.db.repositories import scans as scans_repo
from service.usecases import ingest_scan
from service.usecases.multipart import receive_form

router = APIRouter(tags=["scans"])

_UPLOAD_FIELDS = {
    "cloud": {"type": "string", "format": "binary",
              "description": "point cloud: PLY (organized or not), PCD, or x y z text; a cloud with no image grid "
              "and no camera needs per-point leaf labels"},
    "image": {"type": "string", "format": "binary", "description": "colour image, PNG or JPEG"},
    "masks": {"type": "string", "format": "binary", "description": "16-bit instance PNG (0 = background)"},
    "depth": {"type": "string", "format": "binary", "description": "16-bit depth PNG in mm (with camera)"},
    "camera": {"type": "string", "format": "binary", "description": "camera JSON: fx fy cx cy width height pose"},
    "captured_at": {"type": "string", "format": "date-time", "description": "ISO 8601, UTC if no offset"},
    "units": {"type": "string", "enum": ["mm", "m"],
              "description": "cloud units; not given: mm for camera clouds, detected for point tables"},
    "columns": {"type": "string", "description": "text clouds: column names, e.g. x,y,z,r,g,b,class,instance"},
    "label_property": {"type": "string", "description": "the per-point leaf label property or column"},
    "label_from": {"type": "string", "description": "leaf rule, e.g. class=3:instance (class 3, one leaf per instance)"},
}
_UPLOAD_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"description": "identical re-upload or repeated Idempotency-Key: the existing scan", "model": ScanAccepted},
    202: {"description": "accepted and queued", "model": ScanAccepted},
    404: {"description": "plant not found"},
    413: {"description": "a file is larger than the limit"},
    415: {"description": "unsupported file type"},
    422: {"description": "invalid file or field"},
    429: {"description": "too many uploads"},
}


def _openapi(required: list[str], extra: dict[str, Any] | None = None) -> dict[str, Any]:
    props = dict(_UPLOAD_FIELDS, **(extra or {}))
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
        "type": "object", "properties": props, "required": required}}}}}


def scan_out(scan: Scan, plant_code: str | None = None) -> ScanOut:
    return ScanOut(
        id=scan.id, plant_id=scan.plant_id, plant_code=plant_code, captured_at=scan.captured_at,
        status=scan.status, stage=scan.stage, progress=round(scan.progress, 1), error=scan.error,
        leaf_count=scan.leaf_count, plant_height_mm=scan.plant_height_mm, pipeline_version=scan.pipeline_version,
        method=scan.method, detector=scan.detector, params=scan.params, stage_seconds=scan.stage_seconds,
        attempts=scan.attempts, flags=list((scan.detector or {}).get("flags") or []), units=scan.units,
        input_options=scan.input_options,
        files=[ScanFileOut(kind=f.kind, sha256=f.sha256, size_bytes=f.size_bytes, content_type=f.content_type)
               for f in scan.files if f.kind in ingest_scan.FILE_FIELDS],
        created_at=scan.created_at, updated_at=scan.updated_at, finished_at=scan.finished_at,
    )


def get_scan(p: Principal, scan_id: str) -> Scan:
    scan = p.session.get(Scan, scan_id)
    if scan is None or scan.farm_id != p.farm.id:
        raise not_found("scan")
    return scan


def _rate_limit(p: Principal) -> None:
    state = p.uow.state
    limit = state.settings.upload_rate_per_minute
    wait_s = state.rate_limiter.hit(p.key.id, limit)
    if wait_s is not None:
        raise ApiError(429, f"too many uploads: at most {limit} per minute per key; retry in {math.ceil(wait_s)} s",
                       headers={"Retry-After": str(max(1, math.ceil(wait_s)))})


async def _upload(request: Request, p: Principal, plant_id: str | None) -> Response:
    _rate_limit(p)
    state = p.uow.state
    form = await receive_form(
        request.headers.get("content-type", ""), request.stream(), state.storage,
        file_fields=ingest_scan.FILE_FIELDS, limit_bytes=state.settings.max_upload_bytes,
    )
    try:
        scan, created = await run_in_threadpool(_ingest, p, plant_id, form, request.headers.get("idempotency-key"))
    finally:
        form.discard()  # whatever was not moved into storage
    body = ScanAccepted(id=scan.id, status=scan.status, status_url=f"/api/v1/scans/{scan.id}")
    return JSONResponse(body.model_dump(), status_code=202 if created else 200,
                        headers={"Location": body.status_url})


def _ingest(p: Principal, plant_id: str | None, form: Any, idem: str | None) -> tuple[Scan, bool]:
    s = p.session
    if plant_id is not None:
        plant = s.get(Plant, plant_id)
        if plant is None or plant.farm_id != p.farm.id:
            raise not_found("plant")
    else:
        code = (form.fields.get("plant_code") or "").strip()
        if not code:
            raise ApiError(422, "plant_code: required", field="plant_code")
        plant = s.scalar(select(Plant).where(Plant.farm_id == p.farm.id, Plant.code == code))
        if plant is None:
            if not p.farm.auto_create_plants:
                raise ApiError(404, f"plant_code: no plant {code!r} and this farm does not create plants on upload",
                               field="plant_code")
            if len(code) > 100:
                raise ApiError(422, "plant_code: at most 100 characters", field="plant_code")
            plant = Plant(farm_id=p.farm.id, code=code)
            s.add(plant)
            s.flush()
    if idem is not None and len(idem) > 200:
        raise ApiError(422, "Idempotency-Key: at most 200 characters")
    try:
        return ingest_scan.create_scan(s, p.uow.state.storage, p.uow.jobs, farm=p.farm, plant=plant, form=form,
                                       idempotency_key=idem,
                                       limits=ingest_scan.UploadLimits.from_settings(p.uow.state.settings))
    except IntegrityError:
        # A concurrent identical upload won the race: answer with its scan.
        s.rollback()
        p.uow.jobs.clear()
        for prefix in s.info.pop("on_rollback_delete", []):
            p.uow.state.storage.delete_prefix(prefix)
        captured_at = ingest_scan.parse_captured_at(form.fields.get("captured_at"))
        existing = ingest_scan.find_existing(s, p.farm, plant, ingest_scan.content_hash(form, captured_at), idem)
        if existing is None:
            raise
        return existing, False


@router.post("/plants/{plant_id}/scans", status_code=202, responses=_UPLOAD_RESPONSES,
             openapi_extra=_openapi(["captured_at"]), response_model=ScanAccepted)
async def upload_scan(plant_id: str, request: Request, p: Uploader) -> Response:
    """Upload one scan of a plant (multipart). Streams to storage; answers 202 at once."""
    return await _upload(request, p, plant_id)


@router.post("/scans", status_code=202, responses=_UPLOAD_RESPONSES, response_model=ScanAccepted,
             openapi_extra=_openapi(["captured_at", "plant_code"],
                                    {"plant_code": {"type": "string", "description": "the plant's code"}}))
async def upload_scan_by_code(request: Request, p: Uploader) -> Response:
    """For robots: the plant is named by ``plant_code`` (created when the farm allows it)."""
    return await _upload(request, p, None)


@router.get("/scans/{scan_id}", response_model=ScanOut, responses={404: {"description": "not found"}})
def show_scan(scan_id: str, p: ReaderOrUploader) -> ScanOut:
    scan = get_scan(p, scan_id)
    plant = p.session.get(Plant, scan.plant_id)
    return scan_out(scan, plant.code if plant else None)


def observation_out(o: LeafObservation, number: int | None) -> ObservationOut:
    return ObservationOut(
        id=o.id, scan_id=o.scan_id, leaf_id=o.leaf_id, leaf_number=number, label=o.label,
        captured_at=o.captured_at, length_mm=o.length_mm, width_mm=o.width_mm,
        surface_length_mm=o.surface_length_mm, area_mm2=o.area_mm2, projected_area_mm2=o.projected_area_mm2,
        length_sigma_mm=o.length_sigma_mm, width_sigma_mm=o.width_sigma_mm, centroid_mm=o.centroid_mm,
        normal=o.normal, n_points=o.n_points, inlier_ratio=o.inlier_ratio, rms_mm=o.rms_mm, flags=o.flags or [],
        match_confidence=o.match_confidence, method=o.method, pipeline_version=o.pipeline_version,
    )


@router.get("/scans/{scan_id}/leaves", response_model=ObservationList, responses={404: {"description": "not found"}})
def scan_leaves(scan_id: str, p: Reader) -> ObservationList:
    scan = get_scan(p, scan_id)
    return ObservationList(items=[observation_out(o, n) for o, n in scans_repo.scan_observations(p.session, scan.id)])


@router.get("/scans/{scan_id}/files/{kind}",
            responses={200: {"content": {"application/octet-stream": {}}, "description": "the file's bytes"},
                       404: {"description": "not found"}},
            response_class=StreamingResponse)
def scan_file(scan_id: str, kind: str, p: Reader) -> StreamingResponse:
    """Download a stored file of the scan: cloud, image, masks, depth, camera, or the pipeline's
    ``labels`` (16-bit PNG of the masks that were measured). Streamed from the storage (local files or
    the bucket) in chunks, never read whole into memory."""
    scan = get_scan(p, scan_id)
    f = next((f for f in scan.files if f.kind == kind), None)
    if f is None:
        raise not_found(f"file {kind!r} of this scan")
    try:
        download = p.uow.state.storage.stream(f.storage_key)
    except NotFound:
        raise not_found(f"file {kind!r} of this scan") from None
    return StreamingResponse(download, media_type=f.content_type, headers={"Content-Length": str(download.size)})


@router.delete("/scans/{scan_id}", status_code=204, responses={404: {"description": "not found"}})
def delete_scan(scan_id: str, p: Admin) -> Response:
    scan = get_scan(p, scan_id)
    prefix = f"{scan.farm_id}/{scan.id}"
    p.session.execute(delete(LeafObservation).where(LeafObservation.scan_id == scan.id))
    p.session.delete(scan)
    p.session.flush()
    p.session.info.setdefault("after_commit_delete", []).append(prefix)  # files go after the commit
    return Response(status_code=204)


@router.post("/scans/{scan_id}/reprocess", status_code=202, response_model=ScanAccepted,
             responses={404: {"description": "not found"}, 409: {"description": "scan is being processed"}})
def reprocess_scan(scan_id: str, p: Admin) -> ScanAccepted:
    """Run the scan again with the current pipeline version (results are replaced, never duplicated)."""
    from service.usecases.process_scan import mark_for_reprocess

    scan = get_scan(p, scan_id)
    mark_for_reprocess(scan)
    p.uow.jobs.add("scans.process", scan.id, True)
    return ScanAccepted(id=scan.id, status=scan.status, status_url=f"/api/v1/scans/{scan.id}")
