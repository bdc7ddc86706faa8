"""Read models: growth curves per leaf and plant, the accuracy report against caliper measurements."""

from __future__ import annotations

import functools
import hashlib
import json
import math
from collections.abc import Callable, Sequence
from datetime import datetime, timedelta
from typing import Any

import numpy as np
from sqlalchemy import Select, Text, bindparam, cast, select
from sqlalchemy.orm import Session

from service.core import growth as growth_core
from service.core import metrics
from service.core.types import UNTRUSTED_SIZE_FLAGS
from service.core.types import finite_or_none as _f
from service.db.models import Alert, Leaf, LeafObservation, ManualMeasurement, Plant, PlantObservation

METRICS = ("length_mm", "width_mm", "area_mm2", "surface_length_mm")
SIGMA = {"length_mm": "length_sigma_mm", "width_mm": "width_sigma_mm", "surface_length_mm": "length_sigma_mm"}


def obs_dict(o: LeafObservation) -> dict[str, Any]:
    """One observation as the API shows it."""
    return {
        "observation_id": o.id, "scan_id": o.scan_id, "captured_at": o.captured_at.isoformat(),
        "length_mm": o.length_mm, "width_mm": o.width_mm, "surface_length_mm": o.surface_length_mm,
        "area_mm2": o.area_mm2, "projected_area_mm2": o.projected_area_mm2,
        "length_sigma_mm": o.length_sigma_mm, "width_sigma_mm": o.width_sigma_mm,
        "centroid_mm": o.centroid_mm, "flags": o.flags or [], "match_confidence": o.match_confidence,
        "method": o.method, "pipeline_version": o.pipeline_version,
    }


# The growth report reads rows, not ORM entities (which cost a lot per row), and the JSON columns as text
# (parsed here: ``[]`` for the usual empty flags costs nothing). Same order as obs_dict's keys.
_OBS = LeafObservation.__table__.c
_OBS_COLUMNS = (_OBS.id, _OBS.scan_id, _OBS.captured_at, _OBS.length_mm, _OBS.width_mm, _OBS.surface_length_mm,
                _OBS.area_mm2, _OBS.projected_area_mm2, _OBS.length_sigma_mm, _OBS.width_sigma_mm,
                cast(_OBS.centroid_mm, Text), cast(_OBS.flags, Text), _OBS.match_confidence, _OBS.method,
                _OBS.pipeline_version, _OBS.leaf_id)  # fmt: skip


# the C scanner behind json.loads, without its Python wrapper (not in the typeshed stubs)
_scan_json: Callable[[str, int], tuple[Any, int]] = json.JSONDecoder().scan_once  # type: ignore[attr-defined]


def _json_list(text: str | None) -> Any:
    """A JSON column read as text (from the database's own JSON text: no leading whitespace)."""
    if text is None:
        return None
    return [] if text == "[]" else _scan_json(text, 0)[0]


def _model_key(good: Sequence[dict[str, Any]], metric: str) -> str:
    """Hash of the observations a model is fitted to (ids, values, times) for the cache on the leaf row."""
    h = hashlib.sha1(metric.encode())
    h.update("".join(f"{o['observation_id']}:{o[metric]!r}:{o['captured_at']};" for o in good).encode())
    return h.hexdigest()


def _good(obs: Sequence[dict[str, Any]], metric: str) -> list[dict[str, Any]]:
    """The observations (obs_dict form) a model is fitted to: a value and no unreliable flag."""
    return [o for o in obs if o[metric] is not None and not (o["flags"] and not UNTRUSTED_SIZE_FLAGS.isdisjoint(o["flags"]))]


def cached_leaf_model(leaf: Leaf | None, obs: Sequence[LeafObservation], metric: str) -> dict[str, Any]:
    """The leaf's growth model for ``metric``, fitted once per set of observations and kept on the leaf
    row (a logistic fit costs milliseconds; the growth endpoint reads many leaves)."""
    series = [obs_dict(o) for o in obs]
    if leaf is None:
        return _leaf_models([series], metric)[0]
    key = _model_key(_good(series, metric), metric)
    hit = _cache_hit(leaf.models, metric, key)
    if hit is not None:
        return hit
    model = _leaf_models([series], metric)[0]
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


def leaf_model(obs: Sequence[LeafObservation], metric: str) -> dict[str, Any]:
    """The growth model of one leaf's observations (fitted now, not cached)."""
    return _leaf_models([[obs_dict(o) for o in obs]], metric)[0]


def leaf_models(series: Sequence[Sequence[LeafObservation]], metric: str) -> list[dict[str, Any]]:
    """The growth models of several leaves' observations, fitted now in one batch (not cached)."""
    return _leaf_models([[obs_dict(o) for o in obs] for obs in series], metric)


