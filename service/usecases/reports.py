"""Read models: growth curves per leaf and plant, the accuracy report against caliper measurements."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from datetime import datetime
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy.orm import Session

from service.core import growth as growth_core
from service.core import metrics
from service.core.types import finite_or_none as _f
from service.db.models import Plant
from service.db.repositories import growth as growth_repo
from service.db.repositories import leaves as leaves_repo
from service.usecases.growth_models import (
    METRICS,
    SIGMA,
    cache_hit,
    cached_leaf_model,
    fit_inputs,
    fit_models,
    leaf_model,
    leaf_models,
    model_key,
    obs_dict,
    store,
)

__all__ = ["METRICS", "SIGMA", "accuracy", "cached_leaf_model", "growth_csv", "leaf_model", "leaf_models",
           "obs_dict", "plant_growth"]  # fmt: skip

# the C scanner behind json.loads, without its Python wrapper (not in the typeshed stubs)
_scan_json: Callable[[str, int], tuple[Any, int]] = json.JSONDecoder().scan_once  # type: ignore[attr-defined]


def _json_list(text: str | None) -> Any:
    """A JSON column read as text (from the database's own JSON text: no leading whitespace)."""
    if text is None:
        return None
    return [] if text == "[]" else _scan_json(text, 0)[0]


def plant_growth(s: Session, plant: Plant, metric: str, start: datetime | None, end: datetime | None) -> dict[str, Any]:
    """The growth report of one plant (:class:`service.api.schemas.GrowthReport`): every leaf's
    observations, model (cached on the leaf row; the missing ones fitted in one batch and stored) and
    alerts, and the plant's heights. Three queries of plain rows."""
    obs_rows, leaf_rows, height_rows = growth_repo.plant_growth_rows(s, plant.id, start, end)
    by_leaf: dict[str, list[dict[str, Any]]] = {}
    for oid, scan, at, L, W, SL, A, PA, Ls, Ws, cen, flags, mc, meth, pv, leaf in obs_rows:
        by_leaf.setdefault(leaf or "", []).append({
            "observation_id": oid, "scan_id": scan, "captured_at": at.isoformat(), "length_mm": L, "width_mm": W,
            "surface_length_mm": SL, "area_mm2": A, "projected_area_mm2": PA, "length_sigma_mm": Ls,
            "width_sigma_mm": Ws, "centroid_mm": _json_list(cen), "flags": _json_list(flags) or [],
            "match_confidence": mc, "method": meth, "pipeline_version": pv})  # fmt: skip
    leaves: dict[str, tuple[int, str, Any]] = {}  # id -> (number, status, models)
    alerts_by_leaf: dict[str, list[dict[str, Any]]] = {}
    for lid, number, lstatus, lmodels, aid, kind, astatus, scan, created in leaf_rows:
        leaves[lid] = (number, lstatus, lmodels and _scan_json(lmodels, 0)[0])
        if aid is not None:
            alerts_by_leaf.setdefault(lid, []).append(
                {"id": aid, "kind": kind, "status": astatus, "scan_id": scan, "created_at": created.isoformat()}
            )
    ordered = sorted(by_leaf.items(), key=lambda kv: leaves[kv[0]][0] if kv[0] in leaves else 0)
    models: dict[str, dict[str, Any]] = {}
    misses: list[tuple[str, str, list[dict[str, Any]]]] = []  # (leaf id, cache key or "", observations)
    for leaf_id, obs in ordered:
        lf = leaves.get(leaf_id)
        key = model_key(fit_inputs(obs, metric), metric) if lf is not None else ""
        hit = cache_hit(lf[2], metric, key) if lf is not None else None
        if hit is None:
            misses.append((leaf_id, key, obs))
        else:
            models[leaf_id] = hit
    if misses:
        fitted = fit_models([obs for _, _, obs in misses], metric)
        # a date window's fit is not the leaf's model: cache only fits over all of a leaf's observations
        windowed = start is not None or end is not None
        keep = [] if windowed else [m[0] for m in misses if m[1]]
        rows = {lf.id: lf for lf in leaves_repo.by_ids(s, keep)}
        for (leaf_id, key, _), model in zip(misses, fitted, strict=True):
            models[leaf_id] = model
            if leaf_id in rows:
                store(rows[leaf_id], metric, key, model)
    unseen = leaves_repo.views_of(s, [leaf_id for leaf_id, _ in ordered if leaf_id], start, end)
    out_leaves = []
    for leaf_id, obs in ordered:
        lf = leaves.get(leaf_id)
        out_leaves.append({
            "leaf_id": leaf_id, "number": lf[0] if lf else None, "name": f"L{lf[0]}" if lf else None,
            "status": lf[1] if lf else "unknown", "observations": obs,
            "model": models[leaf_id], "alerts": alerts_by_leaf.get(leaf_id, []),
            "out_of_view": unseen.get(leaf_id, []),
        })  # fmt: skip
    heights, h_times, h_values = [], [], []
    for scan, at, height, count in height_rows:
        heights.append({"scan_id": scan, "captured_at": at.isoformat(), "height_mm": height, "leaf_count": count})
        if height is not None:
            h_times.append(at)
            h_values.append(height)
    rate = math.nan
    if len(h_values) >= 2:
        rate = growth_core.weekly_growth_rate(growth_core.days_since(h_times), h_values)
    return {"plant_id": plant.id, "plant_code": plant.code, "metric": metric, "leaves": out_leaves,
            "height": heights, "height_weekly_growth_rate_mm": _f(rate)}


def growth_csv(report: dict[str, Any]) -> str:
    rows = []
    for leaf in report["leaves"]:
        for o in leaf["observations"]:
            rows.append({"plant_code": report["plant_code"], "leaf": leaf["name"], "leaf_id": leaf["leaf_id"],
                         "status": leaf["status"], "scan_id": o["scan_id"], "captured_at": o["captured_at"],
                         "length_mm": o["length_mm"], "width_mm": o["width_mm"],
                         "surface_length_mm": o["surface_length_mm"], "area_mm2": o["area_mm2"],
                         "length_sigma_mm": o["length_sigma_mm"], "width_sigma_mm": o["width_sigma_mm"],
                         "flags": ";".join(o["flags"])})
    cols = ["plant_code", "leaf", "leaf_id", "status", "scan_id", "captured_at", "length_mm", "width_mm",
            "surface_length_mm", "area_mm2", "length_sigma_mm", "width_sigma_mm", "flags"]
    return str(pd.DataFrame(rows, columns=cols).to_csv(index=False, float_format="%.2f"))


def accuracy(s: Session, farm_id: str, plant_id: str | None = None) -> dict[str, Any]:
    """Service vs caliper, like the paper's Table 3 (:class:`service.api.schemas.AccuracyReport`): each
    manual value is compared with the leaf's observation nearest in time (within 3 days)."""
    manual = growth_repo.manual_with_leaves(s, farm_id, plant_id)
    obs_by_leaf = leaves_repo.observations_of(s, {leaf.id for _, leaf in manual})
    pairs: dict[str, list[tuple[float, float]]] = {"length_mm": [], "width_mm": []}
    for mm, leaf in manual:
        obs = obs_by_leaf[leaf.id]
        if not obs:
            continue
        near = min(obs, key=lambda o: abs((o.captured_at - mm.measured_at).total_seconds()))
        if abs((near.captured_at - mm.measured_at).total_seconds()) > 3 * 86400:
            continue
        for m in pairs:
            manual_value, auto = getattr(mm, m), getattr(near, m)
            if manual_value is not None and auto is not None:
                pairs[m].append((float(auto), float(manual_value)))
    out: dict[str, Any] = {"plant_id": plant_id}
    for m, pr in pairs.items():
        if not pr:
            out[m] = {"n": 0, "error_percent": None, "rmse_mm": None, "r2": None}
            continue
        pred = np.array([p for p, _ in pr])
        true = np.array([t for _, t in pr])
        out[m] = {"n": len(pr), "error_percent": _f(metrics.error_percent(pred, true)),
                  "rmse_mm": _f(metrics.rmse(pred, true)),
                  "r2": _f(metrics.r2(pred, true)) if len(pr) >= 2 else None}
    return out
