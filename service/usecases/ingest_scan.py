"""Accepting a scan upload: validate every file, store it durably, create the ``queued`` scan row.

Order matters for "no lost scans, no partial writes": files are streamed to temp files (multipart.py),
validated, renamed under their final keys, then the row is committed; if anything fails before the commit
the stored files are deleted again. The job is enqueued only after the commit (JobBuffer).
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.adapters.storage import Storage
from service.db.models import Farm, Plant, Scan, ScanFile
from service.usecases.jobs import JobBuffer
from service.usecases.multipart import ReceivedForm

log = logging.getLogger("leafgrow.upload")

FILE_FIELDS = {"cloud", "image", "masks", "depth", "camera"}
OPTION_FIELDS = ("columns", "label_property", "label_from")  # how to read an unorganized cloud
CLOUD_TYPES = {"ply": ("application/x-ply", "ply"), "pcd": ("application/x-pcd", "pcd"), "text": ("text/plain", "txt")}
MAX_OPTION_CHARS = 500


class UploadError(ValueError):
    """A client error with an HTTP status (415 unknown type, 422 invalid content, 404 unknown plant)."""

    def __init__(self, status: int, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.field = field


CAPTURED_AT_MIN = datetime(2000, 1, 1, tzinfo=UTC)
CAPTURED_AT_MAX_AHEAD = timedelta(minutes=10)  # robot clocks run a little fast


def parse_captured_at(value: str | None, *, now: datetime | None = None) -> datetime:
    """The scan's capture time in UTC from an ISO 8601 text (naive times are UTC). 422 naming the field when
    it is missing, not a date-time, or outside [2000-01-01T00:00:00Z, ``now`` + 10 min] (``now``: the
    server's clock): a year-1 or far-future date is a client's clock error, and the growth models cannot
    place it on a time axis."""
    if not value:
        raise UploadError(422, "captured_at: required (ISO 8601, e.g. 2026-03-02T08:00:00Z)", field="captured_at")
    shown = value if len(value) <= 80 else value[:80] + "..."
    try:
        dt = datetime.fromisoformat(value.strip().replace("Z", "+00:00").replace("z", "+00:00"))
    except ValueError as exc:
        raise UploadError(422, f"captured_at: not an ISO 8601 date-time: {shown!r}", field="captured_at") from exc
    latest = (now or datetime.now(UTC)).astimezone(UTC) + CAPTURED_AT_MAX_AHEAD
    # The wall-clock value is checked first, with a day's margin (a UTC offset is less than a day): converting
    # e.g. 0001-01-01T00:00+14:00 or 9999-12-31T23:00-05:00 to UTC would overflow.
    wall = dt.replace(tzinfo=None)
    day = timedelta(days=1)
    in_range = CAPTURED_AT_MIN.replace(tzinfo=None) - day <= wall <= latest.replace(tzinfo=None) + day
    if in_range:
        dt = dt.replace(tzinfo=UTC) if dt.tzinfo is None else dt.astimezone(UTC)
        in_range = CAPTURED_AT_MIN <= dt <= latest
    if not in_range:
        raise UploadError(
            422, f"captured_at: {shown!r} is out of range: it must lie between 2000-01-01T00:00:00Z and 10 "
            f"minutes after the server's clock ({latest.strftime('%Y-%m-%dT%H:%M:%SZ')})", field="captured_at",
        )  # fmt: skip
    return dt


def sniff(field: str, path: Path) -> tuple[str, str]:
    """Content type from the file's first bytes (never from the client's headers). 415 for unknown types."""
    with open(path, "rb") as fh:
        head = fh.read(16)
    if field == "cloud":
        if head.startswith(b"ply"):
            return "application/x-ply", "ply"
        from service.adapters.errors import ScanFormatError
        from service.adapters.points import sniff_points

        try:
            kind = sniff_points(path)
        except ScanFormatError as exc:
            raise UploadError(
                415, "cloud: unsupported file type (expected a point cloud: PLY, PCD, or x y z text)", field=field
            ) from exc
        return CLOUD_TYPES[kind]
    if field in {"image", "masks", "depth"}:
        if head.startswith(b"\x89PNG\r\n\x1a\n"):
            return "image/png", "png"
        if head.startswith(b"\xff\xd8\xff") and field == "image":
            return "image/jpeg", "jpg"
        expected = "PNG or JPEG" if field == "image" else "16-bit PNG"
        raise UploadError(415, f"{field}: unsupported file type (expected {expected})", field=field)
    if field == "camera":
        if head.lstrip()[:1] in (b"{",):
            return "application/json", "json"
        raise UploadError(415, "camera: unsupported file type (expected a JSON object)", field=field)
    raise UploadError(422, f"{field}: unexpected field", field=field)


@dataclass(frozen=True)
class UploadLimits:
    """Sizes refused at upload, before any work is queued (``Settings.max_image_pixels`` ...): what the
    worker would have to hold in memory grows with the image grid and the points."""

    max_image_pixels: int = 16_000_000
    max_cloud_points: int = 30_000_000
    max_leaf_labels: int = 5000

    @classmethod
    def from_settings(cls, settings: Any) -> UploadLimits:
        return cls(settings.max_image_pixels, settings.max_cloud_points, settings.max_leaf_labels)

    def check_grid(self, field: str, size: tuple[int, int] | None) -> None:
        if size is not None and int(size[0]) * int(size[1]) > self.max_image_pixels:
            raise UploadError(
                422, f"{field}: {size[0]}x{size[1]} = {int(size[0]) * int(size[1]):,} pixels is more than this "
                f"service accepts ({self.max_image_pixels:,}, LEAFGROW_MAX_IMAGE_PIXELS)", field=field,
            )  # fmt: skip

    def check_points(self, n: int) -> None:
        if n > self.max_cloud_points:
            raise UploadError(
                422, f"cloud: {n:,} points is more than this service accepts ({self.max_cloud_points:,}, "
                "LEAFGROW_MAX_CLOUD_POINTS)", field="cloud",
            )  # fmt: skip


@dataclass(frozen=True)
class ValidatedScan:
    camera: dict | None
    units: str  # mm | m | auto (not given: camera clouds are mm, point tables are detected)
    input_options: dict | None = None


def read_options(form: ReceivedForm) -> dict[str, str]:
    """The optional fields that say how to read an unorganized cloud (422 when malformed)."""
    out: dict[str, str] = {}
    for name in OPTION_FIELDS:
        value = (form.fields.get(name) or "").strip()
        if not value:
            continue
        if len(value) > MAX_OPTION_CHARS:
            raise UploadError(422, f"{name}: at most {MAX_OPTION_CHARS} characters", field=name)
        out[name] = value
    if out and "cloud" not in form.files:
        name = next(iter(out))
        raise UploadError(422, f"{name}: applies to a point cloud upload (no cloud given)", field=name)
    return out


def validate(form: ReceivedForm, limits: UploadLimits | None = None) -> ValidatedScan:
    """Check every uploaded file with the real readers (cheap header checks) and against ``limits``.
    Raises UploadError."""
    limits = limits or UploadLimits()
    from service.adapters import scan_io
    from service.adapters.errors import ScanFormatError

    files = form.files
    units = (form.fields.get("units") or "auto").strip()
    if units not in {"mm", "m", "auto"}:
        raise UploadError(422, f"units: must be 'mm' or 'm', got {units!r}", field="units")
    options = read_options(form)
    if "cloud" not in files and "depth" not in files:
        raise UploadError(422, "cloud: required (a point cloud), or depth + camera", field="cloud")
    for field, upload in files.items():
        if upload.size_bytes == 0:
            raise UploadError(422, f"{field}: empty file", field=field)
        sniff(field, upload.path)
    try:
        camera = _guard("camera", scan_io.validate_camera, files["camera"].path) if "camera" in files else None
        limits.check_grid("camera", None if camera is None else (camera.width, camera.height))
        image_size = _guard("image", scan_io.validate_image, files["image"].path) if "image" in files else None
        limits.check_grid("image", image_size)
        masks_size = _guard("masks", scan_io.validate_masks, files["masks"].path) if "masks" in files else None
        limits.check_grid("masks", masks_size)
        bare = False
        if "cloud" in files and sniff("cloud", files["cloud"].path)[1] != "ply":
            # PCD or text: unorganized; a camera projects it, else its labels are measured in 3D
            grid = None if camera is None else (camera.width, camera.height)
            bare = camera is None
            _check_points(files["cloud"].path, units, options, need_labels=bare and masks_size is None, form=form,
                          limits=limits)  # fmt: skip
            if image_size is not None and grid is not None and tuple(image_size) != grid:
                raise UploadError(
                    422, f"image: size {image_size[0]}x{image_size[1]} does not match the camera {grid[0]}x{grid[1]}",
                    field="image",
                )  # fmt: skip
        elif "cloud" in files:
            info = _guard("cloud", scan_io.validate_cloud, files["cloud"].path)
            if info.fmt == "ascii":
                # The header check cannot see a bad ASCII body (binary bodies are checked by size); parse
                # it now so a garbled ASCII cloud is a 422 here, not a failed scan later.
                from service.adapters.ply import read_vertices

                _guard("cloud", read_vertices, files["cloud"].path)
            # The grid the pipeline will use (scan_io._grid_size): width/height comments, else an image or a
            # camera whose W*H equals the vertex count, else the cloud is unorganized and needs the camera.
            n = info.n_points
            if n == 0:
                raise UploadError(422, "cloud: the point cloud has no points", field="cloud")
            limits.check_points(n)
            limits.check_grid("cloud", (info.width, info.height) if info.organized else None)
            grid: tuple[int, int] | None
            organized = True
            if info.organized and info.width is not None and info.height is not None:
                grid = (info.width, info.height)
            elif image_size is not None and image_size[0] * image_size[1] == n:
                grid = (int(image_size[0]), int(image_size[1]))
            elif camera is not None and camera.width * camera.height == n:
                grid = (camera.width, camera.height)
            elif camera is not None:
                grid, organized = (camera.width, camera.height), False
            else:
                # no grid and no camera: the cloud's own per-point leaf labels are measured in 3D
                grid, organized, bare = None, False, True
                _check_points(files["cloud"].path, units, options, need_labels=True, form=form, n_points=n,
                              limits=limits)  # fmt: skip
            what = "the organized cloud" if organized else "the camera"
            if image_size and grid is not None and tuple(image_size) != grid:
                raise UploadError(
                    422,
                    f"image: size {image_size[0]}x{image_size[1]} does not match {what} {grid[0]}x{grid[1]}",
                    field="image",
                )
            if camera is not None and grid is not None and (camera.width, camera.height) != grid:
                raise UploadError(
                    422,
                    f"camera: size {camera.width}x{camera.height} does not match the organized cloud "
                    f"{grid[0]}x{grid[1]}",
                    field="camera",
                )
        else:
            if camera is None:
                raise UploadError(422, "depth: needs a camera (intrinsics JSON) to become points", field="depth")
            # 16-bit only, as the pipeline reads it; checked without decoding the pixels
            depth_size = tuple(_guard("depth", scan_io.validate_depth, files["depth"].path))
            limits.check_grid("depth", depth_size)  # type: ignore[arg-type]
            if image_size is not None and depth_size != tuple(image_size):
                raise UploadError(422, "depth: size does not match the image", field="depth")
            if depth_size != (camera.width, camera.height):
                raise UploadError(
                    422, f"depth: size {depth_size[0]}x{depth_size[1]} does not match the camera "
                    f"{camera.width}x{camera.height}", field="depth",
                )  # fmt: skip
            grid = depth_size
        if masks_size is not None and bare:
            raise UploadError(
                422, "masks: an unorganized cloud without a camera has no image grid for masks; give the camera "
                "JSON, or per-point leaf labels in the cloud", field="masks",
            )  # fmt: skip
        if masks_size is not None and grid is not None and tuple(masks_size) != tuple(grid):
            raise UploadError(
                422, f"masks: size {masks_size[0]}x{masks_size[1]} does not match the scan {grid[0]}x{grid[1]}",
                field="masks",
            )
    except ScanFormatError as exc:
        raise UploadError(422, _hide_paths(str(exc), form), field=exc.field) from exc
    return ValidatedScan(camera=camera.to_dict() if camera is not None else None, units=units,
                         input_options=options or None)


def _check_points(
    path: Path, units: str, options: dict[str, str], *, need_labels: bool, form: ReceivedForm,
    n_points: int | None = None, limits: UploadLimits | None = None,
) -> None:  # fmt: skip
    """Read an unorganized cloud's table as the pipeline will (cheap for binary bodies); with ``need_labels``
    it must carry leaf labels: nothing else can tell its leaves apart."""
    from service.adapters.points import validate_points

    def check() -> Any:
        return validate_points(
            path, units=None if units == "auto" else units, columns=options.get("columns"),
            label_property=options.get("label_property"), label_from=options.get("label_from"),
        )  # fmt: skip

    info = _guard("cloud", check)
    if info.n_points == 0:
        raise UploadError(422, "cloud: the point cloud has no points", field="cloud")
    limits = limits or UploadLimits()
    limits.check_points(info.n_points)
    n_labels = info.n_labels
    if need_labels and info.has_labels and n_labels is None:  # a binary body: count its labels (one fast read)
        from service.adapters.points import read_points

        def count() -> int:
            t = read_points(path, units=None if units == "auto" else units, columns=options.get("columns"),
                            label_property=options.get("label_property"), label_from=options.get("label_from"))
            return 0 if t.labels is None else int(np.unique(t.labels[t.labels > 0]).size)

        n_labels = _guard("cloud", count)
    if n_labels is not None and n_labels > limits.max_leaf_labels:
        raise UploadError(
            422, f"cloud: {n_labels:,} distinct leaf labels is more than this service accepts "
            f"({limits.max_leaf_labels:,}, LEAFGROW_MAX_LEAF_LABELS); is the label property a leaf id?",
            field="cloud",
        )  # fmt: skip
    if need_labels and (not info.has_labels or n_labels == 0):
        n = info.n_points if n_points is None else n_points
        raise UploadError(
            422,
            f"cloud: an unorganized cloud ({n} points, no image grid) needs per-point leaf labels (a vertex "
            "property label/instance/leaf/class, or the fields label_property, columns and label_from), or a "
            "camera JSON that projects it into an image (with an image to detect leaves in, or masks)",
            field="cloud",
        )


def _guard(field: str, fn: Any, *args: Any) -> Any:
    """Run a reader on a client's file. A reader bug (anything but ScanFormatError, or OSError from our own
    disk) must not become a 500: it is logged with its traceback and answered as 422 naming the field."""
    from service.adapters.errors import ScanFormatError

    try:
        return fn(*args)
    except (ScanFormatError, UploadError, OSError):
        raise
    except Exception as exc:  # noqa: BLE001
        log.exception("upload validation: the %s reader failed on client input", field)
        raise UploadError(422, f"{field}: the file cannot be read ({type(exc).__name__})", field=field) from exc


def _hide_paths(message: str, form: ReceivedForm) -> str:
    """Reader messages may name the file they read: never show clients our temp paths."""
    for field, upload in form.files.items():
        message = message.replace(str(upload.path), f"the uploaded {field} file")
    return message


def content_hash(form: ReceivedForm, captured_at: datetime) -> str:
    h = hashlib.sha256()
    for field in sorted(form.files):
        h.update(f"{field}:{form.files[field].sha256};".encode())
    h.update(captured_at.isoformat().encode())
    h.update(json.dumps({k: form.fields[k] for k in sorted(form.fields) if k in ("units", *OPTION_FIELDS)}).encode())
    return h.hexdigest()


def find_existing(session: Session, farm: Farm, plant: Plant, digest: str, idempotency_key: str | None) -> Scan | None:
    if idempotency_key:
        found = session.scalar(select(Scan).where(Scan.farm_id == farm.id, Scan.idempotency_key == idempotency_key))
        if found is not None:
            return found
    return session.scalar(select(Scan).where(Scan.plant_id == plant.id, Scan.content_sha256 == digest))


def create_scan(
    session: Session,
    storage: Storage,
    jobs: JobBuffer,
    *,
    farm: Farm,
    plant: Plant,
    form: ReceivedForm,
    idempotency_key: str | None,
    limits: UploadLimits | None = None,
) -> tuple[Scan, bool]:
    """Returns (scan, created). ``created`` is False for an identical re-upload or a repeated key."""
    captured_at = parse_captured_at(form.fields.get("captured_at"))
    digest = content_hash(form, captured_at)
    existing = find_existing(session, farm, plant, digest, idempotency_key)
    if existing is not None:
        return existing, False
    validated = validate(form, limits)
    scan = Scan(
        farm_id=farm.id,
        plant_id=plant.id,
        captured_at=captured_at,
        status="queued",
        stage="queued",
        progress=0.0,
        content_sha256=digest,
        idempotency_key=idempotency_key or None,
        camera=validated.camera,
        units=validated.units,
        input_options=validated.input_options,
    )
    session.add(scan)
    session.flush()
    stored: list[str] = []
    try:
        for field, upload in sorted(form.files.items()):
            ctype, ext = sniff(field, upload.path)
            key = f"{farm.id}/{scan.id}/{field}.{ext}"
            storage.commit(upload, key)
            stored.append(key)
            scan.files.append(
                ScanFile(kind=field, storage_key=key, sha256=upload.sha256, size_bytes=upload.size_bytes,
                         content_type=ctype)
            )
        session.flush()
    except BaseException:
        storage.delete_prefix(f"{farm.id}/{scan.id}")
        raise
    session.info.setdefault("on_rollback_delete", []).append(f"{farm.id}/{scan.id}")
    jobs.add("scans.process", scan.id)
    log.info("scan %s accepted for plant %s: %s (%d bytes)", scan.id, plant.code,
             ", ".join(sorted(form.files)), sum(u.size_bytes for u in form.files.values()))
    return scan, True
