"""Queries on webhooks: a farm's receivers and a receiver's delivery log."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.db.models import Webhook, WebhookDelivery


def get(s: Session, farm_id: str, webhook_id: str) -> Webhook | None:
    """The webhook, or None when there is none of that id in the farm."""
    h = s.get(Webhook, webhook_id)
    return h if h is not None and h.farm_id == farm_id else None


def of_farm(s: Session, farm_id: str) -> list[Webhook]:
    return list(s.scalars(select(Webhook).where(Webhook.farm_id == farm_id)))


def active(s: Session, farm_id: str) -> list[Webhook]:
    return list(s.scalars(select(Webhook).where(Webhook.farm_id == farm_id, Webhook.active.is_(True))))


def add(s: Session, hook: Webhook) -> Webhook:
    s.add(hook)
    s.flush()
    return hook


def add_delivery(s: Session, *, farm_id: str, webhook_id: str, alert_id: str) -> WebhookDelivery:
    """A pending delivery of an alert to a receiver (flushed: it has its id, for the job that sends it)."""
    d = WebhookDelivery(farm_id=farm_id, webhook_id=webhook_id, alert_id=alert_id)
    s.add(d)
    s.flush()
    return d


def deliveries(s: Session, webhook_id: str, limit: int = 500) -> list[WebhookDelivery]:
    """The receiver's deliveries, newest first."""
    return list(s.scalars(select(WebhookDelivery).where(WebhookDelivery.webhook_id == webhook_id)
                          .order_by(WebhookDelivery.created_at.desc()).limit(limit)))  # fmt: skip
