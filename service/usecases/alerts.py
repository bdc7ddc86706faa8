"""Alerts as people handle them: the farm's list, acknowledge, resolve; the farm's alert thresholds.

(Opening alerts is the pipeline's alerting step, :mod:`service.usecases.alerting`.)"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from service.core.alerts import AlertRules, evidence_severity
from service.db.base import utcnow
from service.db.models import Alert, Farm
from service.db.repositories import alerts as alerts_repo


class AlreadyResolved(ValueError):
    """A resolved alert cannot be acknowledged."""


def alert_dict(a: Alert) -> dict[str, Any]:
    """One alert as the API shows it (:class:`service.api.schemas.AlertOut`)."""
    return {"id": a.id, "kind": a.kind, "plant_id": a.plant_id, "leaf_id": a.leaf_id, "scan_id": a.scan_id,
            "status": a.status, "severity": evidence_severity(a.evidence), "message": a.message, "evidence": a.evidence,
            "created_at": a.created_at.isoformat(),
            "acknowledged_at": a.acknowledged_at.isoformat() if a.acknowledged_at else None,
            "resolved_at": a.resolved_at.isoformat() if a.resolved_at else None}  # fmt: skip


def listing(s: Session, farm: Farm, *, status: str | None = None, plant_id: str | None = None,
            kind: str | None = None, limit: int = 200) -> list[dict[str, Any]]:
    """The farm's alerts, newest first."""
    return [alert_dict(a) for a in alerts_repo.of_farm(s, farm.id, status=status, plant_id=plant_id, kind=kind,
                                                       limit=limit)]  # fmt: skip


def acknowledge(alert: Alert) -> dict[str, Any]:
    """A person has seen it (a new drop of the same leaf may raise a new alert); :class:`AlreadyResolved`
    for a resolved one. Acknowledging twice changes nothing."""
    if alert.status == "resolved":
        raise AlreadyResolved("alert is already resolved")
    if alert.status == "open":
        alert.status, alert.acknowledged_at = "acknowledged", utcnow()
    return alert_dict(alert)


def resolve(alert: Alert) -> dict[str, Any]:
    if alert.status != "resolved":
        alert.status, alert.resolved_at = "resolved", utcnow()
    return alert_dict(alert)


def rules(farm: Farm) -> dict[str, Any]:
    """The farm's alert thresholds (defaults where not set)."""
    return AlertRules.from_dict(farm.alert_rules or {}).to_dict()


def set_rules(farm: Farm, given: dict[str, Any]) -> dict[str, Any]:
    """Replace the farm's thresholds with ``given`` (missing keys: defaults); ValueError (or TypeError,
    KeyError) naming what is wrong when they are not valid rules."""
    new = AlertRules.from_dict(given)
    farm.alert_rules = new.to_dict()
    return new.to_dict()
