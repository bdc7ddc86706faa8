"""Matching detections to ground-truth instances by mask IoU; recall and precision. Pure numpy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.core.detection.base import Detections


@dataclass(frozen=True)
class MatchResult:
    """One-to-one matches between detections and truth instances.

    pairs : (K, 2) int rows ``(detection index, truth label)``; ious : (K,) their mask IoU.
    unmatched_detections : detection indices with no truth at IoU >= threshold.
    unmatched_truth : truth labels with no detection.
    """

    pairs: np.ndarray
    ious: np.ndarray
    unmatched_detections: np.ndarray
    unmatched_truth: np.ndarray

    def truth_to_detection(self) -> dict[int, int]:
        return {int(t): int(d) for d, t in self.pairs}


def iou_with_label_image(
    mask: np.ndarray, truth: np.ndarray, n_labels: int, areas: np.ndarray | None = None
) -> np.ndarray:
    """IoU of one bool mask (H, W) with every instance 1..n_labels-1 of a label image -> (n_labels,).

    areas : (n_labels,) pixel count per label (``np.bincount(truth.ravel())``), computed when not given.
    """
    inter = np.bincount(truth[mask].ravel(), minlength=n_labels).astype(np.float64)
    if areas is None:
        areas = np.bincount(truth.ravel(), minlength=n_labels).astype(np.float64)
    union = areas + np.count_nonzero(mask) - inter
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    iou[0] = 0.0
    return iou


def match_detections(detections: Detections, truth: np.ndarray, *, iou_threshold: float = 0.5) -> MatchResult:
    """Greedy one-to-one matching in descending score order (as COCO does).

    truth : (H, W) int label image (0 = background), same shape as the masks.
    """
    truth = np.asarray(truth).astype(np.int64)
    if truth.shape != detections.image_shape:
        raise ValueError(f"truth shape {truth.shape} != detection masks {detections.image_shape}")
    n_labels = int(truth.max()) + 1 if truth.size else 1
    present = np.unique(truth)
    present = present[present != 0]
    taken = np.zeros(n_labels, dtype=bool)
    areas = np.bincount(truth.ravel(), minlength=n_labels).astype(np.float64)
    pairs: list[tuple[int, int]] = []
    ious: list[float] = []
    unmatched: list[int] = []
    masks = detections.masks if detections.masks.dtype == bool else detections.masks >= 0.5
    for i in np.argsort(-detections.scores, kind="stable"):
        iou = iou_with_label_image(masks[i], truth, n_labels, areas)
        iou[taken] = 0.0
        j = int(np.argmax(iou))
        if iou[j] >= iou_threshold and j != 0:
            taken[j] = True
            pairs.append((int(i), j))
            ious.append(float(iou[j]))
        else:
            unmatched.append(int(i))
    return MatchResult(
        pairs=np.asarray(pairs, dtype=np.int64).reshape(-1, 2),
        ious=np.asarray(ious, dtype=np.float64),
        unmatched_detections=np.asarray(unmatched, dtype=np.int64),
        unmatched_truth=np.asarray([t for t in present if not taken[t]], dtype=np.int64),
    )


@dataclass(frozen=True)
class RecallPrecision:
    """Counts at one IoU threshold. Recall over the evaluated truth set; precision over all detections."""

    true_positives: int
    n_truth: int
    n_detections: int
    false_positives: int

    @property
    def recall(self) -> float:
        return self.true_positives / self.n_truth if self.n_truth else 1.0

    @property
    def precision(self) -> float:
        return 1.0 - self.false_positives / self.n_detections if self.n_detections else 1.0


def recall_precision(
    detections: Detections,
    truth: np.ndarray,
    *,
    iou_threshold: float = 0.5,
    evaluate_labels: np.ndarray | None = None,
) -> RecallPrecision:
    """Recall over ``evaluate_labels`` (default: every truth instance) and precision over all detections.

    A detection matched to any truth instance (also one outside ``evaluate_labels``, e.g. a mostly hidden
    leaf) is not a false positive; one matched to nothing is.
    """
    m = match_detections(detections, truth, iou_threshold=iou_threshold)
    if evaluate_labels is None:
        ev = np.unique(truth)
        ev = ev[ev != 0]
    else:
        ev = np.asarray(evaluate_labels, dtype=np.int64)
    matched = set(int(t) for t in m.pairs[:, 1])
    tp = sum(1 for t in ev if int(t) in matched)
    return RecallPrecision(
        true_positives=tp,
        n_truth=int(ev.size),
        n_detections=len(detections),
        false_positives=int(m.unmatched_detections.size),
    )
