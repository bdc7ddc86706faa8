"""The classical detector on simulated greenhouse scans (service.synthetic), with asserted recall/precision."""

from __future__ import annotations

import numpy as np
import pytest

synthetic = pytest.importorskip("service.synthetic")

from service.core.detection import ClassicalDetector, recall_precision  # noqa: E402

MIN_VISIBLE = 0.8
MIN_PIXELS = 150  # at 480 x 300 one pixel is about 1 mm^2: leaves under ~150 mm^2 are a few pixels wide


@pytest.fixture(scope="module")
def scans():  # type: ignore[no-untyped-def]
    cfg = synthetic.SimConfig().at_resolution(480, 300)
    return list(synthetic.simulate_season(2, 4, seed=3, config=cfg))


def _evaluated(scan) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.array(
        [
            leaf["label"]
            for leaf in scan.truth["leaves"]
            if leaf.get("label")
            and leaf["visible_fraction"] >= MIN_VISIBLE
            and not leaf["truncated"]
            and leaf["visible_pixels"] >= MIN_PIXELS
        ],
        dtype=np.int64,
    )


def test_recall_and_precision_on_simulated_season(scans) -> None:  # type: ignore[no-untyped-def]
    det = ClassicalDetector()
    tp = n_truth = n_det = fp = 0
    for scan in scans:
        d = det.detect(scan.image, scan.cloud)
        assert d.masks.shape[1:] == scan.labels.shape
        rp = recall_precision(d, scan.labels.astype(np.int64), evaluate_labels=_evaluated(scan))
        tp += rp.true_positives
        n_truth += rp.n_truth
        n_det += rp.n_detections
        fp += rp.false_positives
    assert n_truth > 60
    recall, precision = tp / n_truth, 1 - fp / n_det
    # thresholds a little under what the default detector gives on this season
    assert recall >= 0.9, f"recall {recall:.3f}"
    assert precision >= 0.91, f"precision {precision:.3f}"


def test_colour_only_still_finds_most_leaves(scans) -> None:  # type: ignore[no-untyped-def]
    scan = scans[-1]
    d = ClassicalDetector().detect(scan.image, None)
    rp = recall_precision(d, scan.labels.astype(np.int64), evaluate_labels=_evaluated(scan))
    assert rp.recall >= 0.8 and rp.precision >= 0.85
