"""Read models: growth curves per leaf and plant, the accuracy report against caliper measurements."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.core import growth as growth_core
from service.core import metrics
from service.core.types import finite_or_none as _f
from service.db.models import Alert, Leaf, LeafObservation, ManualMeasurement, Plant, PlantObservation

METRICS = ("length_mm", "width_mm", "area_mm2", "surface_length_mm")
SIGMA = {"length_mm": "length_sigma_mm", "width_mm": "width_sigma_mm", "surface_length_mm": "length_sigma_mm"}
UNRELIABLE = {"border", "occluded", "too_few_points", "fit_failed"}


def obs_dict(o: LeafObservation) -> dict[str, Any]:
    return {
        "observation_id": o.id, "scan_id": o.scan_id, "captured_at": o.captured_at.isoformat(),
        "length_mm": o.length_mm, "width_mm": o.width_mm, "surface_length_mm": o.surface_length_mm,
        "area_mm2": o.area_mm2, "projected_area_mm2": o.projected_area_mm2,
        "length_sigma_mm": o.length_sigma_mm, "width_sigma_mm": o.width_sigma_mm,
        "centroid_mm": o.centroid_mm, "flags": o.flags or [], "match_confidence": o.match_confidence,
        "method": o.method, "pipeline_version": o.pipeline_version,
    }


def _model_key(good: list[LeafObservation], metric: str) -> str:
    import hashlib

    h = hashlib.sha1(metric.encode())
    for o in good:
        h.update(f"{o.id}:{getattr(o, metric)!r}:{o.captured_at.isoformat()};".encode())
    return h.hexdigest()


def _good(obs: list[LeafObservation], metric: str) -> list[LeafObservation]:
    return [o for o in obs if getattr(o, metric) is not None and not (set(o.flags or ()) & UNRELIABLE)]


def cached_leaf_model(leaf: Leaf | None, obs: list[LeafObservation], metric: str) -> dict[str, Any]:
    """The leaf's growth model for ``metric``, fitted once per set of observations and kept on the leaf
    row (a logistic fit costs tens of ms; the growth endpoint reads many leaves)."""
    if leaf is None:
        return leaf_model(obs, metric)
    key = _model_key(_good(obs, metric), metric)
    cache = dict(leaf.models or {})
    hit = cache.get(metric)
    if isinstance(hit, dict) and hit.get("key") == key:
        return dict(hit["model"])
    model = leaf_model(obs, metric)
    cache[metric] = {"key": key, "model": model}
    leaf.models = cache  # written with the request's (or the pipeline's) commit
    return model


def leaf_model(obs: list[LeafObservation], metric: str) -> dict[str, Any]:
    good = _good(obs, metric)
    if not good:
        return {"model": "logistic", "ok": False, "reason": "no_valid_observations"}
    times = [o.captured_at for o in good]
    t = growth_core.days_since(times)
    y = np.array([float(getattr(o, metric)) for o in good])
    sig_col = SIGMA.get(metric)
    sigma = np.array([float(getattr(o, sig_col) or np.nan) for o in good]) if sig_col else None
    fit = growth_core.fit_logistic(t, y, sigma=sigma)
    out = fit.to_dict()
    out.pop("cov", None)
    if fit:
        origin = min(times)
        out["inflection_date"] = (origin + _days(float(fit.inflection_day))).isoformat()  # type: ignore[union-attr]
    out["weekly_growth_rate"] = _f(growth_core.weekly_growth_rate(t, y))
    out["metric"] = metric
    return out


def _days(d: float) -> Any:
    from datetime import timedelta

    return timedelta(days=d)


def plant_growth(s: Session, plant: Plant, metric: str, start: datetime | None, end: datetime | None) -> dict[str, Any]:
    q = select(LeafObservation).where(LeafObservation.plant_id == plant.id, LeafObservation.leaf_id.is_not(None))
    if start:
        q = q.where(LeafObservation.captured_at >= start)
    if end:
        q = q.where(LeafObservation.captured_at <= end)
    by_leaf: dict[str, list[LeafObservation]] = {}
    for o in s.scalars(q.order_by(LeafObservation.captured_at)):
        by_leaf.setdefault(o.leaf_id or "", []).append(o)
    leaves = {lf.id: lf for lf in s.scalars(select(Leaf).where(Leaf.plant_id == plant.id))}
    alerts_by_leaf: dict[str, list[dict[str, Any]]] = {}
    for a in s.scalars(select(Alert).where(Alert.plant_id == plant.id, Alert.leaf_id.is_not(None))):
        alerts_by_leaf.setdefault(a.leaf_id or "", []).append(
            {"id": a.id, "kind": a.kind, "status": a.status, "scan_id": a.scan_id, "created_at": a.created_at.isoformat()}
        )
    out_leaves = []
    for leaf_id, obs in sorted(by_leaf.items(), key=lambda kv: leaves[kv[0]].number if kv[0] in leaves else 0):
        lf = leaves.get(leaf_id)
        out_leaves.append({
            "leaf_id": leaf_id, "number": lf.number if lf else None, "name": f"L{lf.number}" if lf else None,
            "status": lf.status if lf else "unknown", "observations": [obs_dict(o) for o in obs],
            "model": cached_leaf_model(lf, obs, metric), "alerts": alerts_by_leaf.get(leaf_id, []),
        })
    hq = select(PlantObservation).where(PlantObservation.plant_id == plant.id)
    if start:
        hq = hq.where(PlantObservation.captured_at >= start)
    if end:
        hq = hq.where(PlantObservation.captured_at <= end)
    heights = [{"scan_id": h.scan_id, "captured_at": h.captured_at.isoformat(), "height_mm": h.height_mm,
                "leaf_count": h.leaf_count} for h in s.scalars(hq.order_by(PlantObservation.captured_at))]
    hv = [(h["captured_at"], h["height_mm"]) for h in heights if h["height_mm"] is not None]
    rate = math.nan
    if len(hv) >= 2:
        t = growth_core.days_since([datetime.fromisoformat(c) for c, _ in hv])
        rate = growth_core.weekly_growth_rate(t, [v for _, v in hv])
    return {"plant_id": plant.id, "plant_code": plant.code, "metric": metric, "leaves": out_leaves,
            "height": heights, "height_weekly_growth_rate_mm": _f(rate)}


def growth_csv(report: dict[str, Any]) -> str:
    import pandas as pd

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
    """Service vs caliper, like the paper's Table 3: each manual value is compared with the leaf's
    observation nearest in time (within 3 days)."""
    q = select(ManualMeasurement, Leaf).join(Leaf, Leaf.id == ManualMeasurement.leaf_id).where(
        ManualMeasurement.farm_id == farm_id)
    if plant_id:
        q = q.where(Leaf.plant_id == plant_id)
    pairs: dict[str, list[tuple[float, float]]] = {"length_mm": [], "width_mm": []}
    for mm, leaf in s.execute(q).all():
        obs = list(s.scalars(select(LeafObservation).where(LeafObservation.leaf_id == leaf.id)))
        if not obs:
            continue
        near = min(obs, key=lambda o: abs((o.captured_at - mm.measured_at).total_seconds()))
        if abs((near.captured_at - mm.measured_at).total_seconds()) > 3 * 86400:
            continue
        for m in pairs:
            manual, auto = getattr(mm, m), getattr(near, m)
            if manual is not None and auto is not None:
                pairs[m].append((float(auto), float(manual)))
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
