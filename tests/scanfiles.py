"""Small, exact scan files for service tests: flat elliptical leaves on a plane, known sizes.

Leaf k is an ellipse with semi-axes (a_k, b_k) mm lying flat at z = z_k in a top-down organized cloud,
so its true length is 2 a_k and its width 2 b_k (within one pixel pitch).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
from PIL import Image

from service.adapters.ply import write_ply

W, H = 160, 120
PITCH_MM = 0.5  # one pixel = 0.5 mm on the leaf plane
LEAVES = [  # (cx_px, cy_px, a_mm, b_mm, z_mm, angle_rad)
    (45, 60, 15.0, 8.0, 400.0, 0.3),
    (115, 55, 12.0, 7.0, 395.0, -0.5),
]


def _per_leaf(v: float | tuple[float, ...]) -> tuple[float, ...]:
    return (v,) * len(LEAVES) if isinstance(v, (int, float)) else tuple(v)


def make_scan(
    length_scale: float | tuple[float, ...] = 1.0, hidden: tuple[int, ...] = (), unlabelled: tuple[int, ...] = (),
    width_scale: float | tuple[float, ...] = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """xyz (H, W, 3) float32 mm, rgb (H, W, 3) uint8, labels (H, W) uint16.

    ``length_scale`` scales every leaf's length (semi-axis a), or each leaf's own with one value per leaf
    (0: the leaf is absent); ``width_scale`` likewise its width (semi-axis b; a shrinking, curling leaf
    gets narrower too). Leaves numbered in ``hidden`` (1-based) are covered by a brown, non-leaf
    surface 100 mm nearer to the camera (at the origin, looking along +z); leaves in ``unlabelled`` are in
    the cloud and the image but not in the masks (a leaf the detector missed)."""
    scales, wscales = _per_leaf(length_scale), _per_leaf(width_scale)
    assert len(scales) == len(LEAVES) == len(wscales), "one length and one width scale per leaf"
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    x_mm = (xx - W / 2) * PITCH_MM
    y_mm = (yy - H / 2) * PITCH_MM
    z = np.full((H, W), 450.0)  # background plane (soil) 50 mm below the leaves
    labels = np.zeros((H, W), np.uint16)
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[...] = (110, 80, 50)
    for k, (cx, cy, a, b, zk, ang) in enumerate(LEAVES, start=1):
        if scales[k - 1] == 0:  # this leaf is absent from the scan
            continue
        a, b = a * scales[k - 1], b * wscales[k - 1]
        dx = (xx - cx) * PITCH_MM
        dy = (yy - cy) * PITCH_MM
        u = dx * np.cos(ang) + dy * np.sin(ang)
        v = -dx * np.sin(ang) + dy * np.cos(ang)
        inside = (u / a) ** 2 + (v / b) ** 2 <= 1.0
        if k in hidden:
            z[inside] = zk - 100.0
            rgb[inside] = (95, 70, 45)
            continue
        labels[inside] = 0 if k in unlabelled else k
        z[inside] = zk
        rgb[inside] = (40, 150 + 10 * k, 40)
    xyz = np.stack([x_mm, y_mm, z], axis=-1).astype(np.float32)
    xyz[0:3, 0:3] = np.nan  # a few missing pixels
    return xyz, rgb, labels


def png_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def write_files(
    out: Path, length_scale: float | tuple[float, ...] = 1.0, hidden: tuple[int, ...] = (),
    unlabelled: tuple[int, ...] = (), width_scale: float | tuple[float, ...] = 1.0,
) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    xyz, rgb, labels = make_scan(length_scale, hidden, unlabelled, width_scale)
    cloud = write_ply(out / "cloud.ply", xyz.reshape(-1, 3), rgb.reshape(-1, 3), comments=(f"width {W}", f"height {H}"))
    (out / "image.png").write_bytes(png_bytes(rgb))
    (out / "masks.png").write_bytes(png_bytes(labels))
    cam = {"fx": 800.0, "fy": 800.0, "cx": W / 2, "cy": H / 2, "width": W, "height": H}
    (out / "camera.json").write_text(json.dumps(cam))
    return {"cloud": cloud, "image": out / "image.png", "masks": out / "masks.png", "camera": out / "camera.json"}


def multipart(files: dict[str, Path], **fields: str) -> tuple[dict, dict]:
    """(files, data) for httpx/TestClient."""
    ftypes = {"cloud": "application/octet-stream", "image": "image/png", "masks": "image/png",
              "camera": "application/json", "depth": "image/png"}
    return ({k: (p.name, p.read_bytes(), ftypes[k]) for k, p in files.items()}, dict(fields))
