"""Read models: growth curves per leaf and plant, the accuracy report against caliper measurements."""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from datetime import datetime, timedelta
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


# Columns of an observation in the growth report (a Core select: rows, not ORM entities, which cost a lot
# per row). The labels are the LeafObservation attribute names, so a row reads like an observation.
_OBS = LeafObservation.__table__.c
OBS_COLUMNS = (_OBS.id, _OBS.scan_id, _OBS.captured_at, _OBS.length_mm, _OBS.width_mm, _OBS.surface_length_mm,
               _OBS.area_mm2, _OBS.projected_area_mm2, _OBS.length_sigma_mm, _OBS.width_sigma_mm,
               _OBS.centroid_mm, _OBS.flags, _OBS.match_confidence, _OBS.method, _OBS.pipeline_version,
               _OBS.leaf_id)  # fmt: skip


def obs_dict(o: Any) -> dict[str, Any]:
    """One observation (a LeafObservation, or a row of ``OBS_COLUMNS``) as the API shows it."""
    return {
        "observation_id": o.id, "scan_id": o.scan_id, "captured_at": o.captured_at.isoformat(),
        "length_mm": o.length_mm, "width_mm": o.width_mm, "surface_length_mm": o.surface_length_mm,
        "area_mm2": o.area_mm2, "projected_area_mm2": o.projected_area_mm2,
        "length_sigma_mm": o.length_sigma_mm, "width_sigma_mm": o.width_sigma_mm,
        "centroid_mm": o.centroid_mm, "flags": o.flags or [], "match_confidence": o.match_confidence,
        "method": o.method, "pipeline_version": o.pipeline_version,
    }


def _model_key(good: Sequence[Any], metric: str) -> str:
    h = hashlib.sha1(metric.encode())
    h.update("".join(f"{o.id}:{getattr(o, metric)!r}:{o.captured_at.isoformat()};" for o in good).encode())
    return h.hexdigest()


def _good(obs: Sequence[Any], metric: str) -> list[Any]:
    return [o for o in obs if getattr(o, metric) is not None and not (o.flags and not UNRELIABLE.isdisjoint(o.flags))]


def cached_leaf_model(leaf: Leaf | None, obs: Sequence[Any], metric: str) -> dict[str, Any]:
    """The leaf's growth model for ``metric``, fitted once per set of observations and kept on the leaf
    row (a logistic fit costs milliseconds; the growth endpoint reads many leaves)."""
    if leaf is None:
        return leaf_model(obs, metric)
    key = _model_key(_good(obs, metric), metric)
    hit = _cache_hit(leaf.models, metric, key)
    if hit is not None:
        return hit
    model = leaf_model(obs, metric)
    _store(leaf, metric, key, model)
    return model


def _cache_hit(models: dict[str, Any] | None, metric: str, key: str) -> dict[str, Any] | None:
    hit = (models or {}).get(metric)
    if isinstance(hit, dict) and hit.get("key") == key:
        return dict(sorted(hit["model"].items()))  # JSONB reorders keys: keep the bytes (and ETag) stable
    return None


def _store(leaf: Leaf, metric: str, key: str, model: dict[str, Any]) -> None:
    cache = dict(leaf.models or {})
    cache[metric] = {"key": key, "model": model}
    leaf.models = cache  # written with the request's (or the pipeline's) commit


def _fit_input(good: Sequence[Any], metric: str) -> tuple[list[datetime], np.ndarray, np.ndarray, np.ndarray | None]:
    times = [o.captured_at for o in good]
    t = growth_core.days_since(times)
    y = np.array([float(getattr(o, metric)) for o in good])
    sig_col = SIGMA.get(metric)
    sigma = np.array([float(getattr(o, sig_col) or np.nan) for o in good]) if sig_col else None
    return times, t, y, sigma


def _model_out(fit: Any, times: list[datetime], t: np.ndarray, y: np.ndarray, metric: str) -> dict[str, Any]:
    out = fit.to_dict()
    out.pop("cov", None)
    if fit:
        out["inflection_date"] = (min(times) + timedelta(days=float(fit.inflection_day))).isoformat()
    out["weekly_growth_rate"] = _f(growth_core.weekly_growth_rate(t, y))
    out["metric"] = metric
    return dict(sorted(out.items()))


def leaf_model(obs: Sequence[Any], metric: str) -> dict[str, Any]:
    return leaf_models([obs], metric)[0]


