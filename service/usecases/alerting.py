"""The alerting step: evaluate the farm's alert rules (:mod:`service.core.alerts`) about a scan, open the
alerts (one open alert per leaf or plant and kind: no flicker; a suspected shrink is upgraded in place when
it is confirmed), and write a webhook delivery row per alert to announce and receiver, whose sending job goes
into the caller's :class:`~service.usecases.jobs.JobBuffer`.

Called inside the caller's transaction, with the plant's row locked."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import delete
from sqlalchemy.orm import Session

from service.core import alerts as alert_rules
from service.core.growth import as_utc
from service.core.types import CameraModel
from service.core.visibility import line_of_sight, view_status
from service.db.models import Alert, Farm, Leaf, LeafView, Plant, Scan
from service.db.repositories import alerts as alerts_repo
from service.db.repositories import leaves as leaves_repo
from service.db.repositories import observations as observations_repo
from service.db.repositories import scans as scans_repo
from service.db.repositories import webhooks as webhooks_repo
from service.usecases.jobs import DELIVER_WEBHOOK, JobBuffer

Sightline = Callable[[np.ndarray], list[str]]
"""``sightline(places_mm)``: what the camera sees at (K, 3) places of this scan in mm, one of
:data:`service.core.visibility.Sight` per place (see :func:`service.core.visibility.line_of_sight`)."""


class SceneView:
    """A scan's geometry for the rules: called, it is a :data:`Sightline`; :meth:`views` tells whether the
    camera could have seen places at all (:func:`service.core.visibility.view_status`: ``out_of_view``,
    ``hidden`` or ``visible``).

    xyz : (H, W, 3) float, mm, the organized cloud; camera_center_mm : (3,); camera : the scan's camera
    (None: the projection is fitted to the cloud's own pixel grid)."""

    def __init__(self, xyz: np.ndarray, camera_center_mm: np.ndarray, camera: CameraModel | None = None) -> None:
        self.xyz, self.camera_center_mm, self.camera = xyz, camera_center_mm, camera

    def __call__(self, places_mm: np.ndarray) -> list[str]:
        return list(line_of_sight(places_mm, self.xyz, self.camera_center_mm))

    def views(self, places_mm: np.ndarray) -> list[str]:
        return list(view_status(places_mm, self.xyz, camera=self.camera, camera_center_mm=self.camera_center_mm))


def series_for_leaf(s: Session, leaf_id: str, metric: str = "length_mm") -> list[alert_rules.SeriesPoint]:
    """The leaf's observations of ``metric`` as the alert rules read them, oldest first."""
    sigma_col = "width_sigma_mm" if metric == "width_mm" else "length_sigma_mm"
    return [
        alert_rules.SeriesPoint(
            scan_id=o.scan_id, captured_at=o.captured_at,
            value_mm=float("nan") if getattr(o, metric) is None else float(getattr(o, metric)),
            sigma_mm=float(getattr(o, sigma_col) or 0.0), flags=tuple(o.flags or ()),
            width_mm=float(o.width_mm) if metric == "length_mm" and o.width_mm is not None else float("nan"),
            width_sigma_mm=float(o.width_sigma_mm) if metric == "length_mm" and o.width_sigma_mm else float("nan"),
            area_mm2=float(o.area_mm2) if metric == "length_mm" and o.area_mm2 is not None else float("nan"),
        )
        for o in leaves_repo.observations(s, leaf_id)
    ]  # fmt: skip


def height_series(s: Session, plant_id: str) -> list[alert_rules.SeriesPoint]:
    """The plant's heights as the height rule reads them, oldest first."""
    return [
        alert_rules.SeriesPoint(scan_id=o.scan_id, captured_at=o.captured_at,
                                value_mm=float("nan") if o.height_mm is None else o.height_mm, sigma_mm=2.0, flags=())
        for o in observations_repo.plant_heights(s, plant_id)
    ]  # fmt: skip


def open_alert(s: Session, *, farm_id: str, plant_id: str | None, leaf_id: str | None, scan_id: str | None,
               cand: alert_rules.AlertCandidate) -> Alert | None:
    """Create an alert unless one is already open for the same leaf (or plant) and kind (no flicker); a
    ``confirmed`` candidate upgrades an open ``suspected`` one in place (its message, evidence and scan).
    Returns the alert created or upgraded (to announce), else None."""
    key = f"{cand.kind}:{leaf_id or plant_id or farm_id}"
    open_id = alerts_repo.open_id(s, farm_id, key)
    if open_id is not None:
        alert = s.get(Alert, open_id)
        if (alert is None or cand.severity != "confirmed"
                or (alert.evidence or {}).get("severity") != "suspected"):  # fmt: skip
            return None
        alert.message, alert.evidence = cand.message, _jsonable(cand.evidence)
        alert.scan_id = scan_id or cand.scan_id
        s.flush()
        return alert
    return alerts_repo.add(s, Alert(
        farm_id=farm_id, plant_id=plant_id, leaf_id=leaf_id, scan_id=scan_id or cand.scan_id, kind=cand.kind,
        dedupe_key=key, status="open", message=cand.message, evidence=_jsonable(cand.evidence)))  # fmt: skip


def severity(alert: Alert) -> str | None:
    """A shrink alert's tier (``suspected`` / ``confirmed``, kept in its evidence); None for other kinds."""
    return alert_rules.evidence_severity(alert.evidence)


def to_announce(alerts: Sequence[Alert], rules: alert_rules.AlertRules) -> list[Alert]:
    """The alerts whose webhooks go out: all, or without the suspected ones when the farm's rules say
    ``send_suspected`` false (those are sent once confirmed)."""
    return [a for a in alerts if rules.send_suspected or severity(a) != "suspected"]


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, datetime):
        return obj.isoformat()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "item"):
        return _jsonable(obj.item())
    return obj


