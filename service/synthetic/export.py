"""Writers for the files the service ingests (deterministic bytes: no timestamps, fixed encoders).

Per scan (``<out>/<plant_id>/week_<ww>/``):
  cloud.ply              organized binary little-endian PLY, W x H vertices row-major, float x/y/z mm
                         (WORLD frame, NaN = missing) + uchar red/green/blue; header comments
                         ``comment width W`` / ``comment height H``
  image.png              colour image (8-bit RGB)
  masks.png              16-bit instance mask (0 = background, shuffled labels; truth maps label -> leaf id)
  coco.json              COCO instances, one category "leaf", RLE segmentation (pycocotools)
  truth.json             ground truth (see render.render_scan)
  depth.png              uint16 camera-frame z in mm (0 = missing)
  camera.json            CameraModel.to_dict() (intrinsics + camera->world pose)
  cloud_unorganized.ply  valid points only, WORLD frame (stitched-style), same camera.json
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from .render import SimScan

PLY_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
)
# numpy dtype (without byte order) -> PLY scalar type, for ``write_ply(extra=...)``
_PLY_SCALAR = {
    "i1": "char",
    "u1": "uchar",
    "i2": "short",
    "u2": "ushort",
    "i4": "int",
    "u4": "uint",
    "f4": "float",
    "f8": "double",
}


def _json_dump(obj: Any, path: Path) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n")


def write_ply(
    path: str | Path,
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    *,
    organized: bool,
    comments: tuple[str, ...] = (),
    extra: Mapping[str, np.ndarray] | None = None,
) -> None:
    """Binary little-endian PLY. Organized: xyz (H, W, 3) with NaN kept; else (N, 3) points.

    extra : optional further vertex properties written after red/green/blue, in the mapping's order,
    name -> (N,) array (or (H, W) when organized) of one of the dtypes in ``_PLY_SCALAR`` (e.g. int32
    ``label`` -> ``property int label``). Without it the bytes are exactly those of the plain writer.
    """
    xyz = np.asarray(xyz, dtype=np.float32)
    if organized:
        h, w = xyz.shape[:2]
        comments = (f"width {w}", f"height {h}", *comments)
    pts = xyz.reshape(-1, 3)
    cols = np.zeros((len(pts), 3), np.uint8) if rgb is None else np.asarray(rgb, np.uint8).reshape(-1, 3)
    extra_cols: list[tuple[str, np.ndarray, str]] = []
    for name, values in (extra or {}).items():
        a = np.asarray(values)
        kind = _PLY_SCALAR.get(a.dtype.newbyteorder("<").str[1:])
        if kind is None or not name.isidentifier() or name in (PLY_DTYPE.names or ()):
            raise ValueError(f"cannot write extra PLY property {name!r} of dtype {a.dtype}")
        a = a.reshape(-1)
        if len(a) != len(pts):
            raise ValueError(f"extra PLY property {name!r} has {len(a)} values for {len(pts)} points")
        extra_cols.append((name, a, kind))
    dtype = np.dtype(
        PLY_DTYPE.descr + [(n, "<" + a.dtype.newbyteorder("<").str[1:]) for n, a, _ in extra_cols]
    )
    arr = np.empty(len(pts), dtype=dtype)
    arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    arr["red"], arr["green"], arr["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    for name, a, _ in extra_cols:
        arr[name] = a
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {c}" for c in comments]
    header += [
        f"element vertex {len(pts)}",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        *(f"property {kind} {name}" for name, _, kind in extra_cols),
        "end_header",
    ]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(arr.tobytes())


def write_png(path: str | Path, array: np.ndarray) -> None:
    """PNG with a fixed encoder setting (8-bit RGB, or 16-bit greyscale for uint16 arrays)."""
    a = np.ascontiguousarray(array)
    if a.dtype == np.uint16:
        img = (
            Image.fromarray(a, mode="I;16")
            if int(Image.__version__.split(".")[0]) < 11
            else Image.fromarray(a)
        )
    else:
        img = Image.fromarray(a.astype(np.uint8))
    img.save(path, format="PNG", compress_level=3)


def coco_dict(scan: SimScan, image_file: str) -> dict[str, Any]:
    """COCO instances for the scan's mask (RLE via pycocotools)."""
    from pycocotools import mask as mask_utils

    h, w = scan.labels.shape
    anns = []
    lab = scan.labels
    present = np.unique(lab[lab > 0])
    for i, label in enumerate(present.tolist()):
        m = np.asfortranarray((lab == label).astype(np.uint8))
        rle = mask_utils.encode(m)
        area = float(mask_utils.area(rle))
        bbox = [float(b) for b in mask_utils.toBbox(rle)]
        rle["counts"] = rle["counts"].decode("ascii")
        anns.append(
            {
                "id": i + 1,
                "image_id": 1,
                "category_id": 1,
                "segmentation": rle,
                "area": area,
                "bbox": bbox,
                "iscrowd": 0,
                "label": int(label),
            }
        )
    return {
        "info": {"description": "leafgrow synthetic scan", "version": "1"},
        "images": [{"id": 1, "file_name": image_file, "width": int(w), "height": int(h)}],
        "categories": [{"id": 1, "name": "leaf", "supercategory": "plant"}],
        "annotations": anns,
    }


