"""Leaf instance detections: the container every detector returns, and the detector protocol.

Pure numpy. Pixel convention: a pixel (row r, column c) covers [c, c + 1) x [r, r + 1); boxes are
``x0, y0, x1, y1`` in those pixel-edge coordinates (x1, y1 exclusive), so a one-pixel mask at (r, c) has
the box ``(c, r, c + 1, r + 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from service.core.types import ScanCloud

LEAF_LABEL = 1
"""Class label of a leaf (0 is background, as in torchvision detection models)."""


def masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    """Tight boxes of instance masks.

    masks : (N, H, W) bool (or soft masks, where > 0 counts as inside).
    Returns (N, 4) float64 ``x0, y0, x1, y1`` (pixel edges, x1/y1 exclusive); all zeros for an empty mask.
    """
    masks = np.asarray(masks)
    n = masks.shape[0]
    boxes = np.zeros((n, 4), dtype=np.float64)
    if n == 0:
        return boxes
    inside: np.ndarray = masks if masks.dtype == bool else np.asarray(masks > 0)
    rows: np.ndarray = np.asarray(inside.any(axis=2))  # (N, H)
    cols: np.ndarray = np.asarray(inside.any(axis=1))  # (N, W)
    nonempty = rows.any(axis=1)
    h, w = masks.shape[1], masks.shape[2]
    r0 = np.argmax(rows, axis=1)
    r1 = h - np.argmax(rows[:, ::-1], axis=1)
    c0 = np.argmax(cols, axis=1)
    c1 = w - np.argmax(cols[:, ::-1], axis=1)
    boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3] = c0, r0, c1, r1
    boxes[~nonempty] = 0.0
    return boxes


@dataclass
class Detections:
    """N leaf instances found in one (H, W) image.

    masks : (N, H, W) bool instance masks (a detector's raw output may hold soft float masks in [0, 1];
        :func:`service.core.detection.postprocess.postprocess` turns them into bool).
    boxes : (N, 4) float ``x0, y0, x1, y1`` in pixels.
    scores : (N,) float confidence in [0, 1].
    labels : (N,) int class (1 = leaf).
    detector, detector_version, weights_sha256 : provenance, stored with every result.
    """

    masks: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    detector: str = "unknown"
    detector_version: str = "0"
    weights_sha256: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.masks = np.asarray(self.masks)
        if self.masks.ndim != 3:
            raise ValueError(f"masks must be (N, H, W), got shape {self.masks.shape}")
        n = self.masks.shape[0]
        self.boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4)
        self.scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        self.labels = np.asarray(self.labels, dtype=np.int64).reshape(-1)
        for name in ("boxes", "scores", "labels"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"{name} has {getattr(self, name).shape[0]} rows but there are {n} masks")

    # -- size and selection -------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.masks.shape[0])

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W) of the image the masks belong to."""
        return int(self.masks.shape[1]), int(self.masks.shape[2])

    def __getitem__(self, index: int | slice | np.ndarray | list[int]) -> Detections:
        """Select instances (an int, a slice, an int index array or an (N,) bool array); all fields together."""
        if isinstance(index, (int, np.integer)):
            i = int(index)
            if not -len(self) <= i < len(self):
                raise IndexError(f"detection index {i} out of range for {len(self)} detections")
            sel: Any = slice(i % len(self), i % len(self) + 1)
        else:
            sel = index
            if not isinstance(sel, slice):
                sel = np.asarray(sel)
                if sel.dtype == bool and sel.shape != (len(self),):
                    raise IndexError(f"bool index of shape {sel.shape} for {len(self)} detections")
        return Detections(
            masks=self.masks[sel],
            boxes=self.boxes[sel],
            scores=self.scores[sel],
            labels=self.labels[sel],
            detector=self.detector,
            detector_version=self.detector_version,
            weights_sha256=self.weights_sha256,
            extra=dict(self.extra),
        )

    # -- conversions --------------------------------------------------------------------------------
    def to_label_image(self) -> np.ndarray:
        """(H, W) int32 label image: instance i -> i + 1, background 0; overlaps go to the higher score."""
        h, w = self.image_shape
        out = np.zeros((h, w), dtype=np.int32)
        # paint in ascending score order so that the highest score is painted last and wins
        order = np.argsort(self.scores, kind="stable")
        for i in order:
            m = self.masks[i] > (0.5 if self.masks.dtype != bool else 0)
            out[m] = int(i) + 1
        return out

    def info(self) -> dict[str, Any]:
        """Provenance to store with results: name, version, weights_sha256."""
        return {
            "name": self.detector,
            "version": self.detector_version,
            "weights_sha256": self.weights_sha256,
        }

    @classmethod
    def empty(
        cls,
        h: int,
        w: int,
        *,
        detector: str = "unknown",
        detector_version: str = "0",
        weights_sha256: str | None = None,
    ) -> Detections:
        """No detections in an (h, w) image."""
        return cls(
            masks=np.zeros((0, int(h), int(w)), dtype=bool),
            boxes=np.zeros((0, 4)),
            scores=np.zeros(0),
            labels=np.zeros(0, dtype=np.int64),
            detector=detector,
            detector_version=detector_version,
            weights_sha256=weights_sha256,
        )

    @classmethod
    def from_label_image(
        cls,
        labels: np.ndarray,
        *,
        scores: np.ndarray | None = None,
        detector: str = "labels",
        detector_version: str = "0",
        weights_sha256: str | None = None,
    ) -> Detections:
        """Instances of an (H, W) integer label image (0 = background), in ascending label order.

        scores : (N,) per instance in that order; 1.0 when not given.
        The original label values are kept in ``extra["source_labels"]``.
        """
        labels = np.asarray(labels)
        if labels.ndim != 2:
            raise ValueError(f"label image must be (H, W), got shape {labels.shape}")
        ids = np.unique(labels)
        ids = ids[ids != 0]
        masks = labels[None, :, :] == ids[:, None, None] if ids.size else np.zeros((0, *labels.shape), bool)
        sc = np.ones(ids.size) if scores is None else np.asarray(scores, dtype=np.float64)
        det = cls(
            masks=masks,
            boxes=masks_to_boxes(masks),
            scores=sc,
            labels=np.full(ids.size, LEAF_LABEL, dtype=np.int64),
            detector=detector,
            detector_version=detector_version,
            weights_sha256=weights_sha256,
        )
        det.extra["source_labels"] = ids.astype(np.int64)
        return det


@runtime_checkable
class LeafDetector(Protocol):
    """Anything that finds leaf instances in an RGB image (and optionally its organized cloud)."""

    name: str
    version: str
    weights_sha256: str | None

    def detect(self, image: np.ndarray, cloud: ScanCloud | None = None) -> Detections:
        """image : (H, W, 3) uint8 RGB; cloud : the organized scan of the same pixels, or None."""
        ...
