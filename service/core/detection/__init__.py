"""Leaf instance detection: the Detections container, the LeafDetector protocol, the classical detector."""

from service.core.detection.base import LEAF_LABEL, Detections, LeafDetector, masks_to_boxes
from service.core.detection.classical import ClassicalDetector, ClassicalParams
from service.core.detection.matching import MatchResult, RecallPrecision, match_detections, recall_precision
from service.core.detection.postprocess import mask_iou_matrix, postprocess

__all__ = [
    "LEAF_LABEL",
    "ClassicalDetector",
    "ClassicalParams",
    "Detections",
    "LeafDetector",
    "MatchResult",
    "RecallPrecision",
    "mask_iou_matrix",
    "masks_to_boxes",
    "match_detections",
    "postprocess",
    "recall_precision",
]
