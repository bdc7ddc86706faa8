"""The growth report's queries: plain rows, not ORM entities (which cost a lot per row), with the JSON
columns read as text (the report parses them: ``[]`` for the usual empty flags costs nothing)."""

from __future__ import annotations

import functools
from datetime import datetime
from typing import Any

from sqlalchemy import Select, Text, bindparam, cast, select
from sqlalchemy.orm import Session

from service.db.models import Alert, Leaf, LeafObservation, ManualMeasurement, PlantObservation

_OBS = LeafObservation.__table__.c
OBSERVATION_COLUMNS = (
    _OBS.id, _OBS.scan_id, _OBS.captured_at, _OBS.length_mm, _OBS.width_mm, _OBS.surface_length_mm,
    _OBS.area_mm2, _OBS.projected_area_mm2, _OBS.length_sigma_mm, _OBS.width_sigma_mm,
    cast(_OBS.centroid_mm, Text), cast(_OBS.flags, Text), _OBS.match_confidence, _OBS.method,
    _OBS.pipeline_version, _OBS.leaf_id,
)  # fmt: skip
"""The columns of an observation row: obs_dict's keys in its order, then the leaf id."""


@functools.cache
def _statements(windowed_start: bool, windowed_end: bool) -> tuple[Select[Any], Select[Any], Select[Any]]:
    """The three queries, built once (binds: plant_id, start, end): observations; leaves with their leaf
    alerts (left join: one row per alert, or one with no alert); heights."""
    pc, lc, ac = PlantObservation.__table__.c, Leaf.__table__.c, Alert.__table__.c
    obs = select(*OBSERVATION_COLUMNS).where(_OBS.plant_id == bindparam("plant_id"), _OBS.leaf_id.is_not(None))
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


def plant_growth_rows(
    s: Session, plant_id: str, start: datetime | None, end: datetime | None
) -> tuple[list[Any], list[Any], list[Any]]:
    """The rows of a plant's growth report within [start, end] (either may be None):

    * its tracked observations, oldest first (:data:`OBSERVATION_COLUMNS`);
    * its leaves, by number, each with one of its alerts per row (id, number, status, models as JSON text,
      alert id, kind, status, scan id, created_at; the alert columns None for a leaf without alerts);
    * its heights, oldest first (scan id, captured_at, height_mm, leaf_count)."""
    obs_q, leaves_q, heights_q = _statements(start is not None, end is not None)
    params: dict[str, Any] = {"plant_id": plant_id, "start": start, "end": end}
    return (list(s.execute(obs_q, params).all()), list(s.execute(leaves_q, params).all()),
            list(s.execute(heights_q, params).all()))


def manual_with_leaves(s: Session, farm_id: str, plant_id: str | None = None) -> list[tuple[ManualMeasurement, Leaf]]:
    """The farm's caliper measurements (of one plant's leaves when given), each with its leaf."""
    q = select(ManualMeasurement, Leaf).join(Leaf, Leaf.id == ManualMeasurement.leaf_id).where(
        ManualMeasurement.farm_id == farm_id)
    if plant_id:
        q = q.where(Leaf.plant_id == plant_id)
    return list(s.execute(q).tuples().all())