def scan_dir(scan: SimScan) -> str:
    return f"{scan.plant_id}/week_{scan.week:02d}"


def write_scan(scan: SimScan, out_dir: str | Path) -> dict[str, str]:
    """Write one scan's files under ``out_dir/<plant_id>/week_<ww>/``; returns kind -> path relative to out_dir."""
    root = Path(out_dir)
    rel = scan_dir(scan)
    d = root / rel
    d.mkdir(parents=True, exist_ok=True)
    files = {
        "cloud": f"{rel}/cloud.ply",
        "image": f"{rel}/image.png",
        "masks": f"{rel}/masks.png",
        "coco": f"{rel}/coco.json",
        "truth": f"{rel}/truth.json",
        "depth": f"{rel}/depth.png",
        "camera": f"{rel}/camera.json",
        "cloud_unorganized": f"{rel}/cloud_unorganized.ply",
    }
    frame = "frame world z-up mm origin soil centre"
    write_ply(root / files["cloud"], scan.cloud.xyz, scan.image, organized=True, comments=(frame,))
    write_png(root / files["image"], scan.image)
    write_png(root / files["masks"], scan.labels.astype(np.uint16))
    _json_dump(coco_dict(scan, "image.png"), root / files["coco"])
    truth = dict(scan.truth)
    truth["files"] = {k: Path(v).name for k, v in files.items()}
    _json_dump(truth, root / files["truth"])
    depth = scan.depth_mm if scan.depth_mm is not None else np.full(scan.labels.shape, np.nan)
    dd = np.where(np.isfinite(depth), np.clip(np.round(depth), 0, 65535), 0).astype(np.uint16)
    write_png(root / files["depth"], dd)
    _json_dump(scan.camera.to_dict(), root / files["camera"])
    valid = scan.cloud.valid
    write_ply(
        root / files["cloud_unorganized"],
        scan.cloud.xyz[valid],
        scan.image[valid],
        organized=False,
        comments=(frame,),
    )
    return files


def mask_overlay(image: np.ndarray, labels: np.ndarray, *, alpha: float = 0.55, seed: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 preview: each instance tinted with its own colour, instance borders in white."""
    rng = np.random.default_rng(seed)
    n = int(labels.max()) + 1
    hue = rng.permutation(n) / max(n, 1)
    # bright, distinct colours from hue (HSV with s = 0.75, v = 1)
    k = (np.array([5.0, 3.0, 1.0])[None, :] + hue[:, None] * 6) % 6
    pal = 1 - 0.75 * np.clip(np.minimum(k, 4 - k), 0, 1)
    pal = (pal * 255).astype(np.uint8)
    out = image.astype(np.float32).copy()
    m = labels > 0
    out[m] = (1 - alpha) * out[m] + alpha * pal[labels[m]]
    edge = np.zeros(labels.shape, dtype=bool)
    edge[:, 1:] |= labels[:, 1:] != labels[:, :-1]
    edge[1:, :] |= labels[1:, :] != labels[:-1, :]
    out[edge & (m | np.roll(m, 1, 0) | np.roll(m, 1, 1))] = 255
    return np.clip(out, 0, 255).astype(np.uint8)