def judge_by_sight(gone: Sequence[tuple[Leaf, alert_rules.AlertCandidate]], sights: Sequence[str],
                   rules: alert_rules.AlertRules) -> list[tuple[Leaf, alert_rules.AlertCandidate]]:
    """The ``leaf_disappeared`` candidates that stand once the camera's view of each leaf's last place is
    known (``sights[i]`` for ``gone[i]``): none where the camera sees a surface right there (most likely the
    leaf, undetected); none where that place is hidden behind nearer leaves, unless the farm's rules say
    ``disappear_if_hidden`` (then the message says it may still be there). Pure: no database."""
    kept = []
    for (leaf, cand), sight in zip(gone, sights, strict=True):
        if sight == "surface":
            continue
        if sight == "hidden" and not rules.disappear_if_hidden:
            continue
        cand.evidence["line_of_sight"] = sight
        if sight == "hidden":
            cand = replace(cand, message=cand.message + "; its place is hidden behind other leaves now, "
                           "so it may still be there")  # fmt: skip
        kept.append((leaf, cand))
    return kept


def evaluate(s: Session, farm: Farm, plant: Plant, scan: Scan, rules: alert_rules.AlertRules, scan_index: int,
             assignments: dict[int, tuple[str, float]], sightline: Sightline | None = None,
             drooped_leaves: set[str] | None = None) -> list[Alert]:
    """Open (or upgrade) the alerts about this scan: a leaf's shrink (its observation in this scan, judged
    against the growth of the plant's other co-tracked leaves), wilting (leaflets the tracker's droop pass
    linked), a height drop, and, when this is the plant's latest scan, leaves gone (with ``sightline``,
    judged by what the camera sees where they were: :func:`judge_by_sight`; a :class:`SceneView` also says
    whether the camera could see that place at all: out of view or hidden, no alert). Returns the alerts
    created or upgraded."""
    created: list[Alert] = []

    def keep(a: Alert | None) -> None:
        if a is not None:
            created.append(a)

    touched = {tid for tid, _ in assignments.values()}
    if touched:
        series = {leaf.id: series_for_leaf(s, leaf.id) for leaf in leaves_repo.tracks(s, plant.id)}
        for leaf_id in touched - series.keys():
            series[leaf_id] = series_for_leaf(s, leaf_id)
        peers = alert_rules.peer_growth(series, rules)
        for leaf_id in sorted(touched):
            for cand in alert_rules.evaluate_leaf(series[leaf_id], rules, peers=peers, leaf_id=leaf_id):
                if cand.scan_id == scan.id:  # only alerts about this scan's observation
                    keep(open_alert(s, farm_id=farm.id, plant_id=plant.id, leaf_id=leaf_id, scan_id=scan.id,
                                    cand=cand))  # fmt: skip
    heights = height_series(s, plant.id)
    if drooped_leaves:
        # one plant-level alert; the evidence names the leaves (L<number>) and keeps their ids
        named = {lf.id: f"L{lf.number}" for lf in leaves_repo.by_ids(s, drooped_leaves)}
        for cand in alert_rules.evaluate_wilting(sorted(named.values()), rules, scan_id=scan.id,
                                                 captured_at=scan.captured_at):  # fmt: skip
            cand.evidence["leaf_ids"] = sorted(named)
            keep(open_alert(s, farm_id=farm.id, plant_id=plant.id, leaf_id=None, scan_id=scan.id, cand=cand))
    for cand in alert_rules.evaluate_height(heights, rules):
        if cand.scan_id == scan.id:
            keep(open_alert(s, farm_id=farm.id, plant_id=plant.id, leaf_id=None, scan_id=scan.id, cand=cand))
    views = record_views(s, plant, scan, touched, sightline)
    if scan_index >= scans_repo.latest_scan_index(s, plant.id, rules.visit_minutes):
        for leaf, cand in _gone(s, plant, scan_index, touched, rules, sightline, views):
            keep(open_alert(s, farm_id=farm.id, plant_id=plant.id, leaf_id=leaf.id, scan_id=scan.id, cand=cand))
    return created


