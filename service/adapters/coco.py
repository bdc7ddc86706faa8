"""COCO instance annotations -> label image.

``coco_labels(path, height=, width=, image=None)`` rasterises the annotations of one image (polygons,
uncompressed RLE and compressed RLE, via pycocotools) into an (H, W) int32 label image.

Label numbering: the image's annotations are sorted by annotation ``id``; the i-th one (0-based) gets
label ``i + 1`` (0 = background). Later annotations overwrite earlier ones where they overlap.
``annotation_ids`` returned alongside maps label -> COCO annotation id.

Image selection: ``image`` may be a file name (matched against ``file_name``, basename compared) or
an integer image id; with ``image=None`` the file must describe exactly one image or exactly one of
the same size as the scan.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from service.adapters.errors import ScanFormatError

_MAX_COORD = 1e7  # polygon coordinates beyond this are not pixels of any scan


def _err(msg: str) -> ScanFormatError:
    return ScanFormatError(f"coco: {msg}", field="coco")


def _as_int(value: object, what: str) -> int:
    """A COCO id / count: a JSON integer (or an integral finite float such as ``3.0``); bools are not ids."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _err(f"{what} must be an integer, got {type(value).__name__} {str(value)[:40]!r}")
    if isinstance(value, float):
        if not math.isfinite(value) or not value.is_integer():
            raise _err(f"{what} must be an integer, got {value!r}")
        return int(value)
    return value


def read_coco(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check a COCO JSON file: an object whose ``annotations`` (and ``images``, when given) are
    lists of objects, with integer ``id`` / ``image_id`` fields where present."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise _err(f"cannot read {path}: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise _err(f"invalid JSON: {exc}") from exc
    except RecursionError as exc:
        raise _err("invalid JSON: nested too deeply") from exc
    if not isinstance(d, dict) or not isinstance(d.get("annotations"), list):
        raise _err("COCO JSON must be an object with an 'annotations' list")
    images = d.get("images") or []
    if not isinstance(images, list):
        raise _err("'images' must be a list")
    for k, im in enumerate(images):
        if not isinstance(im, dict):
            raise _err(f"images[{k}] must be an object, got {type(im).__name__}")
        if "id" in im:
            _as_int(im["id"], f"images[{k}].id")
    for k, ann in enumerate(d["annotations"]):
        if not isinstance(ann, dict):
            raise _err(f"annotations[{k}] must be an object, got {type(ann).__name__}")
        for key in ("id", "image_id"):
            if key in ann:
                _as_int(ann[key], f"annotations[{k}].{key}")
    return d


def _image_id(im: dict[str, Any], k: int) -> int:
    if "id" not in im:
        raise _err(f"images[{k}] has no id")
    return _as_int(im["id"], f"images[{k}].id")


def _pick_image(d: dict[str, Any], height: int, width: int, image: str | int | None) -> int | None:
    images: list[dict[str, Any]] = d.get("images") or []  # checked by read_coco: a list of objects
    if image is not None:
        for k, im in enumerate(images):
            if isinstance(image, int) and "id" in im and _image_id(im, k) == image:
                return int(image)
            if isinstance(image, str) and os.path.basename(str(im.get("file_name", ""))) == os.path.basename(
                image
            ):
                return _image_id(im, k)
        raise _err(f"no image {image!r} in the COCO file")
    if len(images) == 1:
        return _image_id(images[0], 0)
    if not images:
        return None  # annotations without an images table: use them all
    same = [k for k, im in enumerate(images) if im.get("height") == height and im.get("width") == width]
    if len(same) == 1:
        return _image_id(images[same[0]], same[0])
    raise _err(f"COCO file describes {len(images)} images; say which one")


def _polygons(seg: list[Any], ann_id: object) -> list[list[float]]:
    """Polygons ``[[x0, y0, x1, y1, ...], ...]`` with finite coordinates; shorter than 3 points dropped."""
    polys = []
    for p in seg:
        if not isinstance(p, list) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in p):
            raise _err(f"annotation {ann_id} has a polygon that is not a list of numbers")
        try:
            coords = [float(v) for v in p]
        except OverflowError as exc:  # a JSON integer too large for a float
            raise _err(f"annotation {ann_id} has a polygon coordinate out of range") from exc
        if not all(math.isfinite(v) and abs(v) <= _MAX_COORD for v in coords):
            raise _err(f"annotation {ann_id} has a polygon coordinate that is not finite or is out of range")
        if len(coords) >= 6:
            polys.append(coords)
    return polys


