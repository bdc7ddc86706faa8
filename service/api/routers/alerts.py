"""Alerts (list, acknowledge, resolve) and the farm's alert thresholds."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, Query
from pydantic import BaseModel, ConfigDict, create_model
from sqlalchemy import select

from service.api.deps import Admin, Reader
from service.api.errors import ApiError, not_found
from service.core.alerts import AlertKind, AlertRules
from service.db.base import utcnow
from service.db.models import Alert

router = APIRouter(tags=["alerts"])


def _rules_model() -> type[BaseModel]:
    """A request model with AlertRules' fields (all optional: missing ones take the defaults)."""
    import dataclasses

    from pydantic import StrictBool, StrictFloat, StrictInt, StrictStr

    # strict: JSON true/false is not a number here, nor 1 a boolean (lax pydantic would take both)
    strict: dict[Any, Any] = {"float": StrictFloat | StrictInt, "int": StrictInt, "bool": StrictBool,
                              "str": StrictStr, float: StrictFloat | StrictInt, int: StrictInt,
                              bool: StrictBool, str: StrictStr}  # JSON integers are fine for float fields
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(AlertRules):
        fields[f.name] = (strict[f.type] | None, None)
    return create_model("AlertRulesIn", __config__=ConfigDict(extra="forbid"), **fields)


AlertRulesIn = _rules_model()


def alert_dict(a: Alert) -> dict[str, Any]:
    return {"id": a.id, "kind": a.kind, "plant_id": a.plant_id, "leaf_id": a.leaf_id, "scan_id": a.scan_id,
            "status": a.status, "message": a.message, "evidence": a.evidence,
            "created_at": a.created_at.isoformat(),
            "acknowledged_at": a.acknowledged_at.isoformat() if a.acknowledged_at else None,
            "resolved_at": a.resolved_at.isoformat() if a.resolved_at else None}


@router.get("/alerts")
def list_alerts(
    p: Reader,
    status: Literal["open", "acknowledged", "resolved"] | None = None,
    plant_id: str | None = None,
    kind: AlertKind | None = None,
    limit: int = Query(200, ge=1, le=1000),
) -> dict[str, Any]:
    q = select(Alert).where(Alert.farm_id == p.farm.id).order_by(Alert.created_at.desc()).limit(limit)
    if status:
        q = q.where(Alert.status == status)
    if plant_id:
        q = q.where(Alert.plant_id == plant_id)
    if kind:
        q = q.where(Alert.kind == kind)
    return {"items": [alert_dict(a) for a in p.session.scalars(q)]}


def _get(p: Admin, alert_id: str) -> Alert:
    a = p.session.get(Alert, alert_id)
    if a is None or a.farm_id != p.farm.id:
        raise not_found("alert")
    return a


@router.post("/alerts/{alert_id}/ack", responses={404: {"description": "not found"}, 409: {"description": "resolved"}})
def ack_alert(alert_id: str, p: Admin) -> dict[str, Any]:
    """Acknowledge: a person has seen it. A new drop of the same leaf may raise a new alert."""
    a = _get(p, alert_id)
    if a.status == "resolved":
        raise ApiError(409, "alert is already resolved")
    if a.status == "open":
        a.status, a.acknowledged_at = "acknowledged", utcnow()
    return alert_dict(a)


@router.post("/alerts/{alert_id}/resolve", responses={404: {"description": "not found"}})
def resolve_alert(alert_id: str, p: Admin) -> dict[str, Any]:
    a = _get(p, alert_id)
    if a.status != "resolved":
        a.status, a.resolved_at = "resolved", utcnow()
    return alert_dict(a)


@router.get("/farm/alert-rules")
def get_rules(p: Reader) -> dict[str, Any]:
    """The farm's alert thresholds (defaults where not set)."""
    return AlertRules.from_dict(p.farm.alert_rules or {}).to_dict()


@router.put("/farm/alert-rules", responses={422: {"description": "invalid rules"}})
def put_rules(body: AlertRulesIn, p: Admin) -> dict[str, Any]:  # type: ignore[valid-type]
    """Replace the farm's alert thresholds (unknown keys or bad values give 422; missing keys: defaults)."""
    given = {k: v for k, v in body.model_dump().items() if v is not None}  # type: ignore[attr-defined]
    try:
        rules = AlertRules.from_dict(given)
    except (TypeError, ValueError, KeyError) as exc:
        raise ApiError(422, f"invalid alert rules: {exc}") from exc
    p.farm.alert_rules = rules.to_dict()
    return rules.to_dict()
