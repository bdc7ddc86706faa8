"""Webhooks: a farm registers URLs; each new alert is POSTed there, signed (see usecases/webhooks.py)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response

from service.api.deps import Admin
from service.api.errors import ApiError, not_found
from service.api.schemas import DeliveryList, WebhookCreated, WebhookIn, WebhookList
from service.db.models import Webhook
from service.db.repositories import webhooks as webhooks_repo
from service.usecases import webhook_receivers
from service.usecases.webhooks import TargetNotAllowed

router = APIRouter(tags=["webhooks"])


@router.post("/webhooks", status_code=201, response_model=WebhookCreated,
             responses={422: {"description": "invalid or internal URL"}})  # fmt: skip
def create_webhook(body: WebhookIn, p: Admin) -> dict[str, Any]:
    """Register a receiver. The response carries the HMAC secret once; verify ``X-Leafgrow-Signature``.
    URLs on this host or on private networks are refused (422) unless LEAFGROW_WEBHOOK_ALLOW_PRIVATE."""
    try:
        return webhook_receivers.register(p.session, p.farm, body.url,
                                          allow_private=p.uow.state.settings.webhook_allow_private)
    except TargetNotAllowed as exc:
        raise ApiError(422, str(exc), field="url") from exc


@router.get("/webhooks", response_model=WebhookList)
def list_webhooks(p: Admin) -> dict[str, Any]:
    return {"items": webhook_receivers.listing(p.session, p.farm)}


def _get(p: Admin, webhook_id: str) -> Webhook:
    h = webhooks_repo.get(p.session, p.farm.id, webhook_id)
    if h is None:
        raise not_found("webhook")
    return h


@router.delete("/webhooks/{webhook_id}", status_code=204, responses={404: {"description": "not found"}})
def delete_webhook(webhook_id: str, p: Admin) -> Response:
    webhook_receivers.remove(p.session, _get(p, webhook_id))
    return Response(status_code=204)


@router.get("/webhooks/{webhook_id}/deliveries", response_model=DeliveryList,
            responses={404: {"description": "not found"}})  # fmt: skip
def deliveries(webhook_id: str, p: Admin) -> dict[str, Any]:
    """The delivery log: every alert sent to this receiver, attempts and the last answer."""
    return {"items": webhook_receivers.deliveries(p.session, _get(p, webhook_id))}