def record_views(s: Session, plant: Plant, scan: Scan, touched: set[str],
                 sightline: Sightline | None) -> dict[str, str]:
    """Leaf id -> what this scan's camera could see of each track of the plant it did not match (seen before
    this scan): ``out_of_view`` / ``hidden`` ones are stored (:class:`~service.db.models.LeafView`, replacing
    the scan's earlier ones), ``visible`` ones are not. Needs a :class:`SceneView`; else nothing is known."""
    s.execute(delete(LeafView).where(LeafView.scan_id == scan.id))
    if not isinstance(sightline, SceneView):
        return {}
    missed = [leaf for leaf in leaves_repo.tracks(s, plant.id) if leaf.id not in touched
              and leaf.last_seen_at is not None and as_utc(leaf.last_seen_at) < as_utc(scan.captured_at)]  # fmt: skip
    if not missed:
        return {}
    out = dict(zip([leaf.id for leaf in missed], sightline.views(_places(missed)), strict=True))
    for leaf in missed:
        if out[leaf.id] != "visible":
            s.add(LeafView(farm_id=scan.farm_id, plant_id=plant.id, scan_id=scan.id, leaf_id=leaf.id,
                           captured_at=scan.captured_at, view=out[leaf.id]))  # fmt: skip
    return out


def _gone(s: Session, plant: Plant, scan_index: int, touched: set[str], rules: alert_rules.AlertRules,
          sightline: Sightline | None, views: dict[str, str] | None = None) -> list[tuple[Leaf, alert_rules.AlertCandidate]]:
    """The plant's tracks this scan missed that the disappearance rule reports."""
    seen = leaves_repo.times_seen(s, plant.id)
    # one alert per disappearance: none for a leaf already reported gone since it was last seen (even if
    # that alert was acknowledged), and the verdict is looked for in the first few scans of its absence
    reported = alerts_repo.last_disappearance(s, plant.id)
    missing: list[Leaf] = []
    for leaf in leaves_repo.tracks(s, plant.id):
        if leaf.id in touched or scan_index - leaf.last_seen_scan_index > rules.disappear_after_scans + 2:
            continue
        last_report = reported.get(leaf.id)
        if last_report is not None and (leaf.last_seen_at is None or
                                        as_utc(last_report) >= as_utc(leaf.last_seen_at)):  # fmt: skip
            continue
        missing.append(leaf)
    gone: list[tuple[Leaf, alert_rules.AlertCandidate]] = []
    for leaf in missing:  # its predicted place: could the camera see it at all? (record_views)
        view = (views or {}).get(leaf.id)
        for cand in alert_rules.evaluate_disappearance(leaf.last_seen_scan_index, scan_index, rules, view=view,
                                                       track_id=f"L{leaf.number}", times_seen=seen.get(leaf.id, 0)):
            gone.append((leaf, cand))
    if gone and sightline is not None:
        gone = judge_by_sight(gone, sightline(_places([leaf for leaf, _ in gone])), rules)
    return gone


def _places(leaves: Sequence[Leaf]) -> np.ndarray:
    """(K, 3) mm: the tracks' places (predicted into the latest scan's frame by the tracker), NaN if unknown."""
    return np.array([[float("nan") if c is None else float(c) for c in (leaf.centroid_mm or (None, None, None))]
                     for leaf in leaves], dtype=float).reshape(-1, 3)  # fmt: skip


def queue_deliveries(s: Session, farm_id: str, alerts: Sequence[Alert], jobs: JobBuffer,
                     rules: alert_rules.AlertRules | None = None) -> None:
    """A pending webhook delivery per alert to announce (:func:`to_announce` with the farm's ``rules``) and
    active receiver of the farm; their sending jobs go into ``jobs``, to be sent after the commit."""
    alerts = to_announce(alerts, rules or alert_rules.AlertRules())
    if not alerts:
        return
    hooks = webhooks_repo.active(s, farm_id)
    for alert in alerts:
        for hook in hooks:
            d = webhooks_repo.add_delivery(s, farm_id=farm_id, webhook_id=hook.id, alert_id=alert.id)
            jobs.add(DELIVER_WEBHOOK, d.id)