def leaf_models(series: Sequence[Sequence[Any]], metric: str) -> list[dict[str, Any]]:
    """The growth model of each leaf's observations (LeafObservations or ``OBS_COLUMNS`` rows), all
    fitted in one batch (``growth.fit_logistic_many``)."""
    out: list[dict[str, Any] | None] = [None] * len(series)
    inputs = []
    for i, obs in enumerate(series):
        good = _good(obs, metric)
        if not good:
            out[i] = {"model": "logistic", "ok": False, "reason": "no_valid_observations"}  # sorted keys
        else:
            inputs.append((i, _fit_input(good, metric)))
    fits = growth_core.fit_logistic_many([(t, y, sigma) for _, (_, t, y, sigma) in inputs])
    for (i, (times, t, y, _)), fit in zip(inputs, fits, strict=True):
        out[i] = _model_out(fit, times, t, y, metric)
    return [o for o in out if o is not None]


def plant_growth(s: Session, plant: Plant, metric: str, start: datetime | None, end: datetime | None) -> dict[str, Any]:
    """The growth report of one plant: every leaf's observations, model (cached on the leaf row; the
    missing ones fitted in one batch and stored) and alerts, and the plant's heights. Reads rows, not
    ORM entities, in four queries."""
    obs_q = select(*OBS_COLUMNS).where(_OBS.plant_id == plant.id, _OBS.leaf_id.is_not(None))
    if start:
        obs_q = obs_q.where(_OBS.captured_at >= start)
    if end:
        obs_q = obs_q.where(_OBS.captured_at <= end)
    by_leaf: dict[str, list[Any]] = {}
    for o in s.execute(obs_q.order_by(_OBS.captured_at)):
        by_leaf.setdefault(o.leaf_id or "", []).append(o)
    lc = Leaf.__table__.c
    leaves = {r.id: r for r in s.execute(select(lc.id, lc.number, lc.status, lc.models).where(lc.plant_id == plant.id))}
    ac = Alert.__table__.c
    alerts_by_leaf: dict[str, list[dict[str, Any]]] = {}
    for a in s.execute(select(ac.id, ac.kind, ac.status, ac.scan_id, ac.created_at, ac.leaf_id)
                       .where(ac.plant_id == plant.id, ac.leaf_id.is_not(None))):  # fmt: skip
        alerts_by_leaf.setdefault(a.leaf_id or "", []).append(
            {"id": a.id, "kind": a.kind, "status": a.status, "scan_id": a.scan_id, "created_at": a.created_at.isoformat()}
        )
    ordered = sorted(by_leaf.items(), key=lambda kv: leaves[kv[0]].number if kv[0] in leaves else 0)
    models: dict[str, dict[str, Any]] = {}
    misses: list[tuple[str, str, list[Any]]] = []  # (leaf id, cache key, observations)
    for leaf_id, obs in ordered:
        lf = leaves.get(leaf_id)
        if lf is None:
            misses.append((leaf_id, "", obs))
            continue
        key = _model_key(_good(obs, metric), metric)
        hit = _cache_hit(lf.models, metric, key)
        if hit is None:
            misses.append((leaf_id, key, obs))
        else:
            models[leaf_id] = hit
    if misses:
        fitted = leaf_models([obs for _, _, obs in misses], metric)
        rows = {lf.id: lf for lf in s.scalars(select(Leaf).where(Leaf.id.in_([m[0] for m in misses if m[1]])))}
        for (leaf_id, key, _), model in zip(misses, fitted, strict=True):
            models[leaf_id] = model
            if leaf_id in rows:
                _store(rows[leaf_id], metric, key, model)
    out_leaves = []
    for leaf_id, obs in ordered:
        lf = leaves.get(leaf_id)
        out_leaves.append({
            "leaf_id": leaf_id, "number": lf.number if lf else None, "name": f"L{lf.number}" if lf else None,
            "status": lf.status if lf else "unknown", "observations": [obs_dict(o) for o in obs],
            "model": models[leaf_id], "alerts": alerts_by_leaf.get(leaf_id, []),
        })  # fmt: skip
    pc = PlantObservation.__table__.c
    hq = select(pc.scan_id, pc.captured_at, pc.height_mm, pc.leaf_count).where(pc.plant_id == plant.id)
    if start:
        hq = hq.where(pc.captured_at >= start)
    if end:
        hq = hq.where(pc.captured_at <= end)
    heights, h_times, h_values = [], [], []
    for h in s.execute(hq.order_by(pc.captured_at)):
        heights.append({"scan_id": h.scan_id, "captured_at": h.captured_at.isoformat(), "height_mm": h.height_mm,
                        "leaf_count": h.leaf_count})  # fmt: skip
        if h.height_mm is not None:
            h_times.append(h.captured_at)
            h_values.append(h.height_mm)
    rate = math.nan
    if len(h_values) >= 2:
        rate = growth_core.weekly_growth_rate(growth_core.days_since(h_times), h_values)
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
