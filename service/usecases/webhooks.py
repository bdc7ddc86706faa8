"""Webhook delivery: each alert is POSTed as JSON, signed with HMAC-SHA256 over the raw body.

Header ``X-Leafgrow-Signature: sha256=<hex>``; ``X-Leafgrow-Delivery`` carries the delivery id so a
receiver can drop duplicates (delivery is at-least-once). Failures are retried with backoff by the caller
(Celery ``webhooks`` queue or the in-process pool) up to ``MAX_ATTEMPTS``; every attempt is logged.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging

import httpx

from service.config import Settings
from service.db.base import utcnow
from service.db.models import Alert, Webhook, WebhookDelivery
from service.db.session import session_scope

log = logging.getLogger("leafgrow.webhooks")
MAX_ATTEMPTS = 6
TIMEOUT_S = 5.0


class DeliveryFailed(ConnectionError):
    """Transient: the receiver was unreachable, slow or answered 5xx/429. Retried with backoff."""


def sign(secret: str, body: bytes) -> str:
    return "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()


def alert_payload(alert: Alert) -> dict[str, object]:
    return {
        "id": alert.id, "kind": alert.kind, "plant_id": alert.plant_id, "leaf_id": alert.leaf_id,
        "scan_id": alert.scan_id, "status": alert.status, "message": alert.message, "evidence": alert.evidence,
        "created_at": alert.created_at.isoformat(),
    }


def deliver(delivery_id: str, *, settings: Settings) -> str:
    url_db = settings.resolved_database_url
    with session_scope(url_db) as s:
        d = s.get(WebhookDelivery, delivery_id)
        if d is None or d.status == "delivered":
            return "skipped"
        hook = s.get(Webhook, d.webhook_id)
        alert = s.get(Alert, d.alert_id)
        if hook is None or alert is None or not hook.active:
            d.status = "failed"
            d.last_error = "webhook or alert no longer exists"
            return "failed"
        if d.attempts >= MAX_ATTEMPTS:
            d.status = "failed"
            return "failed"
        d.attempts += 1
        body = json.dumps({"event": "alert", "alert": alert_payload(alert)}, sort_keys=True).encode()
        target, secret = hook.url, hook.secret
    headers = {"Content-Type": "application/json", "X-Leafgrow-Signature": sign(secret, body),
               "X-Leafgrow-Delivery": delivery_id, "User-Agent": "leafgrow-webhooks"}
    code: int | None = None
    error: str | None = None
    try:
        resp = httpx.post(target, content=body, headers=headers, timeout=TIMEOUT_S, follow_redirects=False)
        code = resp.status_code
        if not (200 <= code < 300):
            error = f"receiver answered HTTP {code}"
    except httpx.HTTPError as exc:
        error = f"{type(exc).__name__}: {exc}"[:500]
    with session_scope(url_db) as s:
        d = s.get(WebhookDelivery, delivery_id)
        if d is None:
            return "skipped"
        d.last_status_code = code
        d.last_error = error
        if error is None:
            d.status = "delivered"
            d.delivered_at = utcnow()
            return "delivered"
        permanent = code is not None and 400 <= code < 500 and code not in (408, 429)
        if permanent or d.attempts >= MAX_ATTEMPTS:
            d.status = "failed"
            log.warning("webhook delivery %s failed for good: %s", delivery_id, error)
            return "failed"
    raise DeliveryFailed(error)
