"""Leaf tracks as the API shows them, and a person's corrections of the tracker: merge two tracks, split one,
relink one observation; caliper measurements of a leaf.

The functions take rows the caller has already found in the principal's farm and work inside the caller's
unit of work (nothing is committed here). A correction the data does not allow raises
:class:`CorrectionRefused`."""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from service.core.alerts import AlertRules
from service.db.models import Farm, Leaf, LeafObservation, ManualMeasurement
from service.db.repositories import leaves as leaves_repo
from service.db.repositories import plants as plants_repo
from service.usecases.growth_models import cached_leaf_model, obs_dict
from service.usecases.tracking import rebuild_track


class CorrectionRefused(ValueError):
    """The correction contradicts the data (e.g. both leaves were seen in one scan). ``field``: the request
    field at fault, if one is."""

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


def _iso(dt: datetime | None) -> str | None:
    return dt.isoformat() if dt else None


def summaries(s: Session, leaves: Sequence[Leaf]) -> list[dict[str, Any]]:
    """Each leaf track with its observation count and latest observation
    (:class:`service.api.schemas.LeafSummary`); one query for all of them."""
    stats = leaves_repo.observation_stats(s, [lf.id for lf in leaves])
    out = []
    for leaf in leaves:
        n, last = stats.get(leaf.id, (0, None))
        out.append({"leaf_id": leaf.id, "plant_id": leaf.plant_id, "number": leaf.number, "name": f"L{leaf.number}",
                    "status": leaf.status, "merged_into_id": leaf.merged_into_id,
                    "first_seen_at": _iso(leaf.first_seen_at), "last_seen_at": _iso(leaf.last_seen_at),
                    "observation_count": n, "latest": obs_dict(last) if last is not None else None})  # fmt: skip
    return out


def summary(s: Session, leaf: Leaf) -> dict[str, Any]:
    return summaries(s, [leaf])[0]


def plant_leaves(s: Session, plant_id: str, *, include_merged: bool = False) -> list[dict[str, Any]]:
    """The plant's leaf tracks by number, with their latest size."""
    return summaries(s, leaves_repo.of_plant(s, plant_id, include_merged=include_merged))


def detail(s: Session, leaf: Leaf) -> dict[str, Any]:
    """One leaf track with all its observations, its length growth model (cached on the row) and its caliper
    measurements (:class:`service.api.schemas.LeafDetail`)."""
    obs = leaves_repo.observations(s, leaf.id)
    out = summary(s, leaf)
    out["observations"] = [obs_dict(o) for o in obs]
    out["model"] = cached_leaf_model(leaf, obs, "length_mm")
    out["manual"] = [_manual(m) for m in leaves_repo.manual(s, leaf.id)]
    out["out_of_view"] = leaves_repo.views_of(s, [leaf.id]).get(leaf.id, [])
    return out


def _manual(m: ManualMeasurement) -> dict[str, Any]:
    return {"id": m.id, "measured_at": m.measured_at.isoformat(), "length_mm": m.length_mm, "width_mm": m.width_mm,
            "note": m.note}  # fmt: skip


def _visit_minutes(farm: Farm) -> float:
    return AlertRules.from_dict(farm.alert_rules or {}).visit_minutes


def _new_leaf(s: Session, plant_id: str) -> Leaf:
    return leaves_repo.add(s, plants_repo.lock(s, plant_id))


def merge(s: Session, farm: Farm, src: Leaf, dst: Leaf) -> dict[str, Any]:
    """The tracker split one leaf into two: move ``src``'s observations into ``dst``; ``src`` is kept as
    merged. Returns ``dst``'s summary."""
    if src.id == dst.id or src.plant_id != dst.plant_id:
        raise CorrectionRefused("into: must be another leaf of the same plant", field="into")
    if "merged" in (src.status, dst.status):
        raise CorrectionRefused("cannot merge a leaf that was already merged")
    if leaves_repo.scan_ids(s, src.id) & leaves_repo.scan_ids(s, dst.id):
        raise CorrectionRefused("both leaves were observed in the same scan: they are different leaves "
                                "(relink single observations instead)")  # fmt: skip
    for o in leaves_repo.observations(s, src.id):
        o.leaf_id = dst.id
    src.status, src.merged_into_id = "merged", dst.id
    s.flush()
    visit = _visit_minutes(farm)
    rebuild_track(s, dst, visit_minutes=visit)
    rebuild_track(s, src, visit_minutes=visit)
    return summary(s, dst)


def split(s: Session, farm: Farm, leaf: Leaf, cut: datetime) -> dict[str, Any]:
    """The tracker joined two leaves: the observations captured from ``cut`` on become a new leaf. Returns
    both summaries (:class:`service.api.schemas.SplitOut`)."""
    moving = leaves_repo.observations_from(s, leaf.id, cut)
    if not moving or not leaves_repo.count_before(s, leaf.id, cut):
        raise CorrectionRefused("from_captured_at: must leave observations on both sides", field="from_captured_at")
    new = _new_leaf(s, leaf.plant_id)
    for o in moving:
        o.leaf_id = new.id
    s.flush()
    visit = _visit_minutes(farm)
    rebuild_track(s, leaf, visit_minutes=visit)
    rebuild_track(s, new, visit_minutes=visit)
    return {"leaf": summary(s, leaf), "new_leaf": summary(s, new)}


def relink(s: Session, farm: Farm, o: LeafObservation, target: Leaf | None) -> dict[str, Any]:
    """Assign one observation to the leaf ``target`` (None: a new leaf). Returns the observation with its new
    ``leaf_id`` (:class:`service.api.schemas.RelinkedObservation`)."""
    old = s.get(Leaf, o.leaf_id) if o.leaf_id else None
    if target is None:
        target = _new_leaf(s, o.plant_id)
    else:
        if target.plant_id != o.plant_id or target.status == "merged":
            raise CorrectionRefused("leaf_id: must be an unmerged leaf of the same plant", field="leaf_id")
        clash = leaves_repo.observation_in_scan(s, target.id, o.scan_id)
        if clash and clash != o.id:
            raise CorrectionRefused("leaf_id: that leaf already has an observation in this scan", field="leaf_id")
    o.leaf_id = target.id
    if o.flags and "ambiguous" in o.flags:
        # the tracker was unsure of this link; a person has now said which leaf it is
        o.flags = [f for f in o.flags if f != "ambiguous"]
    s.flush()
    visit = _visit_minutes(farm)
    rebuild_track(s, target, visit_minutes=visit)
    if old is not None:
        rebuild_track(s, old, visit_minutes=visit)
    return obs_dict(o) | {"leaf_id": target.id}


def add_manual(s: Session, farm: Farm, leaf: Leaf, *, measured_at: datetime, length_mm: float | None,
               width_mm: float | None, note: str | None) -> dict[str, Any]:
    """Record a caliper measurement of a leaf (for the accuracy report)
    (:class:`service.api.schemas.ManualCreated`)."""
    m = ManualMeasurement(farm_id=farm.id, leaf_id=leaf.id, measured_at=measured_at, length_mm=length_mm,
                          width_mm=width_mm, note=note)  # fmt: skip
    s.add(m)
    s.flush()
    return _manual(m) | {"leaf_id": leaf.id}
