"""Leaves, growth curves, tracker corrections, caliper measurements and the accuracy report."""

from __future__ import annotations

import hashlib
import json
from datetime import datetime
from typing import Any, Literal, cast

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import func, select

from service.api.deps import Admin, Reader
from service.api.errors import ApiError, not_found
from service.api.routers.plants import get_plant
from service.core.growth import as_utc
from service.db.base import utcnow
from service.db.models import Leaf, LeafObservation, ManualMeasurement, Plant
from service.usecases import reports

router = APIRouter(tags=["growth"])
Metric = Literal["length_mm", "width_mm", "area_mm2", "surface_length_mm"]


def get_leaf(p: Reader, leaf_id: str) -> Leaf:
    leaf = p.session.get(Leaf, leaf_id)
    if leaf is None or leaf.farm_id != p.farm.id:
        raise not_found("leaf")
    return leaf


def _leaf_summary(p: Reader, leaf: Leaf) -> dict[str, Any]:
    last = p.session.scalar(select(LeafObservation).where(LeafObservation.leaf_id == leaf.id)
                            .order_by(LeafObservation.captured_at.desc()).limit(1))
    n = p.session.scalar(select(func.count()).select_from(LeafObservation).where(LeafObservation.leaf_id == leaf.id))
    return {"leaf_id": leaf.id, "plant_id": leaf.plant_id, "number": leaf.number, "name": f"L{leaf.number}",
            "status": leaf.status, "merged_into_id": leaf.merged_into_id,
            "first_seen_at": leaf.first_seen_at.isoformat() if leaf.first_seen_at else None,
            "last_seen_at": leaf.last_seen_at.isoformat() if leaf.last_seen_at else None,
            "observation_count": n or 0, "latest": reports.obs_dict(last) if last else None}


@router.get("/plants/{plant_id}/leaves", responses={404: {"description": "not found"}})
def plant_leaves(plant_id: str, p: Reader, include_merged: bool = False) -> dict[str, Any]:
    """The plant's leaf tracks with their latest size."""
    plant = get_plant(p, plant_id)
    q = select(Leaf).where(Leaf.plant_id == plant.id).order_by(Leaf.number)
    if not include_merged:
        q = q.where(Leaf.status != "merged")
    return {"items": [_leaf_summary(p, lf) for lf in p.session.scalars(q)]}


@router.get("/leaves/{leaf_id}", responses={404: {"description": "not found"}})
def show_leaf(leaf_id: str, p: Reader) -> dict[str, Any]:
    """One leaf track with all its observations and its growth model."""
    leaf = get_leaf(p, leaf_id)
    obs = list(p.session.scalars(select(LeafObservation).where(LeafObservation.leaf_id == leaf.id)
                                 .order_by(LeafObservation.captured_at)))
    out = _leaf_summary(p, leaf)
    out["observations"] = [reports.obs_dict(o) for o in obs]
    out["model"] = reports.cached_leaf_model(leaf, obs, "length_mm")
    manual = p.session.scalars(select(ManualMeasurement).where(ManualMeasurement.leaf_id == leaf.id)
                               .order_by(ManualMeasurement.measured_at))
    out["manual"] = [{"id": m.id, "measured_at": m.measured_at.isoformat(), "length_mm": m.length_mm,
                      "width_mm": m.width_mm, "note": m.note} for m in manual]
    return out


@router.get("/plants/{plant_id}/growth", responses={404: {"description": "not found"},
                                                    200: {"content": {"text/csv": {}}},
                                                    304: {"description": "not modified (If-None-Match)"}})
def plant_growth(
    request: Request, plant_id: str, p: Reader, metric: Metric = "length_mm",
    from_: datetime | None = Query(None, alias="from"), to: datetime | None = None,
    format: Literal["json", "csv"] = "json",
) -> Any:
    """Growth curves: every leaf's observations and logistic model, and the plant's height.

    The body is serialised here (plain dicts, one ``json.dumps``), not validated and re-encoded by the
    framework; it carries an ``ETag`` (hash of the body) and a conditional GET with a matching
    ``If-None-Match`` answers 304 without a body."""
    plant = get_plant(p, plant_id)
    start = _utc(from_)
    end = _utc(to)
    report = reports.plant_growth(p.session, plant, metric, start, end)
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

class MergeIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    into: str = Field(description="the leaf that keeps the observations")


class SplitIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    from_captured_at: datetime = Field(description="observations captured at or after this go to a new leaf")


class RelinkIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    leaf_id: str | None = Field(None, description="target leaf; null starts a new leaf")


def _refresh_track(p: Admin, leaf: Leaf) -> None:
    """Rebuild a track's state from its observations after a correction, as the tracker would have left it
    (the rule in :mod:`service.core.tracking`): place and normal from the latest observation; size and
    axis from the latest one that was measured and has none of ``TRACKER_UNRELIABLE_FLAGS`` (cut off by
    the border, occluded, unmeasured)."""
    from service.core.tracking import TRACKER_UNRELIABLE_FLAGS

    obs = list(p.session.scalars(select(LeafObservation).where(LeafObservation.leaf_id == leaf.id)
                                 .order_by(LeafObservation.captured_at)))
    if not obs:
        leaf.first_seen_at = leaf.last_seen_at = None
        return
    last = obs[-1]
    leaf.first_seen_at, leaf.last_seen_at = obs[0].captured_at, last.captured_at
    leaf.centroid_mm = [c if c is not None else 0.0 for c in last.centroid_mm]
    leaf.normal = cast("list[float]", list(last.normal)) if last.normal else None
    reliable = [o for o in obs if o.length_mm is not None and not (set(o.flags or ()) & TRACKER_UNRELIABLE_FLAGS)]
    sized = reliable[-1] if reliable else last
    leaf.length_mm, leaf.width_mm = sized.length_mm, sized.width_mm
    with_axis = [o for o in reliable if o.axis and all(a is not None for a in o.axis)]
    leaf.axis = list(with_axis[-1].axis) if with_axis else None
    from service.core.alerts import AlertRules
    from service.core.tracking import TrackingParams
    from service.usecases.process_scan import latest_scan_index, plant_scan_index

    visit = AlertRules.from_dict(p.farm.alert_rules or {}).visit_minutes
    leaf.last_seen_scan_index = plant_scan_index(p.session, leaf.plant_id, last.captured_at, visit)
    newest = latest_scan_index(p.session, leaf.plant_id, visit)  # the plant's latest scan
    unseen = newest - leaf.last_seen_scan_index
    leaf.status = "active" if unseen < TrackingParams().inactive_after_scans else "inactive"


def _new_leaf(p: Admin, plant_id: str) -> Leaf:
    plant = p.session.execute(select(Plant).where(Plant.id == plant_id).with_for_update()).scalar_one()
    leaf = Leaf(farm_id=plant.farm_id, plant_id=plant.id, number=plant.next_leaf_number, status="active")
    plant.next_leaf_number += 1
    p.session.add(leaf)
    p.session.flush()
    return leaf


@router.post("/leaves/{leaf_id}/merge", responses={404: {"description": "not found"}, 409: {"description": "conflict"}})
def merge_leaf(leaf_id: str, body: MergeIn, p: Admin) -> dict[str, Any]:
    """The tracker split one leaf into two: move this leaf's observations into ``into``."""
    src, dst = get_leaf(p, leaf_id), get_leaf(p, body.into)
    if src.id == dst.id or src.plant_id != dst.plant_id:
        raise ApiError(409, "into: must be another leaf of the same plant", field="into")
    if "merged" in (src.status, dst.status):
        raise ApiError(409, "cannot merge a leaf that was already merged")
    src_scans = set(p.session.scalars(select(LeafObservation.scan_id).where(LeafObservation.leaf_id == src.id)))
    dst_scans = set(p.session.scalars(select(LeafObservation.scan_id).where(LeafObservation.leaf_id == dst.id)))
    if src_scans & dst_scans:
        raise ApiError(409, "both leaves were observed in the same scan: they are different leaves "
                            "(relink single observations instead)")
    for o in p.session.scalars(select(LeafObservation).where(LeafObservation.leaf_id == src.id)):
        o.leaf_id = dst.id
    src.status, src.merged_into_id = "merged", dst.id
    p.session.flush()
    _refresh_track(p, dst)
    _refresh_track(p, src)
    return _leaf_summary(p, dst)


