import json

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from service.adapters.coco import coco_labels
from service.adapters.errors import ScanFormatError


def _coco(tmp_path, anns, images=None):
    d = {"images": images or [{"id": 1, "file_name": "a.png", "width": 20, "height": 10}], "annotations": anns,
         "categories": [{"id": 1, "name": "leaf"}]}  # fmt: skip
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))
    return p


def test_polygons_and_both_rle_kinds(tmp_path):
    m = np.zeros((10, 20), np.uint8)
    m[6:9, 12:18] = 1
    rle = mask_utils.encode(np.asfortranarray(m))
    rle = {"size": rle["size"], "counts": rle["counts"].decode()}
    m2 = np.zeros((10, 20), np.uint8)
    m2[0:2, 0:3] = 1
    flat = m2.ravel(order="F")
    counts, cur, run = [], 0, 0
    for v in flat:
        if v == cur:
            run += 1
        else:
            counts.append(run)
            cur, run = v, 1
    counts.append(run)
    anns = [
        {"id": 30, "image_id": 1, "category_id": 1, "segmentation": rle},
        {"id": 10, "image_id": 1, "category_id": 1, "segmentation": [[2, 2, 8, 2, 8, 5, 2, 5]]},
        {"id": 20, "image_id": 1, "category_id": 1, "segmentation": {"size": [10, 20], "counts": counts}},
    ]
    labels, ids = coco_labels(_coco(tmp_path, anns), height=10, width=20)
    assert ids == {1: 10, 2: 20, 3: 30}  # sorted by annotation id -> labels 1..3
    assert (labels == 3).sum() == m.sum() and (labels[m > 0] == 3).all()
    assert (labels[0:2, 0:3] == 2).all()
    assert labels[3, 5] == 1 and 15 <= (labels == 1).sum() <= 28


