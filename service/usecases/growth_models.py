"""Leaf growth models: fitted in batches and cached on the leaf row, for the write path and the reports.

The pipeline fits the length model of each leaf a scan touched (so reading growth curves never waits for
curve fitting); the growth report and the leaf page fit the other metrics on first read and cache them.
A cached model is keyed by a hash of the observations it was fitted to, so it is refitted whenever they
change (a reprocess, a tracker correction).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from datetime import datetime, timedelta
from typing import Any

import numpy as np

from service.core import growth as growth_core
from service.core.types import UNTRUSTED_SIZE_FLAGS
from service.core.types import finite_or_none as _f
from service.db.models import Leaf, LeafObservation

METRICS = ("length_mm", "width_mm", "area_mm2", "surface_length_mm")
SIGMA = {"length_mm": "length_sigma_mm", "width_mm": "width_sigma_mm", "surface_length_mm": "length_sigma_mm"}


def obs_dict(o: LeafObservation) -> dict[str, Any]:
    """One observation as the API shows it (:class:`service.api.schemas.LeafObservationOut`)."""
    return {
        "observation_id": o.id, "scan_id": o.scan_id, "captured_at": o.captured_at.isoformat(),
        "length_mm": o.length_mm, "width_mm": o.width_mm, "surface_length_mm": o.surface_length_mm,
        "area_mm2": o.area_mm2, "projected_area_mm2": o.projected_area_mm2,
        "length_sigma_mm": o.length_sigma_mm, "width_sigma_mm": o.width_sigma_mm,
        "centroid_mm": o.centroid_mm, "flags": o.flags or [], "match_confidence": o.match_confidence,
        "method": o.method, "pipeline_version": o.pipeline_version,
    }


def model_key(good: Sequence[dict[str, Any]], metric: str) -> str:
    """Hash of the observations a model is fitted to (ids, values, times) for the cache on the leaf row."""
    h = hashlib.sha1(metric.encode())
    h.update("".join(f"{o['observation_id']}:{o[metric]!r}:{o['captured_at']};" for o in good).encode())
    return h.hexdigest()


def fit_inputs(obs: Sequence[dict[str, Any]], metric: str) -> list[dict[str, Any]]:
    """The observations (obs_dict form) a model is fitted to: a value and no unreliable flag."""
    return [o for o in obs if o[metric] is not None and not (o["flags"] and not UNTRUSTED_SIZE_FLAGS.isdisjoint(o["flags"]))]


def cache_hit(models: dict[str, Any] | None, metric: str, key: str) -> dict[str, Any] | None:
    """The cached model of ``metric`` when it was fitted to the observations hashed as ``key``."""
    hit = (models or {}).get(metric)
    if isinstance(hit, dict) and hit.get("key") == key:
        return dict(sorted(hit["model"].items()))  # JSONB reorders keys: keep the bytes (and ETag) stable
    return None


def store(leaf: Leaf, metric: str, key: str, model: dict[str, Any]) -> None:
    """Cache ``model`` on the leaf row (written with the request's, or the pipeline's, commit)."""
    cache = dict(leaf.models or {})
    cache[metric] = {"key": key, "model": model}
    leaf.models = cache


def cached_leaf_model(leaf: Leaf | None, obs: Sequence[LeafObservation], metric: str) -> dict[str, Any]:
    """The leaf's growth model for ``metric``, fitted once per set of observations and kept on the leaf
    row (a logistic fit costs milliseconds; the growth endpoint reads many leaves)."""
    series = [obs_dict(o) for o in obs]
    if leaf is None:
        return fit_models([series], metric)[0]
    key = model_key(fit_inputs(series, metric), metric)
    hit = cache_hit(leaf.models, metric, key)
    if hit is not None:
        return hit
    model = fit_models([series], metric)[0]
    store(leaf, metric, key, model)
    return model


def leaf_model(obs: Sequence[LeafObservation], metric: str) -> dict[str, Any]:
    """The growth model of one leaf's observations (fitted now, not cached)."""
    return fit_models([[obs_dict(o) for o in obs]], metric)[0]


def leaf_models(series: Sequence[Sequence[LeafObservation]], metric: str) -> list[dict[str, Any]]:
    """The growth models of several leaves' observations, fitted now in one batch (not cached)."""
    return fit_models([[obs_dict(o) for o in obs] for obs in series], metric)


def fit_models(series: Sequence[Sequence[dict[str, Any]]], metric: str) -> list[dict[str, Any]]:
    """The growth model of each leaf's observations (obs_dict form), fitted in one batch
    (``growth.fit_logistic_many``). Keys in sorted order (as read back from the cache)."""
    out: list[dict[str, Any]] = []
    todo = []
    for obs in series:
        good = fit_inputs(obs, metric)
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
