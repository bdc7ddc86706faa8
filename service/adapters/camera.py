"""Camera JSON files and pinhole projection.

File format = ``CameraModel.to_dict()``: ``{"fx", "fy", "cx", "cy", "width", "height", "pose"}`` with
``pose`` an optional 4x4 camera->world matrix (default identity). World->camera is ``inv(pose)``.
Camera frame: x right, y down, z forward (OpenCV), mm.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from service.adapters.errors import ScanFormatError
from service.core.types import CameraModel


def _err(msg: str) -> ScanFormatError:
    return ScanFormatError(f"camera: {msg}", field="camera")


_MAX_SIZE = 65535


def _number(d: dict[str, object], key: str) -> float:
    """``d[key]`` as a finite float: a JSON number (or numeric string, as CameraModel.from_dict takes)."""
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise _err(f"camera JSON has a non-numeric value: {key} = {str(v)[:40]!r}")
    try:
        x = float(v)
    except ValueError as exc:
        raise _err(f"camera JSON has a non-numeric value: {key} = {str(v)[:40]!r}") from exc
    except OverflowError as exc:  # an integer too large for a float
        raise _err(f"camera {key} is out of range") from exc
    if not math.isfinite(x):
        raise _err(f"camera {key} must be finite, got {x}")
    return x


def camera_from_dict(d: object) -> CameraModel:
    """Validate a decoded camera JSON object and build the CameraModel."""
    if not isinstance(d, dict):
        raise _err("camera JSON must be an object with fx, fy, cx, cy, width, height[, pose]")
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in d]
    if missing:
        raise _err(f"camera JSON lacks {', '.join(missing)}")
    fx, fy = _number(d, "fx"), _number(d, "fy")
    if not (fx > 0 and fy > 0):
        raise _err(f"camera focal lengths must be positive and finite (fx={fx}, fy={fy})")
    cx, cy = _number(d, "cx"), _number(d, "cy")
    w, h = _number(d, "width"), _number(d, "height")
    if not (w.is_integer() and h.is_integer() and 0 < w <= _MAX_SIZE and 0 < h <= _MAX_SIZE):
        raise _err(f"camera size {d['width']}x{d['height']} is out of range (whole pixels, 1..{_MAX_SIZE})")
    clean: dict[str, object] = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "width": int(w), "height": int(h)}
    if "pose" in d:
        pose_in = d["pose"]
        if not (
            isinstance(pose_in, list)
            and len(pose_in) == 4
            and all(isinstance(row, list) and len(row) == 4 for row in pose_in)
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for row in pose_in for v in row)
        ):
            raise _err("camera pose must be a 4x4 matrix of numbers (a list of 4 rows of 4)")
        try:
            clean["pose"] = np.asarray(pose_in, dtype=float)
        except OverflowError as exc:  # integers too large for a float
            raise _err("camera pose has a value out of range") from exc
    cam = CameraModel.from_dict(clean)
    pose = np.asarray(cam.pose, dtype=float)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise _err(f"camera pose must be a finite 4x4 matrix, got shape {pose.shape}")
    r = pose[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or not np.allclose(pose[3], [0, 0, 0, 1]):
        raise _err("camera pose must be a rigid transform (orthonormal rotation, last row 0 0 0 1)")
    return cam


def load_camera(path: str | os.PathLike[str]) -> CameraModel:
    """Read and validate a camera JSON file."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise _err(f"cannot read {path}: {exc}") from exc
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise _err(f"invalid JSON: {exc}") from exc
    except RecursionError as exc:
        raise _err("invalid JSON: nested too deeply") from exc
    return camera_from_dict(d)


def save_camera(path: str | os.PathLike[str], camera: CameraModel) -> Path:
    path = Path(path)
    path.write_text(json.dumps(camera.to_dict(), indent=2))
    return path


def world_to_camera(camera: CameraModel, points: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> camera frame, using inv(pose)."""
    pose = np.asarray(camera.pose, dtype=np.float64)
    r, t = pose[:3, :3], pose[:3, 3]
    return (np.asarray(points, dtype=np.float64) - t) @ r  # R^T (p - t)


def project(camera: CameraModel, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project (N, 3) world points: returns (u, v) float pixel coordinates and z (camera depth, mm)."""
    pc = world_to_camera(camera, points)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = camera.fx * pc[:, 0] / z + camera.cx
        v = camera.fy * pc[:, 1] / z + camera.cy
    return u, v, z


def backproject_depth(camera: CameraModel, depth_mm: np.ndarray) -> np.ndarray:
    """(H, W) depth in mm (0 or NaN = missing) -> (H, W, 3) float32 world points, NaN where missing."""
    h, w = depth_mm.shape
    z = depth_mm.astype(np.float64)
    z[~np.isfinite(z) | (z <= 0)] = np.nan
    u = np.arange(w, dtype=np.float64)[None, :]
    v = np.arange(h, dtype=np.float64)[:, None]
    pc = np.empty((h, w, 3))
    pc[..., 0] = (u - camera.cx) / camera.fx * z
    pc[..., 1] = (v - camera.cy) / camera.fy * z
    pc[..., 2] = z
    pose = np.asarray(camera.pose, dtype=np.float64)
    if not np.allclose(pose, np.eye(4)):
        pc = pc @ pose[:3, :3].T + pose[:3, 3]
    return pc.astype(np.float32)


def organize(
    camera: CameraModel, points: np.ndarray, *values: np.ndarray
) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Z-buffer unorganized world points into the camera's pixel grid.

    Returns (xyz (H, W, 3) float32 world coordinates with NaN where empty, [each value array gridded
    (H, W, ...) with zeros where empty], index (H, W) int64 of the source point or -1). The nearest point
    to the camera wins each pixel; points behind the camera or outside the image are dropped.
    """
    h, w = camera.height, camera.width
    u, v, z = project(camera, points)
    ui = np.floor(u + 0.5)
    vi = np.floor(v + 0.5)
    ok = np.isfinite(z) & (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    src = np.nonzero(ok)[0]
    pix = vi[ok].astype(np.int64) * w + ui[ok].astype(np.int64)
    order = np.lexsort((z[ok], pix))
    pix_sorted = pix[order]
    first = np.ones(pix_sorted.shape[0], dtype=bool)
    first[1:] = pix_sorted[1:] != pix_sorted[:-1]
    win_pix = pix_sorted[first]
    win_src = src[order[first]]
    index = np.full(h * w, -1, dtype=np.int64)
    index[win_pix] = win_src
    xyz = np.full((h * w, 3), np.nan, dtype=np.float32)
    xyz[win_pix] = np.asarray(points, dtype=np.float32)[win_src]
    gridded = []
    for val in values:
        val = np.asarray(val)
        out = np.zeros((h * w, *val.shape[1:]), dtype=val.dtype)
        out[win_pix] = val[win_src]
        gridded.append(out.reshape(h, w, *val.shape[1:]))
    return xyz.reshape(h, w, 3), gridded, index.reshape(h, w)
