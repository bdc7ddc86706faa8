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
