import numpy as np

from service.core.metrics import error_percent, mask_iou_matrix, match_instances, r2, rmse


def test_known_values():
    t = np.array([10.0, 20.0, 30.0, 40.0])
    p = np.array([11.0, 19.0, 33.0, 40.0])
    assert np.isclose(rmse(p, t), np.sqrt((1 + 1 + 9) / 4))
    assert np.isclose(error_percent(p, t), 100 * np.mean([0.1, 0.05, 0.1, 0.0]))
    assert np.isclose(r2(p, t), 1 - 11 / 500)
    assert r2(t, t) == 1.0 and rmse(t, t) == 0.0


def test_nan_pairs_ignored():
    assert np.isclose(rmse([1.0, np.nan, 3.0], [1.0, 2.0, 5.0]), np.sqrt(2.0))
    assert np.isnan(rmse([np.nan], [1.0]))


def test_iou_and_matching():
    a = np.zeros((3, 10, 10), bool)
    b = np.zeros((2, 10, 10), bool)
    a[0, :5, :5] = True  # matches b0 exactly
    a[1, 5:, 5:] = True  # overlaps b1 by 25 of 25 + 50 - 25
    a[2, 0, 9] = True  # matches nothing
    b[0, :5, :5] = True
    b[1, 5:, 0:] = True
    iou = mask_iou_matrix(a, b)
    assert iou.shape == (3, 2)
    assert np.isclose(iou[0, 0], 1.0) and np.isclose(iou[1, 1], 25 / 50)
    pairs, prec, rec = match_instances(iou, threshold=0.5)
    assert pairs == [(0, 0), (1, 1)] and np.isclose(prec, 2 / 3) and rec == 1.0
    pairs, prec, rec = match_instances(iou, threshold=0.6)
    assert pairs == [(0, 0)] and np.isclose(rec, 0.5)
