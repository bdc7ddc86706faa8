"""Detections container, postprocess and IoU matching: known answers on small hand-made masks."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.detection import (
    ClassicalDetector,
    Detections,
    LeafDetector,
    mask_iou_matrix,
    masks_to_boxes,
    match_detections,
    postprocess,
    recall_precision,
)


def _rect(h: int, w: int, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    m = np.zeros((h, w), bool)
    m[r0:r1, c0:c1] = True
    return m


def _dets() -> Detections:
    masks = np.stack([_rect(20, 30, 2, 6, 3, 10), _rect(20, 30, 4, 12, 8, 20), _rect(20, 30, 15, 18, 25, 30)])
    return Detections(
        masks=masks,
        boxes=masks_to_boxes(masks),
        scores=[0.9, 0.95, 0.3],
        labels=[1, 1, 1],
        detector="t",
        detector_version="1",
        weights_sha256="ab",
    )


def test_boxes_are_pixel_edges() -> None:
    b = masks_to_boxes(np.stack([_rect(20, 30, 2, 6, 3, 10), np.zeros((20, 30), bool)]))
    np.testing.assert_array_equal(b, [[3, 2, 10, 6], [0, 0, 0, 0]])


def test_indexing_filters_all_fields_together() -> None:
    d = _dets()
    assert len(d) == 3
    one = d[1]
    assert len(one) == 1 and one.scores[0] == 0.95 and one.masks.shape == (1, 20, 30)
    np.testing.assert_array_equal(one.boxes[0], [8, 4, 20, 12])
    sel = d[d.scores > 0.5]
    assert len(sel) == 2 and sel.weights_sha256 == "ab" and sel.detector == "t"
    assert len(d[1:]) == 2 and len(d[np.array([2, 0])]) == 2 and d[np.array([2, 0])].scores[0] == 0.3
    assert d[-1].scores[0] == 0.3
    with pytest.raises(IndexError):
        d[3]
    with pytest.raises(IndexError):
        d[np.array([True, False])]


def test_label_image_resolves_overlaps_by_score() -> None:
    d = _dets()
    lab = d.to_label_image()
    assert lab.dtype == np.int32 and lab.shape == (20, 30)
    assert lab[5, 9] == 2  # overlap of 0 and 1: instance 1 has the higher score -> label 2
    assert lab[3, 4] == 1 and lab[16, 26] == 3 and lab[0, 0] == 0
    # lower the score of instance 1: the overlap goes to instance 0
    d.scores[1] = 0.1
    assert d.to_label_image()[5, 9] == 1


def test_empty_and_from_label_image_round_trip() -> None:
    e = Detections.empty(7, 9, detector="x")
    assert len(e) == 0 and e.masks.shape == (0, 7, 9) and e.to_label_image().sum() == 0
    assert e.info() == {"name": "x", "version": "0", "weights_sha256": None}
    lab = np.zeros((10, 12), np.int32)
    lab[1:4, 1:5] = 7
    lab[6:9, 3:11] = 3
    d = Detections.from_label_image(lab, detector="truth")
    assert len(d) == 2
    np.testing.assert_array_equal(d.extra["source_labels"], [3, 7])
    np.testing.assert_array_equal(d.boxes, [[3, 6, 11, 9], [1, 1, 5, 4]])
    back = d.to_label_image()
    assert set(np.unique(back)) == {0, 1, 2}
    np.testing.assert_array_equal(back == 1, lab == 3)
    with pytest.raises(ValueError):
        Detections(masks=np.zeros((2, 4, 4), bool), boxes=np.zeros((1, 4)), scores=[1, 1], labels=[1, 1])


def test_postprocess_thresholds_soft_masks_drops_small_and_duplicates() -> None:
    h, w = 40, 40
    soft = np.zeros((4, h, w), np.float32)
    soft[0, 5:25, 5:25] = 0.9  # 400 px
    soft[1, 6:25, 5:25] = 0.8  # duplicate of 0 (IoU 0.95), lower score
    soft[2, 5:25, 5:25] = 0.3  # below mask threshold everywhere -> empty
    soft[3, 30:33, 30:33] = 0.9  # 9 px: too small
    d = Detections(masks=soft, boxes=np.zeros((4, 4)), scores=[0.7, 0.6, 0.99, 0.8], labels=[1, 1, 1, 1])
    out = postprocess(d, mask_threshold=0.5, min_area_px=20, nms_iou=0.5)
    assert out.masks.dtype == bool and len(out) == 1 and out.scores[0] == 0.7
    np.testing.assert_array_equal(out.boxes[0], [5, 5, 25, 25])
    # duplicate suppression off: both big ones stay, sorted by score
    out2 = postprocess(d, min_area_px=20, nms_iou=1.0)
    np.testing.assert_allclose(out2.scores, [0.7, 0.6])
    assert len(postprocess(d, min_area_px=20, nms_iou=1.0, max_detections=1)) == 1
    assert len(postprocess(Detections.empty(5, 5))) == 0


def test_mask_iou_and_matching() -> None:
    a = np.stack([_rect(20, 20, 0, 10, 0, 10)])
    b = np.stack([_rect(20, 20, 0, 10, 5, 15), _rect(20, 20, 12, 20, 12, 20)])
    np.testing.assert_allclose(mask_iou_matrix(a, b), [[50 / 150, 0.0]])
    truth = np.zeros((20, 20), np.int32)
    truth[0:10, 0:10] = 1
    truth[12:20, 12:20] = 2
    truth[0:5, 15:20] = 3  # never detected
    masks = np.stack([_rect(20, 20, 0, 10, 0, 9), _rect(20, 20, 0, 10, 0, 10), _rect(20, 20, 12, 20, 12, 20)])
    d = Detections(masks=masks, boxes=masks_to_boxes(masks), scores=[0.9, 0.8, 0.7], labels=[1, 1, 1])
    m = match_detections(d, truth, iou_threshold=0.5)
    assert m.truth_to_detection() == {1: 0, 2: 2}  # the higher score takes truth 1; det 1 is a duplicate
    np.testing.assert_array_equal(m.unmatched_detections, [1])
    np.testing.assert_array_equal(m.unmatched_truth, [3])
    rp = recall_precision(d, truth)
    assert rp.recall == pytest.approx(2 / 3) and rp.precision == pytest.approx(2 / 3)
    rp2 = recall_precision(d, truth, evaluate_labels=np.array([1, 2]))
    assert rp2.recall == 1.0


def test_classical_detector_satisfies_protocol() -> None:
    det = ClassicalDetector()
    assert isinstance(det, LeafDetector)
    assert det.name == "classical" and det.weights_sha256 is None and det.version
