"""Accuracy metrics and instance matching (pure numpy/scipy).

* ``rmse(pred, true)`` = sqrt(mean((pred - true)^2)); ``r2`` = 1 - SS_res / SS_tot (coefficient of
  determination of pred as a predictor of true); ``error_percent`` = mean(|pred - true| / |true|) x 100.
  Pairs where either value is NaN are ignored; NaN when nothing is left.
* ``mask_iou_matrix(a, b)``: IoU between every mask of ``a`` (Na, H, W) bool and ``b`` (Nb, H, W).
* ``match_instances(iou, threshold)``: one-to-one matching maximising total IoU among pairs with
  IoU >= threshold (Hungarian); precision = matches / Na (predictions), recall = matches / Nb (truth).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment


def _pairs(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(pred, dtype=np.float64).ravel()
    t = np.asarray(true, dtype=np.float64).ravel()
    if p.shape != t.shape:
        raise ValueError(f"pred has {p.size} values, true has {t.size}")
    ok = np.isfinite(p) & np.isfinite(t)
    return p[ok], t[ok]


def rmse(pred: np.ndarray, true: np.ndarray) -> float:
    p, t = _pairs(pred, true)
    return float(np.sqrt(np.mean((p - t) ** 2))) if p.size else float("nan")


def r2(pred: np.ndarray, true: np.ndarray) -> float:
    p, t = _pairs(pred, true)
    if p.size < 2:
        return float("nan")
    ss_tot = float(np.sum((t - t.mean()) ** 2))
    if ss_tot == 0:
        return float("nan")
    return 1.0 - float(np.sum((p - t) ** 2)) / ss_tot


def error_percent(pred: np.ndarray, true: np.ndarray) -> float:
    p, t = _pairs(pred, true)
    ok = t != 0
    return float(np.mean(np.abs(p[ok] - t[ok]) / np.abs(t[ok])) * 100.0) if ok.any() else float("nan")


def mask_iou_matrix(a_masks: np.ndarray, b_masks: np.ndarray) -> np.ndarray:
    """(Na, Nb) IoU of boolean masks a (Na, H, W) and b (Nb, H, W)."""
    a = np.asarray(a_masks, dtype=bool).reshape(len(a_masks), -1)
    b = np.asarray(b_masks, dtype=bool).reshape(len(b_masks), -1)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros((a.shape[0], b.shape[0]))
    af, bf = a.astype(np.float32), b.astype(np.float32)
    inter = af @ bf.T
    union = a.sum(1)[:, None] + b.sum(1)[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return iou.astype(np.float64)


def match_instances(iou: np.ndarray, threshold: float = 0.5) -> tuple[list[tuple[int, int]], float, float]:
    """(matched (i_pred, j_true) pairs, precision, recall); see module."""
    iou = np.asarray(iou, dtype=np.float64)
    na, nb = iou.shape
    if na == 0 or nb == 0:
        return [], (float("nan") if na == 0 else 0.0), (float("nan") if nb == 0 else 0.0)
    cost = np.where(iou >= threshold, -iou, 0.0)
    rows, cols = linear_sum_assignment(cost)
    pairs = [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if iou[i, j] >= threshold]
    return pairs, len(pairs) / na, len(pairs) / nb
