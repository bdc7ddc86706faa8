"""Leaves, growth curves, tracker corrections, caliper measurements and the accuracy report."""

from __future__ import annotations

import hashlib
import json
from datetime import datetime
from typing import Any, Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from service.api.deps import Admin, Reader
from service.api.errors import ApiError, not_found
from service.api.routers.plants import get_plant
from service.api.schemas import (
    AccuracyReport,
    GrowthReport,
    LeafDetail,
    LeafList,
    LeafSummary,
    ManualCreated,
    ManualIn,
    MergeIn,
    Metric,
    RelinkedObservation,
    RelinkIn,
    SplitIn,
    SplitOut,
)
from service.core.growth import as_utc
from service.db.base import utcnow
from service.db.models import Leaf
from service.db.repositories import leaves as leaves_repo
from service.db.repositories import observations as observations_repo
from service.usecases import leaves, reports
from service.usecases.leaves import CorrectionRefused

router = APIRouter(tags=["growth"])
_NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"description": "not found"}}
_CONFLICT: dict[int | str, dict[str, Any]] = {**_NOT_FOUND, 409: {"description": "conflict"}}


def get_leaf(p: Reader, leaf_id: str) -> Leaf:
    leaf = leaves_repo.get(p.session, p.farm.id, leaf_id)
    if leaf is None:
        raise not_found("leaf")
    return leaf


def _refused(exc: CorrectionRefused) -> ApiError:
    return ApiError(409, str(exc), field=exc.field)


@router.get("/plants/{plant_id}/leaves", response_model=LeafList, responses=_NOT_FOUND)
def plant_leaves(plant_id: str, p: Reader, include_merged: bool = False) -> dict[str, Any]:
    """The plant's leaf tracks with their latest size."""
    plant = get_plant(p, plant_id)
    return {"items": leaves.plant_leaves(p.session, plant.id, include_merged=include_merged)}


@router.get("/leaves/{leaf_id}", response_model=LeafDetail, response_model_exclude_unset=True, responses=_NOT_FOUND)
def show_leaf(leaf_id: str, p: Reader) -> dict[str, Any]:
    """One leaf track with all its observations and its growth model."""
    return leaves.detail(p.session, get_leaf(p, leaf_id))


@router.get("/plants/{plant_id}/growth", response_model=GrowthReport,
            responses={**_NOT_FOUND, 200: {"content": {"text/csv": {}}},
                       304: {"description": "not modified (If-None-Match)"}})  # fmt: skip
def plant_growth(
    request: Request, plant_id: str, p: Reader, metric: Metric = "length_mm",
    from_: datetime | None = Query(None, alias="from"), to: datetime | None = None,
    format: Literal["json", "csv"] = "json",
) -> Response:
    """Growth curves: every leaf's observations and logistic model, and the plant's height.

    The body is serialised here (plain dicts, one ``json.dumps``), not validated and re-encoded by the
    framework; it carries an ``ETag`` (hash of the body) and a conditional GET with a matching
    ``If-None-Match`` answers 304 without a body."""
    plant = get_plant(p, plant_id)
    report = reports.plant_growth(p.session, plant, metric, _utc(from_), _utc(to))
    if format == "csv":
        body = reports.growth_csv(report).encode()
        media = "text/csv"
        headers = {"Content-Disposition": f'attachment; filename="{plant.code}-growth.csv"'}
    else:
        body = json.dumps(report, ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode()
        media, headers = "application/json", {}
    etag = '"' + hashlib.sha1(body).hexdigest() + '"'
    headers |= {"ETag": etag, "Cache-Control": "private, no-cache"}
    tags = _etags(request.headers.get("if-none-match"))
    if etag in tags or "*" in tags:
        return Response(status_code=304, headers=headers)
    return Response(body, media_type=media, headers=headers)


def _etags(header: str | None) -> set[str]:
    """The entity tags of an If-None-Match header (weak ones compare equal to strong ones; ``*`` too)."""
    if not header:
        return set()
    return {t.strip().removeprefix("W/") for t in header.split(",")}


def _utc(dt: datetime | None) -> datetime | None:
    return None if dt is None else as_utc(dt)


# --- corrections -------------------------------------------------------------------------------------


@router.post("/leaves/{leaf_id}/merge", response_model=LeafSummary, responses=_CONFLICT)
def merge_leaf(leaf_id: str, body: MergeIn, p: Admin) -> dict[str, Any]:
    """The tracker split one leaf into two: move this leaf's observations into ``into``."""
    src, dst = get_leaf(p, leaf_id), get_leaf(p, body.into)
    try:
        return leaves.merge(p.session, p.farm, src, dst)
    except CorrectionRefused as exc:
        raise _refused(exc) from exc


@router.post("/leaves/{leaf_id}/split", response_model=SplitOut, responses=_CONFLICT)
def split_leaf(leaf_id: str, body: SplitIn, p: Admin) -> dict[str, Any]:
    """The tracker joined two leaves: observations from ``from_captured_at`` on become a new leaf."""
    leaf = get_leaf(p, leaf_id)
    try:
        return leaves.split(p.session, p.farm, leaf, as_utc(body.from_captured_at))
    except CorrectionRefused as exc:
        raise _refused(exc) from exc


@router.post("/observations/{observation_id}/relink", response_model=RelinkedObservation, responses=_CONFLICT)
def relink_observation(observation_id: str, body: RelinkIn, p: Admin) -> dict[str, Any]:
    """Assign one observation to another leaf (or a new one)."""
    o = observations_repo.get(p.session, p.farm.id, observation_id)
    if o is None:
        raise not_found("observation")
    target = None if body.leaf_id is None else get_leaf(p, body.leaf_id)
    try:
        return leaves.relink(p.session, p.farm, o, target)
    except CorrectionRefused as exc:
        raise _refused(exc) from exc


# --- caliper measurements and accuracy --------------------------------------------------------------


@router.post("/leaves/{leaf_id}/manual", status_code=201, response_model=ManualCreated, responses=_NOT_FOUND)
def add_manual(leaf_id: str, body: ManualIn, p: Admin) -> dict[str, Any]:
    """Record a caliper measurement of a leaf (for the accuracy report)."""
    leaf = get_leaf(p, leaf_id)
    if body.length_mm is None and body.width_mm is None:
        raise ApiError(422, "length_mm or width_mm: give at least one")
    return leaves.add_manual(p.session, p.farm, leaf, measured_at=_utc(body.measured_at) or utcnow(),
                             length_mm=body.length_mm, width_mm=body.width_mm, note=body.note)  # fmt: skip


@router.get("/plants/{plant_id}/accuracy", response_model=AccuracyReport, responses=_NOT_FOUND)
def plant_accuracy(plant_id: str, p: Reader) -> dict[str, Any]:
    """Error %, RMSE and R² of the service against caliper measurements (the paper's Table 3)."""
    plant = get_plant(p, plant_id)
    return reports.accuracy(p.session, p.farm.id, plant.id)


@router.get("/accuracy", response_model=AccuracyReport)
def farm_accuracy(p: Reader) -> dict[str, Any]:
    """The accuracy report over the whole farm."""
    return reports.accuracy(p.session, p.farm.id)
