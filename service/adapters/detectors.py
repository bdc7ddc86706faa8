"""Detector factory: ``get_detector("classical" | "maskrcnn", weights=..., device=...)``.

torch is imported only when the Mask R-CNN detector is asked for.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from service.core.detection.base import LeafDetector
from service.core.detection.classical import ClassicalDetector, ClassicalParams

DETECTORS = ("classical", "maskrcnn")


def get_detector(
    name: str = "classical",
    weights: str | None = None,
    device: str | None = None,
    params: Mapping[str, Any] | None = None,
) -> LeafDetector:
    """Build a leaf detector by name.

    classical : the default colour + 3D segmenter (no weights; ``weights`` must be None); ``params``
        overrides its :class:`ClassicalParams` by name (``LEAFGROW_DETECTOR_PARAMS``).
    maskrcnn : Mask R-CNN R50-FPN from a local leafgrow checkpoint (``weights`` required); ``device`` is
        "cpu", "cuda", "cuda:1", ... or None for CUDA when available.
    Raises ValueError for an unknown name or wrong arguments; ``DetectorWeightsError`` (a ValueError)
    for a bad weights file.
    """
    key = (name or "").strip().lower()
    if key == "classical":
        if weights is not None:
            raise ValueError("the classical detector takes no weights")
        return ClassicalDetector(ClassicalParams.from_overrides(params or {}))
    if key in ("maskrcnn", "mask-rcnn", "mask_rcnn"):
        if params:
            raise ValueError("detector parameters apply to the classical detector only")
        if not weights:
            raise ValueError(
                "the maskrcnn detector needs a weights file (train one with `leafgrow train-detector`)"
            )
        try:
            from service.adapters.maskrcnn import MaskRCNNDetector
        except ImportError as e:  # torch not installed
            raise ValueError(
                f"the maskrcnn detector needs torch and torchvision (pip install .[detect]): {e}"
            ) from e
        return MaskRCNNDetector(weights, device=device)
    raise ValueError(f"unknown detector {name!r}; choose one of: {', '.join(DETECTORS)}")
