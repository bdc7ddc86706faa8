"""The one post-processing step shared by every detector (classical and Mask R-CNN).

Pure numpy: binarize soft masks, drop tiny instances, suppress duplicates by mask IoU, cap the count.
"""

from __future__ import annotations

import numpy as np

from service.core.detection.base import Detections, masks_to_boxes

DEFAULT_MIN_AREA_PX = 50
DEFAULT_MAX_DETECTIONS = 100


def _box_overlaps(boxes: np.ndarray, i: int, others: np.ndarray) -> np.ndarray:
    b = boxes[i]
    o = boxes[others]
    return (o[:, 0] < b[2]) & (o[:, 2] > b[0]) & (o[:, 1] < b[3]) & (o[:, 3] > b[1])


def mask_iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of bool masks a (N, H, W) and b (M, H, W) -> (N, M) float.

    Only pairs whose tight boxes overlap are intersected, and only inside the boxes' overlap.
    """
    a = np.asarray(a, dtype=bool)
    b = np.asarray(b, dtype=bool)
    out = np.zeros((a.shape[0], b.shape[0]), dtype=np.float64)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return out
    ba, bb = masks_to_boxes(a).astype(int), masks_to_boxes(b).astype(int)
    area_a = a.reshape(a.shape[0], -1).sum(axis=1)
    area_b = b.reshape(b.shape[0], -1).sum(axis=1)
    for i in range(a.shape[0]):
        x0 = np.maximum(ba[i, 0], bb[:, 0])
        y0 = np.maximum(ba[i, 1], bb[:, 1])
        x1 = np.minimum(ba[i, 2], bb[:, 2])
        y1 = np.minimum(ba[i, 3], bb[:, 3])
        for j in np.nonzero((x1 > x0) & (y1 > y0))[0]:
            inter = np.count_nonzero(a[i, y0[j] : y1[j], x0[j] : x1[j]] & b[j, y0[j] : y1[j], x0[j] : x1[j]])
            union = area_a[i] + area_b[j] - inter
            out[i, j] = inter / union if union else 0.0
    return out


def postprocess(
    detections: Detections,
    *,
    mask_threshold: float = 0.5,
    min_area_px: int = DEFAULT_MIN_AREA_PX,
    nms_iou: float = 0.5,
    max_detections: int = DEFAULT_MAX_DETECTIONS,
) -> Detections:
    """Clean raw detections; returns bool masks sorted by descending score.

    mask_threshold : soft masks (float, in [0, 1]) become ``mask >= mask_threshold``; bool masks are kept.
    min_area_px : instances with fewer mask pixels are dropped.
    nms_iou : greedy duplicate suppression in score order: an instance whose mask IoU with an already
        kept one is >= nms_iou is dropped (1.0 or more disables it).
    max_detections : at most this many instances (the highest scores) are kept.
    Boxes are recomputed as the tight boxes of the final masks.
    """
    masks = detections.masks
    if masks.dtype != bool:
        masks = masks >= mask_threshold
    n = masks.shape[0]
    if n == 0:
        return Detections(
            masks=masks.astype(bool),
            boxes=np.zeros((0, 4)),
            scores=np.zeros(0),
            labels=np.zeros(0, dtype=np.int64),
            detector=detections.detector,
            detector_version=detections.detector_version,
            weights_sha256=detections.weights_sha256,
            extra=dict(detections.extra),
        )
    areas = np.count_nonzero(masks.reshape(n, -1), axis=1)
    order = np.argsort(-detections.scores, kind="stable")
    order = order[areas[order] >= min_area_px]
    tight = masks_to_boxes(masks)
    boxes = tight.astype(int)
    kept: list[int] = []
    for i in order:
        if len(kept) >= max_detections:
            break
        if nms_iou < 1.0 and kept:
            k = np.asarray(kept)
            cand = k[_box_overlaps(boxes, int(i), k)]
            duplicate = False
            for j in cand:
                x0, y0 = max(boxes[i, 0], boxes[j, 0]), max(boxes[i, 1], boxes[j, 1])
                x1, y1 = min(boxes[i, 2], boxes[j, 2]), min(boxes[i, 3], boxes[j, 3])
                inter = np.count_nonzero(masks[i, y0:y1, x0:x1] & masks[j, y0:y1, x0:x1])
                union = areas[i] + areas[j] - inter
                if union and inter / union >= nms_iou:
                    duplicate = True
                    break
            if duplicate:
                continue
        kept.append(int(i))
    sel = np.asarray(kept, dtype=np.int64)
    out_masks = masks[sel]
    return Detections(
        masks=out_masks,
        boxes=tight[sel],
        scores=detections.scores[sel],
        labels=detections.labels[sel],
        detector=detections.detector,
        detector_version=detections.detector_version,
        weights_sha256=detections.weights_sha256,
        extra=dict(detections.extra),
    )
