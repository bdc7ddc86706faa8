"""Queries on leaf tracks: a plant's tracks, their latest observation and counts, corrections' look-ups."""

from __future__ import annotations

from collections.abc import Iterable
from datetime import datetime

from sqlalchemy import func, select
from sqlalchemy.orm import Session, aliased

from service.db.models import Leaf, LeafObservation, LeafView, ManualMeasurement, Plant


def get(s: Session, farm_id: str, leaf_id: str) -> Leaf | None:
    """The leaf track, or None when there is none of that id in the farm."""
    leaf = s.get(Leaf, leaf_id)
    return leaf if leaf is not None and leaf.farm_id == farm_id else None


def of_plant(s: Session, plant_id: str, *, include_merged: bool = False) -> list[Leaf]:
    """The plant's leaf tracks by number (without those merged into another, unless ``include_merged``)."""
    q = select(Leaf).where(Leaf.plant_id == plant_id).order_by(Leaf.number)
    if not include_merged:
        q = q.where(Leaf.status != "merged")
    return list(s.scalars(q))


def tracks(s: Session, plant_id: str) -> list[Leaf]:
    """The plant's live tracks (active or inactive, not merged), in no particular order."""
    return list(s.scalars(select(Leaf).where(Leaf.plant_id == plant_id, Leaf.status != "merged")))


def by_ids(s: Session, leaf_ids: Iterable[str]) -> list[Leaf]:
    ids = list(leaf_ids)
    return list(s.scalars(select(Leaf).where(Leaf.id.in_(ids)))) if ids else []


def add(s: Session, plant: Plant, *, first_seen_at: datetime | None = None) -> Leaf:
    """A new active track with the plant's next leaf number (flushed: it has its id). Hold the plant's row
    lock (:func:`service.db.repositories.plants.lock`) so two writers never take the same number."""
    leaf = Leaf(farm_id=plant.farm_id, plant_id=plant.id, number=plant.next_leaf_number, status="active",
                first_seen_at=first_seen_at)
    plant.next_leaf_number += 1
    s.add(leaf)
    s.flush()
    return leaf


def drop_empty(s: Session, plant_id: str) -> None:
    """Delete the plant's unmerged tracks that have no observation left."""
    has_obs = select(LeafObservation.id).where(LeafObservation.leaf_id == Leaf.id).exists()
    for leaf in s.scalars(select(Leaf).where(Leaf.plant_id == plant_id, ~has_obs, Leaf.status != "merged")):
        s.delete(leaf)
    s.flush()


def observation_stats(s: Session, leaf_ids: Iterable[str]) -> dict[str, tuple[int, LeafObservation]]:
    """Leaf id -> (number of observations, the latest one) for each of ``leaf_ids`` that has observations:
    one query (window functions over the leaves' observations)."""
    ids = list(leaf_ids)
    if not ids:
        return {}
    part = LeafObservation.leaf_id
    ranked = (
        select(LeafObservation,
               func.row_number().over(partition_by=part, order_by=LeafObservation.captured_at.desc()).label("rn"),
               func.count().over(partition_by=part).label("n"))
        .where(part.in_(ids))
        .subquery()
    )  # fmt: skip
    latest = aliased(LeafObservation, ranked)
    rows = s.execute(select(latest, ranked.c.n).where(ranked.c.rn == 1)).tuples().all()
    return {o.leaf_id: (int(n), o) for o, n in rows if o.leaf_id is not None}


def observations(s: Session, leaf_id: str) -> list[LeafObservation]:
    """The leaf's observations, oldest first."""
    return list(s.scalars(select(LeafObservation).where(LeafObservation.leaf_id == leaf_id)
                          .order_by(LeafObservation.captured_at)))  # fmt: skip


def observations_of(s: Session, leaf_ids: Iterable[str]) -> dict[str, list[LeafObservation]]:
    """Leaf id -> its observations, oldest first (one query)."""
    ids = list(leaf_ids)
    out: dict[str, list[LeafObservation]] = {i: [] for i in ids}
    if ids:
        for o in s.scalars(select(LeafObservation).where(LeafObservation.leaf_id.in_(ids))
                           .order_by(LeafObservation.captured_at)):  # fmt: skip
            out[o.leaf_id or ""].append(o)
    return out


def scan_ids(s: Session, leaf_id: str) -> set[str]:
    """The scans the leaf was observed in."""
    return set(s.scalars(select(LeafObservation.scan_id).where(LeafObservation.leaf_id == leaf_id)))


def observations_from(s: Session, leaf_id: str, cut: datetime) -> list[LeafObservation]:
    """The leaf's observations captured at or after ``cut``."""
    return list(s.scalars(select(LeafObservation).where(LeafObservation.leaf_id == leaf_id,
                                                        LeafObservation.captured_at >= cut)))  # fmt: skip


def count_before(s: Session, leaf_id: str, cut: datetime) -> int:
    """How many of the leaf's observations were captured before ``cut``."""
    return int(s.scalar(select(func.count()).select_from(LeafObservation).where(
        LeafObservation.leaf_id == leaf_id, LeafObservation.captured_at < cut)) or 0)  # fmt: skip


def observation_in_scan(s: Session, leaf_id: str, scan_id: str) -> str | None:
    """The id of the leaf's observation in that scan, if it has one."""
    return s.scalar(select(LeafObservation.id).where(LeafObservation.leaf_id == leaf_id,
                                                     LeafObservation.scan_id == scan_id))  # fmt: skip


def times_seen(s: Session, plant_id: str) -> dict[str, int]:
    """Leaf id -> number of observations, over the plant's tracked observations."""
    rows = s.execute(select(LeafObservation.leaf_id, func.count()).where(
        LeafObservation.plant_id == plant_id, LeafObservation.leaf_id.is_not(None))
        .group_by(LeafObservation.leaf_id)).tuples().all()  # fmt: skip
    return {lid: int(n) for lid, n in rows if lid is not None}


def manual(s: Session, leaf_id: str) -> list[ManualMeasurement]:
    """The leaf's caliper measurements, oldest first."""
    return list(s.scalars(select(ManualMeasurement).where(ManualMeasurement.leaf_id == leaf_id)
                          .order_by(ManualMeasurement.measured_at)))  # fmt: skip


def views_of(s: Session, leaf_ids: Iterable[str], start: datetime | None = None,
             end: datetime | None = None) -> dict[str, list[dict[str, str]]]:
    """Leaf id -> the scans that could not see it (:class:`LeafView`: ``out_of_view`` / ``hidden``), oldest
    first, as ``{"scan_id", "captured_at", "view"}``; ``start``/``end`` bound captured_at."""
    ids = list(leaf_ids)
    if not ids:
        return {}
    q = select(LeafView.leaf_id, LeafView.scan_id, LeafView.captured_at, LeafView.view).where(LeafView.leaf_id.in_(ids))
    if start is not None:
        q = q.where(LeafView.captured_at >= start)
    if end is not None:
        q = q.where(LeafView.captured_at <= end)
    out: dict[str, list[dict[str, str]]] = {}
    for lid, scan, at, view in s.execute(q.order_by(LeafView.captured_at)).tuples():
        out.setdefault(lid, []).append({"scan_id": scan, "captured_at": at.isoformat(), "view": view})
    return out
