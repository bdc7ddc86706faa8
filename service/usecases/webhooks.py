"""Webhook delivery: each alert is POSTed as JSON, signed with HMAC-SHA256 over the raw body.

Header ``X-Leafgrow-Signature: sha256=<hex>``; ``X-Leafgrow-Delivery`` carries the delivery id so a
receiver can drop duplicates (delivery is at-least-once). Failures are retried with backoff by the caller
(Celery ``webhooks`` queue or the in-process pool) up to ``MAX_ATTEMPTS``; every attempt is logged.

SSRF guard: a receiver must be a global unicast address (:func:`address_refusal`). Each attempt resolves
the host once, checks every address, and connects to the first of them (:class:`PinnedTransport`), so DNS
rebinding between the check and the request cannot reach an internal address; redirects are not followed
(a 3xx fails the delivery for good).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
import logging
import socket
import ssl
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlparse

import httpx

from service.config import Settings
from service.core.alerts import evidence_severity
from service.db.base import utcnow
from service.db.models import Alert, Webhook, WebhookDelivery
from service.db.session import session_scope

log = logging.getLogger("leafgrow.webhooks")
MAX_ATTEMPTS = 6
TIMEOUT_S = 5.0


class TargetNotAllowed(ValueError):
    """The webhook URL points at this host or a non-public network (SSRF guard)."""


IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address
SHARED_ADDRESS_SPACE = ipaddress.ip_network("100.64.0.0/10")  # carrier-grade NAT; cloud metadata lives here
NAT64 = ipaddress.ip_network("64:ff9b::/96")


def _embedded_ipv4(ip: ipaddress.IPv6Address) -> list[ipaddress.IPv4Address]:
    """The IPv4 addresses an IPv6 address carries: IPv4-mapped, 6to4, Teredo (server and client), NAT64."""
    out = [a for a in (ip.ipv4_mapped, ip.sixtofour) if a is not None]
    if ip.teredo is not None:
        out.extend(ip.teredo)
    if ip in NAT64:
        out.append(ipaddress.IPv4Address(int(ip) & 0xFFFFFFFF))
    return out


def address_refusal(ip: IPAddress) -> str | None:
    """Why a webhook may not be sent to ``ip`` (None: a global unicast address, allowed). Refused: loopback,
    private, shared (100.64.0.0/10), link-local, multicast, reserved, unspecified, site-local, anything not
    ``is_global``, and IPv6 addresses that embed such an IPv4 address (IPv4-mapped, 6to4, Teredo, NAT64)."""
    if isinstance(ip, ipaddress.IPv6Address):
        for v4 in _embedded_ipv4(ip):
            why = address_refusal(v4)
            if why is not None:
                return f"{why} ({v4} inside {ip})"
    checks = (
        ("unspecified", ip.is_unspecified),
        ("loopback", ip.is_loopback),
        ("link-local", ip.is_link_local),
        ("multicast", ip.is_multicast),
        ("shared address space 100.64.0.0/10", ip.version == 4 and ip in SHARED_ADDRESS_SPACE),
        ("private", ip.is_private),
        ("reserved", ip.is_reserved),
        ("site-local", isinstance(ip, ipaddress.IPv6Address) and ip.is_site_local),
        ("not a global unicast address", not ip.is_global),
    )
    return next((name for name, hit in checks if hit), None)


@dataclass(frozen=True)
class Target:
    """A checked webhook URL and the one address its request connects to."""

    url: str
    scheme: str  # http | https
    host: str  # as in the URL, lower case, IPv6 without brackets
    port: int
    address: str  # the IP the request connects to (resolved once, checked)


def check_target(url: str, *, allow_private: bool) -> Target:
    """Resolve the URL's host once and check every address it resolves to; the first one is the address to
    connect to (:class:`PinnedTransport`), so a DNS answer that changes after the check (rebinding) is never
    used. Raises TargetNotAllowed for a URL that is not http(s), a host that does not resolve, or any
    address that is not global unicast (see :func:`address_refusal`) unless ``allow_private`` (the setting
    ``webhook_allow_private``, off by default: tests and lab set-ups with local receivers)."""
    u = urlparse(url)
    if u.scheme not in ("http", "https") or not u.hostname:
        raise TargetNotAllowed("url: must be an http(s) URL with a host")
    host = u.hostname
    try:
        port = u.port or (443 if u.scheme == "https" else 80)
    except ValueError as exc:
        raise TargetNotAllowed("url: invalid port") from exc
    try:
        addresses: list[IPAddress] = [ipaddress.ip_address(host)]  # a literal: no lookup
    except ValueError:
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, proto=socket.IPPROTO_TCP)
        except (OSError, UnicodeError) as exc:
            raise TargetNotAllowed(f"url: cannot resolve host {host!r}") from exc
        addresses = list(dict.fromkeys(ipaddress.ip_address(str(i[4][0]).split("%")[0]) for i in infos
                                       if i[0] in (socket.AF_INET, socket.AF_INET6)))  # fmt: skip
    if not addresses:
        raise TargetNotAllowed(f"url: host {host!r} has no IP address")
    if not allow_private:
        for ip in addresses:
            why = address_refusal(ip)
            if why is not None:
                raise TargetNotAllowed(f"url: host {host!r} is not a public address ({ip}: {why})")
    return Target(url=url, scheme=u.scheme, host=host, port=port, address=str(addresses[0]))


class PinnedTransport(httpx.HTTPTransport):
    """An httpx transport that connects only to ``target.address``: the URL keeps the host name, so the
    Host header is the name, and for https the TLS server name (SNI) and the certificate check are against
    the name too (httpcore's ``sni_hostname`` extension). A request for any other host is refused. No
    proxies from the environment (they would make the connection elsewhere)."""

    def __init__(self, target: Target, **kwargs: Any) -> None:
        super().__init__(trust_env=False, **kwargs)
        self.target = target

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        url, t = request.url, self.target
        if (url.scheme, url.host.lower(), url.port or (443 if url.scheme == "https" else 80)) != (
            t.scheme, t.host, t.port,
        ):  # fmt: skip
            raise httpx.ConnectError(f"refused: {url.host} is not the checked webhook host", request=request)
        # httpx set the Host header from the URL when the request was built: only the socket address changes
        request.url = url.copy_with(host=t.address)
        if url.scheme == "https":
            request.extensions = {**request.extensions, "sni_hostname": t.host}
        return super().handle_request(request)


def post_pinned(target: Target, body: bytes, headers: dict[str, str], *, timeout_s: float,
                verify: ssl.SSLContext | bool = True) -> httpx.Response:  # fmt: skip
    """POST ``body`` to the checked target over a connection to its pinned address; redirects are not
    followed (a 3xx is the answer)."""
    transport = PinnedTransport(target, verify=verify)
    with httpx.Client(transport=transport, timeout=timeout_s, follow_redirects=False, trust_env=False) as c:
        return c.post(target.url, content=body, headers=headers)


class DeliveryFailed(ConnectionError):
    """Transient: the receiver was unreachable, slow or answered 5xx/429. Retried with backoff."""


def sign(secret: str, body: bytes) -> str:
    return "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()


def alert_payload(alert: Alert) -> dict[str, object]:
    return {
        "id": alert.id, "kind": alert.kind, "plant_id": alert.plant_id, "leaf_id": alert.leaf_id,
        "scan_id": alert.scan_id, "status": alert.status, "severity": evidence_severity(alert.evidence), "message": alert.message,
        "evidence": alert.evidence,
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
            target = check_target(hook.url, allow_private=settings.webhook_allow_private)
        except TargetNotAllowed as exc:
            d.status, d.last_error = "failed", str(exc)
            return "failed"
        body = json.dumps({"event": "alert", "alert": alert_payload(alert)}, sort_keys=True).encode()
        secret = hook.secret
    headers = {"Content-Type": "application/json", "X-Leafgrow-Signature": sign(secret, body),
               "X-Leafgrow-Delivery": delivery_id, "User-Agent": "leafgrow-webhooks"}
    code: int | None = None
    error: str | None = None
    try:
        resp = post_pinned(target, body, headers, timeout_s=TIMEOUT_S)
        code = resp.status_code
        if not (200 <= code < 300):
            error = f"receiver answered HTTP {code}" + (" (redirects are not followed)" if 300 <= code < 400 else "")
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
        permanent = code is not None and 300 <= code < 500 and code not in (408, 429)  # a redirect too
        if permanent or d.attempts >= MAX_ATTEMPTS:
            d.status = "failed"
            log.warning("webhook delivery %s failed for good: %s", delivery_id, error)
            return "failed"
    raise DeliveryFailed(error)
