"""Alerts (list, acknowledge, resolve) and the farm's alert thresholds."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, Query

from service.api.deps import Admin, Reader
from service.api.errors import ApiError, not_found
from service.api.schemas import AlertList, AlertOut, AlertRulesIn, AlertRulesOut
from service.core.alerts import AlertKind
from service.db.models import Alert
from service.db.repositories import alerts as alerts_repo
from service.usecases import alerts
from service.usecases.alerts import AlreadyResolved

router = APIRouter(tags=["alerts"])


@router.get("/alerts", response_model=AlertList)
def list_alerts(
    p: Reader,
    status: Literal["open", "acknowledged", "resolved"] | None = None,
    plant_id: str | None = None,
    kind: AlertKind | None = None,
    limit: int = Query(200, ge=1, le=1000),
) -> dict[str, Any]:
    return {"items": alerts.listing(p.session, p.farm, status=status, plant_id=plant_id, kind=kind, limit=limit)}


def _get(p: Admin, alert_id: str) -> Alert:
    a = alerts_repo.get(p.session, p.farm.id, alert_id)
    if a is None:
        raise not_found("alert")
    return a


@router.post("/alerts/{alert_id}/ack", response_model=AlertOut,
             responses={404: {"description": "not found"}, 409: {"description": "resolved"}})  # fmt: skip
def ack_alert(alert_id: str, p: Admin) -> dict[str, Any]:
    """Acknowledge: a person has seen it. A new drop of the same leaf may raise a new alert."""
    try:
        return alerts.acknowledge(_get(p, alert_id))
    except AlreadyResolved as exc:
        raise ApiError(409, str(exc)) from exc


@router.post("/alerts/{alert_id}/resolve", response_model=AlertOut, responses={404: {"description": "not found"}})
def resolve_alert(alert_id: str, p: Admin) -> dict[str, Any]:
    return alerts.resolve(_get(p, alert_id))


@router.get("/farm/alert-rules", response_model=AlertRulesOut)
def get_rules(p: Reader) -> dict[str, Any]:
    """The farm's alert thresholds (defaults where not set)."""
    return alerts.rules(p.farm)


@router.put("/farm/alert-rules", response_model=AlertRulesOut, responses={422: {"description": "invalid rules"}})
def put_rules(body: AlertRulesIn, p: Admin) -> dict[str, Any]:  # type: ignore[valid-type]
    """Replace the farm's alert thresholds (unknown keys or bad values give 422; missing keys: defaults)."""
    given = {k: v for k, v in body.model_dump().items() if v is not None}  # type: ignore[attr-defined]
    try:
        return alerts.set_rules(p.farm, given)
    except (TypeError, ValueError, KeyError) as exc:
        raise ApiError(422, f"invalid alert rules: {exc}") from exc
