"""A farm's webhook receivers: register one (its URL checked against the SSRF rules of
:mod:`service.usecases.webhooks`), list, remove, and read a receiver's delivery log."""

from __future__ import annotations

import secrets
from typing import Any

from sqlalchemy.orm import Session

from service.db.models import Farm, Webhook, WebhookDelivery
from service.db.repositories import webhooks as webhooks_repo
from service.usecases.webhooks import check_target


def webhook_dict(h: Webhook, *, secret: bool = False) -> dict[str, Any]:
    """A receiver as the API shows it; ``secret`` only at creation (:class:`service.api.schemas.WebhookCreated`)."""
    d: dict[str, Any] = {"id": h.id, "url": h.url, "active": h.active, "created_at": h.created_at.isoformat()}
    if secret:
        d["secret"] = h.secret
    return d


def register(s: Session, farm: Farm, url: str, *, allow_private: bool) -> dict[str, Any]:
    """A new receiver with a fresh HMAC secret (returned once). Raises
    :class:`service.usecases.webhooks.TargetNotAllowed` for a URL on this host or a private network, unless
    ``allow_private``."""
    check_target(url, allow_private=allow_private)
    h = webhooks_repo.add(s, Webhook(farm_id=farm.id, url=url, secret=secrets.token_hex(32)))
    return webhook_dict(h, secret=True)


def listing(s: Session, farm: Farm) -> list[dict[str, Any]]:
    return [webhook_dict(h) for h in webhooks_repo.of_farm(s, farm.id)]


def remove(s: Session, hook: Webhook) -> None:
    s.delete(hook)


def _delivery(d: WebhookDelivery) -> dict[str, Any]:
    return {"id": d.id, "alert_id": d.alert_id, "status": d.status, "attempts": d.attempts,
            "last_status_code": d.last_status_code, "last_error": d.last_error,
            "created_at": d.created_at.isoformat(),
            "delivered_at": d.delivered_at.isoformat() if d.delivered_at else None}  # fmt: skip


def deliveries(s: Session, hook: Webhook) -> list[dict[str, Any]]:
    """The delivery log: every alert sent to this receiver (newest first, at most 500), attempts and the
    last answer."""
    return [_delivery(d) for d in webhooks_repo.deliveries(s, hook.id)]
