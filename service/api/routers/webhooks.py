"""Webhooks: a farm registers URLs; each new alert is POSTed there, signed (see usecases/webhooks.py)."""

from __future__ import annotations

import secrets
from typing import Any

from fastapi import APIRouter, Response
from pydantic import BaseModel, ConfigDict, Field, field_validator
from sqlalchemy import select

from service.api.deps import Admin
from service.api.errors import ApiError, not_found
from service.db.models import Webhook, WebhookDelivery

router = APIRouter(tags=["webhooks"])


class WebhookIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    url: str = Field(max_length=2000, pattern=r"^https?://[^\s/?#]+[^\s]*$", json_schema_extra={"format": "uri"})

    @field_validator("url")
    @classmethod
    def _http(cls, v: str) -> str:
        from urllib.parse import urlparse

        u = urlparse(v)
        if u.scheme not in ("http", "https") or not u.netloc:
            raise ValueError("must be an http(s) URL")
        return v


def _out(h: Webhook, secret: bool = False) -> dict[str, Any]:
    d: dict[str, Any] = {"id": h.id, "url": h.url, "active": h.active, "created_at": h.created_at.isoformat()}
    if secret:
        d["secret"] = h.secret  # shown once, at creation
    return d


@router.post("/webhooks", status_code=201, responses={422: {"description": "invalid or internal URL"}})
def create_webhook(body: WebhookIn, p: Admin) -> dict[str, Any]:
    """Register a receiver. The response carries the HMAC secret once; verify ``X-Leafgrow-Signature``.
    URLs on this host or on private networks are refused (422) unless LEAFGROW_WEBHOOK_ALLOW_PRIVATE."""
    from service.usecases.webhooks import TargetNotAllowed, check_target

    try:
        check_target(body.url, allow_private=p.uow.state.settings.webhook_allow_private)
    except TargetNotAllowed as exc:
        raise ApiError(422, str(exc), field="url") from exc
    h = Webhook(farm_id=p.farm.id, url=body.url, secret=secrets.token_hex(32))
    p.session.add(h)
    p.session.flush()
    return _out(h, secret=True)


@router.get("/webhooks")
def list_webhooks(p: Admin) -> dict[str, Any]:
    return {"items": [_out(h) for h in p.session.scalars(select(Webhook).where(Webhook.farm_id == p.farm.id))]}


def _get(p: Admin, webhook_id: str) -> Webhook:
    h = p.session.get(Webhook, webhook_id)
    if h is None or h.farm_id != p.farm.id:
        raise not_found("webhook")
    return h


@router.delete("/webhooks/{webhook_id}", status_code=204, responses={404: {"description": "not found"}})
def delete_webhook(webhook_id: str, p: Admin) -> Response:
    p.session.delete(_get(p, webhook_id))
    return Response(status_code=204)


@router.get("/webhooks/{webhook_id}/deliveries", responses={404: {"description": "not found"}})
def deliveries(webhook_id: str, p: Admin) -> dict[str, Any]:
    """The delivery log: every alert sent to this receiver, attempts and the last answer."""
    h = _get(p, webhook_id)
    rows = p.session.scalars(select(WebhookDelivery).where(WebhookDelivery.webhook_id == h.id)
                             .order_by(WebhookDelivery.created_at.desc()).limit(500))
    return {"items": [{"id": d.id, "alert_id": d.alert_id, "status": d.status, "attempts": d.attempts,
                       "last_status_code": d.last_status_code, "last_error": d.last_error,
                       "created_at": d.created_at.isoformat(),
                       "delivered_at": d.delivered_at.isoformat() if d.delivered_at else None} for d in rows]}
