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


class TargetNotAllowed(ValueError):
    """The webhook URL points at this host or a private network (SSRF guard)."""


def check_target(url: str, *, allow_private: bool) -> None:
    """Refuse URLs whose host is (or resolves to) a loopback, private, link-local, multicast, reserved or
    unspecified address, unless ``allow_private``. Checked at registration and again at each delivery
    (DNS may change)."""
    import ipaddress
    import socket
    from urllib.parse import urlparse

    u = urlparse(url)
    if u.scheme not in ("http", "https") or not u.hostname:
        raise TargetNotAllowed("url: must be an http(s) URL with a host")
    if allow_private:
        return
    try:
        infos = socket.getaddrinfo(u.hostname, u.port or (443 if u.scheme == "https" else 80),
                                   proto=socket.IPPROTO_TCP)
    except (socket.gaierror, UnicodeError) as exc:
        raise TargetNotAllowed(f"url: cannot resolve host {u.hostname!r}") from exc
    for info in infos:
        ip = ipaddress.ip_address(info[4][0].split("%")[0])
        if (ip.is_private or ip.is_loopback or ip.is_link_local or ip.is_multicast or ip.is_reserved
                or ip.is_unspecified):
            raise TargetNotAllowed(f"url: host {u.hostname!r} is a local or private address ({ip})")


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
        try:
            check_target(hook.url, allow_private=settings.webhook_allow_private)
        except TargetNotAllowed as exc:
            d.status, d.last_error = "failed", str(exc)
            return "failed"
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
