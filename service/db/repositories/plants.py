"""Queries on plants: the plant list with each plant's counts in one query, the row lock of a plant."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.db.models import Alert, Leaf, Plant, Scan


@dataclass(frozen=True)
class PlantStats:
    """What the plant list shows beside each plant."""

    last_scan_at: datetime | None = None
    scan_count: int = 0
    leaf_count: int = 0  # active leaf tracks
    open_alerts: int = 0


def get(s: Session, farm_id: str, plant_id: str) -> Plant | None:
    """The plant, or None when there is none of that id in the farm."""
    plant = s.get(Plant, plant_id)
    return plant if plant is not None and plant.farm_id == farm_id else None


def by_code(s: Session, farm_id: str, code: str) -> Plant | None:
    return s.scalar(select(Plant).where(Plant.farm_id == farm_id, Plant.code == code))


def lock(s: Session, plant_id: str) -> Plant:
    """The plant row, locked until the end of the transaction (``SELECT ... FOR UPDATE``; SQLite serialises
    writers anyway): tracking and corrections of one plant never interleave."""
    return s.execute(select(Plant).where(Plant.id == plant_id).with_for_update()).scalar_one()


def _rows_of(model: type[Scan] | type[Leaf] | type[Alert], farm_id: str, plant_ids: list[str] | None) -> Any:
    """The rows of ``model`` that belong to the plants asked for (the farm's, or only ``plant_ids``)."""
    return model.plant_id.in_(plant_ids) if plant_ids is not None else model.farm_id == farm_id


def with_stats(s: Session, farm_id: str, *, code: str | None = None,
               plant_ids: list[str] | None = None) -> list[tuple[Plant, PlantStats]]:
    """The farm's plants by code (only ``code``, or only ``plant_ids``, when given), each with its
    :class:`PlantStats`: one query, the counts grouped per plant in subqueries joined to the plants."""
    scans = (select(Scan.plant_id, func.max(Scan.captured_at).label("last"), func.count().label("n"))
             .where(_rows_of(Scan, farm_id, plant_ids)).group_by(Scan.plant_id).subquery())
    leaves = (select(Leaf.plant_id, func.count().label("n"))
              .where(_rows_of(Leaf, farm_id, plant_ids), Leaf.status == "active").group_by(Leaf.plant_id).subquery())
    alerts = (select(Alert.plant_id, func.count().label("n"))
              .where(_rows_of(Alert, farm_id, plant_ids), Alert.status == "open").group_by(Alert.plant_id).subquery())
    q = (
        select(Plant, scans.c.last, scans.c.n, leaves.c.n, alerts.c.n)
        .outerjoin(scans, scans.c.plant_id == Plant.id)
        .outerjoin(leaves, leaves.c.plant_id == Plant.id)
        .outerjoin(alerts, alerts.c.plant_id == Plant.id)
        .where(Plant.farm_id == farm_id)
        .order_by(Plant.code)
    )  # fmt: skip
    if code is not None:
        q = q.where(Plant.code == code)
    if plant_ids is not None:
        q = q.where(Plant.id.in_(plant_ids))
    return [
        (plant, PlantStats(last_scan_at=last, scan_count=n_scans or 0, leaf_count=n_leaves or 0,
                           open_alerts=n_alerts or 0))
        for plant, last, n_scans, n_leaves, n_alerts in s.execute(q).tuples().all()
    ]  # fmt: skip
