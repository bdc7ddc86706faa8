"""Queries on observations: a scan's results (replaced on reprocess), a plant's heights, an observation."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from service.db.models import LeafObservation, PlantObservation


def get(s: Session, farm_id: str, observation_id: str) -> LeafObservation | None:
    """The observation, or None when there is none of that id in the farm."""
    o = s.get(LeafObservation, observation_id)
    return o if o is not None and o.farm_id == farm_id else None


def delete_scan_results(s: Session, scan_id: str) -> None:
    """Delete the scan's leaf and plant observations (before writing them again)."""
    s.execute(delete(LeafObservation).where(LeafObservation.scan_id == scan_id))
    s.execute(delete(PlantObservation).where(PlantObservation.scan_id == scan_id))
    s.flush()


def plant_heights(s: Session, plant_id: str) -> list[PlantObservation]:
    """The plant's per-scan heights, oldest first."""
    return list(s.scalars(select(PlantObservation).where(PlantObservation.plant_id == plant_id)
                          .order_by(PlantObservation.captured_at)))  # fmt: skip


def count_since(s: Session, farm_id: str, since: datetime) -> int:
    """The farm's leaf observations written since ``since``."""
    return int(s.scalar(select(func.count()).select_from(LeafObservation).where(
        LeafObservation.farm_id == farm_id, LeafObservation.created_at >= since)) or 0)  # fmt: skip
