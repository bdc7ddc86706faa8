"""COCO instance-segmentation files: reading (CVAT, Label Studio, the simulator) and COCO-AP evaluation.

``read_coco(coco_json, images_dir)`` -> :class:`CocoDataset` with one :class:`CocoImage` per image;
``dataset.masks(i)`` decodes polygons and RLE (compressed or uncompressed) into (N, H, W) bool masks.
Malformed files raise ``ScanFormatError(field="coco")`` naming the problem.

``evaluate_coco(coco_json, images_dir, detector)`` runs a detector over the images and returns COCO AP,
AP50, AP75 (pycocotools ``COCOeval``, ``iouType="segm"``), plus recall and precision at mask IoU 0.5 and
seconds per image. Ground-truth ``iscrowd`` flags are ignored (CVAT exports every mask as a "crowd" RLE).
"""

from __future__ import annotations

import contextlib
import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.adapters.errors import ScanFormatError
from service.core.detection.base import Detections, LeafDetector
from service.core.detection.matching import recall_precision
from service.core.types import ScanCloud

LEAF_CATEGORY_NAMES = ("leaf", "leaves", "Leaf")


def _err(msg: str) -> ScanFormatError:
    return ScanFormatError(msg, field="coco")


@dataclass
class CocoImage:
    id: int
    file_name: str
    width: int
    height: int
    path: Path
    annotations: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class CocoDataset:
    """A COCO instance-segmentation set restricted to the leaf category."""

    images: list[CocoImage]
    category_id: int
    category_name: str
    source: Path

    def __len__(self) -> int:
        return len(self.images)

    def load_image(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of image i."""
        from PIL import Image, UnidentifiedImageError

        im = self.images[i]
        try:
            with Image.open(im.path) as f:
                arr = np.asarray(f.convert("RGB"))
        except (OSError, UnidentifiedImageError) as e:
            raise ScanFormatError(f"cannot read image {im.path}: {e}", field="image") from e
        if arr.shape[:2] != (im.height, im.width):
            raise _err(
                f"image {im.file_name} is {arr.shape[1]}x{arr.shape[0]} but the COCO file says "
                f"{im.width}x{im.height}"
            )
        return arr

    def masks(self, i: int) -> np.ndarray:
        """(N, H, W) bool instance masks of image i's leaf annotations, in file order."""
        im = self.images[i]
        out = np.zeros((len(im.annotations), im.height, im.width), dtype=bool)
        for k, ann in enumerate(im.annotations):
            out[k] = decode_segmentation(ann["segmentation"], im.height, im.width, ann_id=ann.get("id"))
        return out

    def label_image(self, i: int) -> np.ndarray:
        """(H, W) int32: annotation k -> k + 1 (later annotations win where masks overlap)."""
        m = self.masks(i)
        lab = np.zeros(m.shape[1:], dtype=np.int32)
        for k in range(m.shape[0]):
            lab[m[k]] = k + 1
        return lab


def decode_segmentation(seg: Any, h: int, w: int, *, ann_id: Any = None) -> np.ndarray:
    """COCO segmentation (polygon list, uncompressed RLE dict or compressed RLE dict) -> (h, w) bool."""
    from pycocotools import mask as mask_utils

    where = f"annotation {ann_id}: " if ann_id is not None else ""
    try:
        if isinstance(seg, list):
            polys = [list(map(float, p)) for p in seg if len(p) > 0]
            for p in polys:
                if len(p) < 6 or len(p) % 2:
                    raise _err(f"{where}polygon needs an even number (>= 6) of coordinates, got {len(p)}")
            if not polys:
                return np.zeros((h, w), dtype=bool)
            rles = mask_utils.frPyObjects(polys, h, w)
            rle = mask_utils.merge(rles)
        elif isinstance(seg, dict) and "counts" in seg and "size" in seg:
            size = [int(s) for s in seg["size"]]
            if size != [h, w]:
                raise _err(f"{where}RLE size {size} != image size [{h}, {w}]")
            if isinstance(seg["counts"], list):
                counts = [int(c) for c in seg["counts"]]
                if any(c < 0 for c in counts) or sum(counts) != h * w:
                    raise _err(f"{where}uncompressed RLE counts sum to {sum(counts)}, expected {h * w}")
                rle = mask_utils.frPyObjects({"counts": counts, "size": size}, h, w)
            else:
                counts = seg["counts"]
                rle = {"counts": counts.encode() if isinstance(counts, str) else counts, "size": size}
        else:
            raise _err(f"{where}segmentation must be a polygon list or an RLE dict, got {type(seg).__name__}")
        m = mask_utils.decode(rle)
    except ScanFormatError:
        raise
    except (TypeError, ValueError, KeyError) as e:
        raise _err(f"{where}cannot decode segmentation: {e}") from e
    if m.ndim == 3:
        m = m.any(axis=2)
    return m.astype(bool)


def _resolve(images_dir: Path, file_name: str) -> Path:
    """Find an image: as given, relative to images_dir, or by its base name (Label Studio prefixes paths)."""
    cands = [images_dir / file_name, images_dir / Path(file_name.replace("\\", "/")).name]
    for c in cands:
        if c.is_file():
            return c
    return cands[0]


def read_coco(coco_json: str | Path, images_dir: str | Path, *, check_files: bool = True) -> CocoDataset:
    """Read a COCO instance-segmentation export; keep the leaf category (or the only category)."""
    coco_json, images_dir = Path(coco_json), Path(images_dir)
    if not coco_json.is_file():
        raise _err(f"COCO file not found: {coco_json}")
    if not images_dir.is_dir():
        raise _err(f"images directory not found: {images_dir}")
    try:
        data = json.loads(coco_json.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _err(f"{coco_json.name} is not valid JSON: {e}") from e
    if not isinstance(data, dict):
        raise _err(f"{coco_json.name}: top level must be an object")
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise _err(f"{coco_json.name}: missing or non-list '{key}'")
    cats = data["categories"]
    try:
        by_name = {str(c["name"]): int(c["id"]) for c in cats}
    except (KeyError, TypeError, ValueError) as e:
        raise _err(f"{coco_json.name}: every category needs 'id' and 'name'") from e
    leaf = [n for n in by_name if n.lower() in {x.lower() for x in LEAF_CATEGORY_NAMES}]
    if leaf:
        cat_name = leaf[0]
    elif len(by_name) == 1:
        cat_name = next(iter(by_name))
    else:
        raise _err(f"{coco_json.name}: no 'leaf' category among {sorted(by_name)}")
    cat_id = by_name[cat_name]
    images: dict[int, CocoImage] = {}
    for k, im in enumerate(data["images"]):
        try:
            iid, fn, w, h = int(im["id"]), str(im["file_name"]), int(im["width"]), int(im["height"])
        except (KeyError, TypeError, ValueError) as e:
            raise _err(f"{coco_json.name}: images[{k}] needs id, file_name, width, height ({e})") from e
        if w <= 0 or h <= 0:
            raise _err(f"{coco_json.name}: image {iid} has size {w}x{h}")
        if iid in images:
            raise _err(f"{coco_json.name}: duplicate image id {iid}")
        path = _resolve(images_dir, fn)
        if check_files and not path.is_file():
            raise _err(f"image file of image {iid} not found: {path}")
        images[iid] = CocoImage(iid, fn, w, h, path)
    for k, ann in enumerate(data["annotations"]):
        if not isinstance(ann, dict) or "image_id" not in ann or "segmentation" not in ann:
            raise _err(f"{coco_json.name}: annotations[{k}] needs image_id and segmentation")
        try:
            iid = int(ann["image_id"])
        except (TypeError, ValueError) as e:
            raise _err(f"{coco_json.name}: annotations[{k}] has a bad image_id") from e
        if iid not in images:
            raise _err(f"{coco_json.name}: annotations[{k}] refers to unknown image {iid}")
        if int(ann.get("category_id", cat_id)) != cat_id:
            continue
        images[iid].annotations.append(ann)
    return CocoDataset(list(images.values()), cat_id, cat_name, coco_json)


CloudFor = Callable[[CocoImage], ScanCloud | None]


def evaluate_coco(
    coco_json: str | Path,
    images_dir: str | Path,
    detector: LeafDetector,
    *,
    cloud_for: CloudFor | None = None,
    iou_threshold: float = 0.5,
    progress: bool = False,
) -> dict[str, Any]:
    """COCO mask AP of ``detector`` on an annotated set.

    cloud_for : optional function giving the organized cloud of an image (the classical detector uses it).
    Returns ``{"AP", "AP50", "AP75", "APs", "APm", "APl", "AR100"}`` in percent, ``recall50``/``precision50``
    (fractions, at mask IoU ``iou_threshold``), ``n_images``, ``n_truth``, ``n_detections``,
    ``seconds_per_image`` and the detector's ``info``.
    """
    from pycocotools import mask as mask_utils
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    ds = read_coco(coco_json, images_dir)
    gt_anns: list[dict[str, Any]] = []
    results: list[dict[str, Any]] = []
    tp = n_truth = n_det = fp = 0
    seconds = 0.0
    it: Any = range(len(ds))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"eval {getattr(detector, 'name', 'detector')}", unit="img")
    ann_id = 1
    for i in it:
        im = ds.images[i]
        image = ds.load_image(i)
        gt_masks = ds.masks(i)
        for m in gt_masks:
            rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
            area = float(mask_utils.area(rle))
            bbox = [float(v) for v in mask_utils.toBbox(rle)]
            rle["counts"] = rle["counts"].decode("ascii")
            gt_anns.append(
                {"id": ann_id, "image_id": im.id, "category_id": 1, "segmentation": rle, "area": area,
                 "bbox": bbox, "iscrowd": 0}
            )  # fmt: skip
            ann_id += 1
        cloud = cloud_for(im) if cloud_for is not None else None
        t0 = time.perf_counter()
        det: Detections = detector.detect(image, cloud)
        seconds += time.perf_counter() - t0
        masks = det.masks if det.masks.dtype == bool else det.masks >= 0.5
        for k in range(len(det)):
            rle = mask_utils.encode(np.asfortranarray(masks[k].astype(np.uint8)))
            rle["counts"] = rle["counts"].decode("ascii")
            results.append(
                {"image_id": im.id, "category_id": 1, "segmentation": rle, "score": float(det.scores[k])}
            )
        truth = np.zeros((im.height, im.width), dtype=np.int32)
        for k in range(gt_masks.shape[0]):
            truth[gt_masks[k]] = k + 1
        rp = recall_precision(det, truth, iou_threshold=iou_threshold)
        tp += rp.true_positives
        n_truth += rp.n_truth
        n_det += rp.n_detections
        fp += rp.false_positives
    out: dict[str, Any] = {
        "n_images": len(ds),
        "n_truth": n_truth,
        "n_detections": n_det,
        "recall50": tp / n_truth if n_truth else 1.0,
        "precision50": 1.0 - fp / n_det if n_det else 1.0,
        "seconds_per_image": seconds / max(len(ds), 1),
        "detector": {
            "name": getattr(detector, "name", "?"),
            "version": getattr(detector, "version", "?"),
            "weights_sha256": getattr(detector, "weights_sha256", None),
        },
    }
    keys = ("AP", "AP50", "AP75", "APs", "APm", "APl", "AR1", "AR10", "AR100")
    if not results or not gt_anns:
        out.update({k: 0.0 for k in keys})
        return out
    gt_data = {
        "images": [
            {"id": im.id, "width": im.width, "height": im.height, "file_name": im.file_name}
            for im in ds.images
        ],
        "annotations": gt_anns,
        "categories": [{"id": 1, "name": "leaf"}],
    }
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = gt_data
        gt.createIndex()
        dt = gt.loadRes(results)
        ev = COCOeval(gt, dt, iouType="segm")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    stats = [float(s) for s in ev.stats]
    # stats order: AP, AP50, AP75, APs, APm, APl, AR1, AR10, AR100, ARs, ARm, ARl; -1 means "no such objects"
    out.update({k: (100.0 * v if v >= 0 else float("nan")) for k, v in zip(keys[:6], stats[:6], strict=True)})
    out.update(
        {k: (100.0 * v if v >= 0 else float("nan")) for k, v in zip(keys[6:], stats[6:9], strict=True)}
    )
    return out


def write_coco(
    out_json: str | Path,
    images: list[tuple[str, np.ndarray]],
    *,
    category_name: str = "leaf",
) -> None:
    """Write (file_name, (H, W) int label image) pairs as a COCO file with compressed-RLE leaf masks."""
    from pycocotools import mask as mask_utils

    imgs, anns = [], []
    aid = 1
    for iid, (fn, lab) in enumerate(images, start=1):
        lab = np.asarray(lab)
        imgs.append({"id": iid, "file_name": fn, "width": int(lab.shape[1]), "height": int(lab.shape[0])})
        for v in np.unique(lab):
            if v == 0:
                continue
            rle = mask_utils.encode(np.asfortranarray((lab == v).astype(np.uint8)))
            area = float(mask_utils.area(rle))
            bbox = [float(b) for b in mask_utils.toBbox(rle)]
            rle["counts"] = rle["counts"].decode("ascii")
            anns.append({"id": aid, "image_id": iid, "category_id": 1, "segmentation": rle, "area": area,
                         "bbox": bbox, "iscrowd": 0})  # fmt: skip
            aid += 1
    Path(out_json).write_text(
        json.dumps({"images": imgs, "annotations": anns, "categories": [{"id": 1, "name": category_name}]})
    )
