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
import os
from pathlib import Path
from typing import Any

import numpy as np

from service.adapters.errors import ScanFormatError


def _err(msg: str) -> ScanFormatError:
    return ScanFormatError(f"coco: {msg}", field="coco")


def read_coco(path: str | os.PathLike[str]) -> dict[str, Any]:
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise _err(f"cannot read {path}: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise _err(f"invalid JSON: {exc}") from exc
    if not isinstance(d, dict) or not isinstance(d.get("annotations"), list):
        raise _err("COCO JSON must be an object with an 'annotations' list")
    return d


def _pick_image(d: dict[str, Any], height: int, width: int, image: str | int | None) -> int | None:
    images = d.get("images") or []
    if not isinstance(images, list):
        raise _err("'images' must be a list")
    if image is not None:
        for im in images:
            if isinstance(image, int) and im.get("id") == image:
                return int(image)
            if isinstance(image, str) and os.path.basename(str(im.get("file_name", ""))) == os.path.basename(
                image
            ):
                return int(im["id"])
        raise _err(f"no image {image!r} in the COCO file")
    if len(images) == 1:
        return int(images[0]["id"])
    if not images:
        return None  # annotations without an images table: use them all
    same = [im for im in images if im.get("height") == height and im.get("width") == width]
    if len(same) == 1:
        return int(same[0]["id"])
    raise _err(f"COCO file describes {len(images)} images; say which one")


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
    anns.sort(key=lambda a: a.get("id", 0))
    labels = np.zeros((height, width), dtype=np.int32)
    ids: dict[int, int] = {}
    for i, ann in enumerate(anns):
        seg = ann.get("segmentation")
        try:
            if isinstance(seg, list):
                if not seg:
                    continue
                polys = [list(map(float, p)) for p in seg if len(p) >= 6]
                if not polys:
                    raise _err(f"annotation {ann.get('id')} has polygons with fewer than 3 points")
                rle = mask_utils.merge(mask_utils.frPyObjects(polys, height, width))
            elif isinstance(seg, dict) and "counts" in seg:
                size = seg.get("size", [height, width])
                if list(size) != [height, width]:
                    raise _err(f"annotation {ann.get('id')} RLE size {size} differs from {height}x{width}")
                rle = mask_utils.frPyObjects(seg, height, width) if isinstance(seg["counts"], list) else seg
                if isinstance(rle.get("counts"), str):
                    rle = {"size": rle["size"], "counts": rle["counts"].encode("ascii")}
            else:
                raise _err(f"annotation {ann.get('id')} has no usable segmentation")
            m = mask_utils.decode(rle).astype(bool)
        except ScanFormatError:
            raise
        except (TypeError, ValueError, KeyError) as exc:
            raise _err(f"annotation {ann.get('id')} cannot be decoded: {exc}") from exc
        if m.ndim == 3:
            m = m.any(axis=2)
        labels[m] = i + 1
        ids[i + 1] = int(ann.get("id", i + 1))
    return labels, ids