def test_errors_name_coco(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("[]")
    with pytest.raises(ScanFormatError) as ei:
        coco_labels(p, height=10, width=20)
    assert ei.value.field == "coco"
    imgs = [
        {"id": 1, "file_name": "a.png", "width": 20, "height": 10},
        {"id": 2, "file_name": "b.png", "width": 20, "height": 10},
    ]
    with pytest.raises(ScanFormatError, match="say which"):
        coco_labels(_coco(tmp_path, [], imgs), height=10, width=20)
    labels, _ = coco_labels(_coco(tmp_path, [], imgs), height=10, width=20, image="b.png")
    assert labels.max() == 0
    with pytest.raises(ScanFormatError, match="20x10 but the scan is 30x10"):
        coco_labels(_coco(tmp_path, []), height=10, width=30)


# --- regressions for the crash classes bench/fuzz.py found (each was an AttributeError, TypeError,
# ValueError, KeyError or OverflowError instead of ScanFormatError) ---------------------------------------


def _raw(tmp_path, d):
    p = tmp_path / "raw.json"
    p.write_text(json.dumps(d, allow_nan=True))
    return p


@pytest.mark.parametrize(
    "d,msg",
    [
        ({"annotations": [None]}, "annotations[0] must be an object"),  # AttributeError
        ({"annotations": [{"id": 1, "segmentation": []}, [1.5, True]]}, "annotations[1] must be an object"),
        ({"annotations": [], "images": [[]]}, "images[0] must be an object"),
        ({"annotations": [], "images": [{"id": [None, False], "height": 10, "width": 20}]},
         "images[0].id must be an integer"),  # TypeError in int()
        ({"annotations": [], "images": [{"id": float("inf"), "height": 10, "width": 20}]},
         "images[0].id must be an integer"),  # OverflowError in int()
        ({"annotations": [], "images": [{"height": 10, "width": 20}]}, "images[0] has no id"),  # KeyError
        ({"annotations": [{"id": 1, "image_id": [{}], "segmentation": []}]},
         "annotations[0].image_id must be an integer"),
        ({"annotations": [{"id": [1], "segmentation": []}, {"id": 2, "segmentation": []}]},
         "annotations[0].id must be an integer"),  # TypeError: list < int in the sort
        ({"annotations": [{"id": 0.5, "segmentation": [[1, 1, 5, 1, 5, 5]]}]}, "annotations[0].id must be an integer"),
        ({"annotations": [{"id": True, "segmentation": []}]}, "annotations[0].id must be an integer"),
    ],
)  # fmt: skip
def test_non_object_items_and_bad_ids_are_rejected(tmp_path, d, msg):
    with pytest.raises(ScanFormatError) as ei:
        coco_labels(_raw(tmp_path, d), height=10, width=20)
    assert ei.value.field == "coco" and msg in str(ei.value)


def test_integral_float_ids_still_read(tmp_path):
    d = {"images": [{"id": 1.0, "height": 10, "width": 20}],
         "annotations": [{"id": 7.0, "image_id": 1, "segmentation": [[2, 2, 8, 2, 8, 5, 2, 5]]}]}  # fmt: skip
    labels, ids = coco_labels(_raw(tmp_path, d), height=10, width=20)
    assert ids == {1: 7} and 15 <= (labels == 1).sum() <= 28


@pytest.mark.parametrize(
    "seg,msg",
    [
        ({"size": [10, 20], "counts": [-525038, 10]}, "non-negative"),  # OverflowError in frPyObjects
        ({"size": [10, 20], "counts": [2**40]}, "cover 10x20 = 200 pixels"),  # OverflowError (uint32)
        ({"size": [10, 20], "counts": [150, 60]}, "they cover 210"),  # past the mask: C decoder overrun
        ({"size": [10, 20], "counts": [100.5, 100]}, "RLE count must be an integer"),
        ({"size": [10, 20], "counts": ["5"]}, "RLE count must be an integer"),
        ({"size": [10, 20], "counts": {"a": 1}}, "list of integers or a string"),
        ({"size": [10, 20], "counts": "P"}, "end in the middle of a run length"),  # C reads past the end
        ({"size": [10, 20], "counts": "\u00e9"}, "not an RLE character"),
        ({"size": [10, 20], "counts": "01"}, "they cover 1"),
        ({"size": 7, "counts": [200]}, "RLE size 7 differs"),
        ([[0, 0, float("inf"), 0, 5, 5]], "not finite"),
        ([[0, 0, 1e300, 0, 5, 5]], "out of range"),
        ([[0, 0, 10**400, 0, 5, 5]], "out of range"),  # OverflowError in float()
        ([[0, 0, "a", 0, 5, 5]], "not a list of numbers"),
        ([3], "not a list of numbers"),
    ],
)
def test_bad_segmentations_are_rejected(tmp_path, seg, msg):
    p = _raw(tmp_path, {"annotations": [{"id": 1, "segmentation": seg}]})
    with pytest.raises(ScanFormatError) as ei:
        coco_labels(p, height=10, width=20)
    assert ei.value.field == "coco" and msg in str(ei.value), str(ei.value)


def test_compressed_rle_string_decoder_matches_pycocotools(tmp_path):
    """Our Python run-length decoder (which checks the string before the C code sees it) reads what
    pycocotools writes: the labels equal the encoded masks exactly."""
    rng = np.random.default_rng(3)
    anns, masks = [], []
    for k in range(1, 6):
        m = (rng.random((10, 20)) < 0.2 * k).astype(np.uint8)
        rle = mask_utils.encode(np.asfortranarray(m))
        anns.append({"id": k, "segmentation": {"size": [10, 20], "counts": rle["counts"].decode()}})
        masks.append(m.astype(bool))
    labels, _ = coco_labels(_raw(tmp_path, {"annotations": anns}), height=10, width=20)
    want = np.zeros((10, 20), np.int32)
    for k, m in enumerate(masks, start=1):
        want[m] = k
    np.testing.assert_array_equal(labels, want)