@router.post("/leaves/{leaf_id}/split", responses={404: {"description": "not found"}, 409: {"description": "conflict"}})
def split_leaf(leaf_id: str, body: SplitIn, p: Admin) -> dict[str, Any]:
    """The tracker joined two leaves: observations from ``from_captured_at`` on become a new leaf."""
    leaf = get_leaf(p, leaf_id)
    cut = _utc(body.from_captured_at)
    moving = list(p.session.scalars(select(LeafObservation).where(LeafObservation.leaf_id == leaf.id,
                                                                  LeafObservation.captured_at >= cut)))
    staying = p.session.scalar(select(func.count()).select_from(LeafObservation).where(
        LeafObservation.leaf_id == leaf.id, LeafObservation.captured_at < cut))
    if not moving or not staying:
        raise ApiError(409, "from_captured_at: must leave observations on both sides", field="from_captured_at")
    new = _new_leaf(p, leaf.plant_id)
    for o in moving:
        o.leaf_id = new.id
    p.session.flush()
    _refresh_track(p, leaf)
    _refresh_track(p, new)
    return {"leaf": _leaf_summary(p, leaf), "new_leaf": _leaf_summary(p, new)}


@router.post("/observations/{observation_id}/relink",
             responses={404: {"description": "not found"}, 409: {"description": "conflict"}})
def relink_observation(observation_id: str, body: RelinkIn, p: Admin) -> dict[str, Any]:
    """Assign one observation to another leaf (or a new one)."""
    o = p.session.get(LeafObservation, observation_id)
    if o is None or o.farm_id != p.farm.id:
        raise not_found("observation")
    old = p.session.get(Leaf, o.leaf_id) if o.leaf_id else None
    if body.leaf_id is None:
        target = _new_leaf(p, o.plant_id)
    else:
        target = get_leaf(p, body.leaf_id)
        if target.plant_id != o.plant_id or target.status == "merged":
            raise ApiError(409, "leaf_id: must be an unmerged leaf of the same plant", field="leaf_id")
        clash = p.session.scalar(select(LeafObservation.id).where(LeafObservation.leaf_id == target.id,
                                                                  LeafObservation.scan_id == o.scan_id))
        if clash and clash != o.id:
            raise ApiError(409, "leaf_id: that leaf already has an observation in this scan", field="leaf_id")
    o.leaf_id = target.id
    if o.flags and "ambiguous" in o.flags:
        # the tracker was unsure of this link; a person has now said which leaf it is
        o.flags = [f for f in o.flags if f != "ambiguous"]
    p.session.flush()
    _refresh_track(p, target)
    if old is not None:
        _refresh_track(p, old)
    return reports.obs_dict(o) | {"leaf_id": target.id}


# --- caliper measurements and accuracy --------------------------------------------------------------

class ManualIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"anyOf": [
            {"required": ["length_mm"], "properties": {"length_mm": {"type": "number"}}},
            {"required": ["width_mm"], "properties": {"width_mm": {"type": "number"}}},
        ]},
    )
    measured_at: datetime | None = None
    length_mm: float | None = Field(None, gt=0, lt=5000)
    width_mm: float | None = Field(None, gt=0, lt=5000)
    note: str | None = Field(None, max_length=2000)


@router.post("/leaves/{leaf_id}/manual", status_code=201, responses={404: {"description": "not found"}})
def add_manual(leaf_id: str, body: ManualIn, p: Admin) -> dict[str, Any]:
    """Record a caliper measurement of a leaf (for the accuracy report)."""
    leaf = get_leaf(p, leaf_id)
    if body.length_mm is None and body.width_mm is None:
        raise ApiError(422, "length_mm or width_mm: give at least one")
    m = ManualMeasurement(farm_id=p.farm.id, leaf_id=leaf.id, measured_at=_utc(body.measured_at) or utcnow(),
                          length_mm=body.length_mm, width_mm=body.width_mm, note=body.note)
    p.session.add(m)
    p.session.flush()
    return {"id": m.id, "leaf_id": leaf.id, "measured_at": m.measured_at.isoformat(), "length_mm": m.length_mm,
            "width_mm": m.width_mm, "note": m.note}


@router.get("/plants/{plant_id}/accuracy", responses={404: {"description": "not found"}})
def plant_accuracy(plant_id: str, p: Reader) -> dict[str, Any]:
    """Error %, RMSE and R² of the service against caliper measurements (the paper's Table 3)."""
    plant = get_plant(p, plant_id)
    return reports.accuracy(p.session, p.farm.id, plant.id)


@router.get("/accuracy")
def farm_accuracy(p: Reader) -> dict[str, Any]:
    """The accuracy report over the whole farm."""
    return reports.accuracy(p.session, p.farm.id)