def _string_counts(counts: str, ann_id: object) -> list[int]:
    """Run lengths of a compressed RLE string (pycocotools' rleFrString, in Python so that a malformed
    string is an error here instead of an out-of-bounds read or write in the C decoder)."""
    runs: list[int] = []
    x, k, more = 0, 0, False
    for ch in counts:
        c = ord(ch) - 48
        if not 0 <= c < 64:
            raise _err(f"annotation {ann_id} compressed RLE counts contain {ch!r} (not an RLE character)")
        if not more:
            x, k = 0, 0
        x |= (c & 0x1F) << (5 * k)
        more = bool(c & 0x20)
        k += 1
        if k > 7:
            raise _err(f"annotation {ann_id} compressed RLE counts have an overlong run length")
        if not more:
            if c & 0x10:
                x |= -1 << (5 * k)
            if len(runs) > 2:
                x += runs[-2]
            runs.append(x & 0xFFFFFFFF)
    if more:
        raise _err(f"annotation {ann_id} compressed RLE counts end in the middle of a run length")
    return runs


def _rle(seg: dict[str, Any], height: int, width: int, ann_id: object) -> dict[str, Any]:
    """A pycocotools RLE dict from an uncompressed (list counts) or compressed (string counts) RLE whose
    runs cover exactly ``height * width`` pixels."""
    size = seg.get("size", [height, width])
    if size != [height, width]:
        raise _err(f"annotation {ann_id} RLE size {str(size)[:40]} differs from {height}x{width}")
    counts = seg["counts"]
    if isinstance(counts, list):
        runs = [_as_int(c, f"annotation {ann_id} RLE count") for c in counts]
    elif isinstance(counts, str):
        runs = _string_counts(counts, ann_id)
    else:
        raise _err(f"annotation {ann_id} RLE counts must be a list of integers or a string")
    if any(c < 0 for c in runs) or sum(runs) != height * width:
        raise _err(
            f"annotation {ann_id} RLE counts must be non-negative and cover {height}x{width} = "
            f"{height * width} pixels (they cover {sum(runs)})"
        )
    if isinstance(counts, str):
        return {"size": [height, width], "counts": counts.encode("ascii")}
    from pycocotools import mask as mask_utils

    return dict(mask_utils.frPyObjects({"size": [height, width], "counts": runs}, height, width))


def coco_labels(
    path: str | os.PathLike[str], *, height: int, width: int, image: str | int | None = None
) -> tuple[np.ndarray, dict[int, int]]:
    """Rasterise one image's annotations. Returns (labels (H, W) int32, {label: annotation id})."""
    from pycocotools import mask as mask_utils

    d = read_coco(path)
    image_id = _pick_image(d, height, width, image)
    for im in d.get("images") or []:
        if image_id is not None and im.get("id") == image_id:
            ih, iw = im.get("height"), im.get("width")
            if (ih, iw) != (None, None) and (ih, iw) != (height, width):
                raise _err(f"COCO image is {iw}x{ih} but the scan is {width}x{height}")
    anns = [a for a in d["annotations"] if image_id is None or a.get("image_id") == image_id]
    anns.sort(key=lambda a: _as_int(a.get("id", 0), "annotation id"))  # ids checked by read_coco
    labels = np.zeros((height, width), dtype=np.int32)
    ids: dict[int, int] = {}
    for i, ann in enumerate(anns):
        seg = ann.get("segmentation")
        ann_id = ann.get("id")
        if isinstance(seg, list):
            if not seg:
                continue
            polys = _polygons(seg, ann_id)
            if not polys:
                raise _err(f"annotation {ann_id} has polygons with fewer than 3 points")
            rle = mask_utils.merge(mask_utils.frPyObjects(polys, height, width))
        elif isinstance(seg, dict) and "counts" in seg:
            rle = _rle(seg, height, width, ann_id)
        else:
            raise _err(f"annotation {ann_id} has no usable segmentation")
        m = mask_utils.decode(rle).astype(bool)
        if m.ndim == 3:
            m = m.any(axis=2)
        labels[m] = i + 1
        ids[i + 1] = _as_int(ann["id"], "annotation id") if "id" in ann else i + 1
    return labels, ids