def _leaf_models(series: Sequence[Sequence[dict[str, Any]]], metric: str) -> list[dict[str, Any]]:
    """The growth model of each leaf's observations (obs_dict form), fitted in one batch
    (``growth.fit_logistic_many``). Keys in sorted order (as read back from the cache)."""
    out: list[dict[str, Any]] = []
    todo = []
    for obs in series:
        good = _good(obs, metric)
        if not good:
            out.append({"model": "logistic", "ok": False, "reason": "no_valid_observations"})  # sorted keys
            continue
        times = [datetime.fromisoformat(o["captured_at"]) for o in good]
        sig_col = SIGMA.get(metric)
        y = np.array([float(o[metric]) for o in good])
        sigma = np.array([float(o[sig_col] or np.nan) for o in good]) if sig_col else None
        todo.append((len(out), times, growth_core.days_since(times), y, sigma))
        out.append({})
    fits = growth_core.fit_logistic_many([(t, y, sigma) for _, _, t, y, sigma in todo])
    for (i, times, t, y, _), fit in zip(todo, fits, strict=True):
        m = fit.to_dict()
        m.pop("cov", None)
        if isinstance(fit, growth_core.LogisticModel):
            m["inflection_date"] = (min(times) + timedelta(days=float(fit.inflection_day))).isoformat()
        m["weekly_growth_rate"] = _f(growth_core.weekly_growth_rate(t, y))
        m["metric"] = metric
        out[i] = dict(sorted(m.items()))
    return out


@functools.cache
def _statements(windowed_start: bool, windowed_end: bool) -> tuple[Select[Any], Select[Any], Select[Any]]:
    """The growth report's three queries, built once (binds: plant_id, start, end): observations; leaves
    with their leaf alerts (left join: one row per alert, or one with no alert); heights."""
    pc, lc, ac = PlantObservation.__table__.c, Leaf.__table__.c, Alert.__table__.c
    obs = select(*_OBS_COLUMNS).where(_OBS.plant_id == bindparam("plant_id"), _OBS.leaf_id.is_not(None))
    heights = select(pc.scan_id, pc.captured_at, pc.height_mm, pc.leaf_count).where(pc.plant_id == bindparam("plant_id"))
    if windowed_start:
        obs, heights = obs.where(_OBS.captured_at >= bindparam("start")), heights.where(pc.captured_at >= bindparam("start"))
    if windowed_end:
        obs, heights = obs.where(_OBS.captured_at <= bindparam("end")), heights.where(pc.captured_at <= bindparam("end"))
    leaves = (
        select(lc.id, lc.number, lc.status, cast(lc.models, Text), ac.id, ac.kind, ac.status, ac.scan_id, ac.created_at)
        .select_from(Leaf.__table__.outerjoin(Alert.__table__, (ac.leaf_id == lc.id) & (ac.plant_id == lc.plant_id)))
        .where(lc.plant_id == bindparam("plant_id"))
        .order_by(lc.number, ac.created_at, ac.id)
    )  # fmt: skip
    return obs.order_by(_OBS.captured_at), leaves, heights.order_by(pc.captured_at)


def plant_growth(s: Session, plant: Plant, metric: str, start: datetime | None, end: datetime | None) -> dict[str, Any]:
    """The growth report of one plant: every leaf's observations, model (cached on the leaf row; the
    missing ones fitted in one batch and stored) and alerts, and the plant's heights. Three queries of
    plain rows."""
    obs_q, leaves_q, heights_q = _statements(start is not None, end is not None)
    params: dict[str, Any] = {"plant_id": plant.id, "start": start, "end": end}
    by_leaf: dict[str, list[dict[str, Any]]] = {}
    for oid, scan, at, L, W, SL, A, PA, Ls, Ws, cen, flags, mc, meth, pv, leaf in s.execute(obs_q, params).all():
        by_leaf.setdefault(leaf or "", []).append({
            "observation_id": oid, "scan_id": scan, "captured_at": at.isoformat(), "length_mm": L, "width_mm": W,
            "surface_length_mm": SL, "area_mm2": A, "projected_area_mm2": PA, "length_sigma_mm": Ls,
            "width_sigma_mm": Ws, "centroid_mm": _json_list(cen), "flags": _json_list(flags) or [],
            "match_confidence": mc, "method": meth, "pipeline_version": pv})  # fmt: skip
    leaves: dict[str, tuple[int, str, Any]] = {}  # id -> (number, status, models)
    alerts_by_leaf: dict[str, list[dict[str, Any]]] = {}
    for lid, number, lstatus, lmodels, aid, kind, astatus, scan, created in s.execute(leaves_q, params).all():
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
        key = _model_key(_good(obs, metric), metric) if lf is not None else ""
        hit = _cache_hit(lf[2], metric, key) if lf is not None else None
        if hit is None:
            misses.append((leaf_id, key, obs))
        else:
            models[leaf_id] = hit
    if misses:
        fitted = _leaf_models([obs for _, _, obs in misses], metric)
        # a date window's fit is not the leaf's model: cache only fits over all of a leaf's observations
        windowed = start is not None or end is not None
        keep = [] if windowed else [m[0] for m in misses if m[1]]
        rows = {lf.id: lf for lf in s.scalars(select(Leaf).where(Leaf.id.in_(keep)))} if keep else {}
        for (leaf_id, key, _), model in zip(misses, fitted, strict=True):
            models[leaf_id] = model
            if leaf_id in rows:
                _store(rows[leaf_id], metric, key, model)
    out_leaves = []
    for leaf_id, obs in ordered:
        lf = leaves.get(leaf_id)
        out_leaves.append({
            "leaf_id": leaf_id, "number": lf[0] if lf else None, "name": f"L{lf[0]}" if lf else None,
            "status": lf[1] if lf else "unknown", "observations": obs,
            "model": models[leaf_id], "alerts": alerts_by_leaf.get(leaf_id, []),
        })  # fmt: skip
    heights, h_times, h_values = [], [], []
    for scan, at, height, count in s.execute(heights_q, params).all():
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
