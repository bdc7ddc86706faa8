"""Plants as the API shows them: each with its scan, leaf and alert counts, and whether it is overdue."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.db.base import utcnow
from service.db.models import Farm, Plant
from service.db.repositories import plants as plants_repo
from service.db.repositories.plants import PlantStats


class CodeTaken(ValueError):
    """Another plant of the farm has that code."""


@dataclass(frozen=True)
class PlantSummary:
    plant: Plant
    stats: PlantStats
    overdue: bool


def _overdue_days(farm: Farm, default_days: float) -> int:
    return int((farm.alert_rules or {}).get("overdue_days", default_days))


def _summary(plant: Plant, stats: PlantStats, overdue_days: int, now: datetime) -> PlantSummary:
    last = stats.last_scan_at
    return PlantSummary(plant, stats, overdue=last is not None and now - last > timedelta(days=overdue_days))


def summaries(s: Session, farm: Farm, *, default_overdue_days: float, code: str | None = None,
              plant_ids: list[str] | None = None) -> list[PlantSummary]:
    """The farm's plants by code (only ``code`` or ``plant_ids`` when given), with their counts (one query)
    and whether their last scan is older than the farm's ``overdue_days`` (default ``default_overdue_days``)."""
    days = _overdue_days(farm, default_overdue_days)
    now = utcnow()
    return [_summary(pl, st, days, now)
            for pl, st in plants_repo.with_stats(s, farm.id, code=code, plant_ids=plant_ids)]  # fmt: skip


def summary(s: Session, farm: Farm, plant: Plant, *, default_overdue_days: float) -> PlantSummary:
    (one,) = summaries(s, farm, default_overdue_days=default_overdue_days, plant_ids=[plant.id])
    return one


def create(s: Session, farm: Farm, *, code: str, cultivar: str | None, location: str | None,
           planted_at: datetime | None) -> Plant:
    """A new plant of the farm; :class:`CodeTaken` when the code is taken (the session is rolled back)."""
    plant = Plant(farm_id=farm.id, code=code, cultivar=cultivar, location=location, planted_at=planted_at)
    s.add(plant)
    try:
        s.flush()
    except IntegrityError as exc:
        s.rollback()
        raise CodeTaken(code) from exc
    return plant
