"""Webhook SSRF guard (issue #33): only global unicast receivers, one DNS resolution per attempt, the
request pinned to the checked address, no redirects.

The guard used to refuse ``is_private/is_loopback/...`` addresses only, so the shared address space
100.64.0.0/10 (``http://100.100.100.200/`` is a cloud metadata address) passed, and the host was resolved
again when the request was sent: a DNS answer that changed after the check (rebinding) reached an internal
address. DNS answers are faked by replacing ``socket.getaddrinfo`` for made-up host names only (every other
name and every IP literal goes to the real resolver); the receivers are real HTTP servers on loopback
addresses, reached through the explicit escape hatch ``webhook_allow_private`` where a test needs one.
"""

from __future__ import annotations

import ipaddress
import shutil
import socket
import ssl
import subprocess
import threading
from collections import Counter
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import pytest

from service.config import Settings
from service.usecases import webhooks
from service.usecases.webhooks import DeliveryFailed, Target, TargetNotAllowed, address_refusal, check_target
from tests.conftest import auth

HOST = "hooks.example.test"


class FakeDNS:
    """``socket.getaddrinfo`` answering made-up names: ``answers[name]`` is a list of answers (each a list of
    IPs), used in turn, the last one repeated. Counts the lookups of each made-up name."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.answers: dict[str, list[list[str]]] = {}
        self.calls: Counter[str] = Counter()
        real = socket.getaddrinfo

        def fake(host, port, *args, **kwargs):  # type: ignore[no-untyped-def]
            name = host.decode() if isinstance(host, bytes) else host
            if name not in self.answers:
                return real(host, port, *args, **kwargs)
            answers = self.answers[name]
            ips = answers[min(self.calls[name], len(answers) - 1)]
            self.calls[name] += 1
            out = []
            for ip in ips:
                if ipaddress.ip_address(ip).version == 6:
                    out.append(
                        (socket.AF_INET6, socket.SOCK_STREAM, socket.IPPROTO_TCP, "", (ip, port, 0, 0))
                    )
                else:
                    out.append((socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP, "", (ip, port)))
            return out

        monkeypatch.setattr(socket, "getaddrinfo", fake)


@pytest.fixture
def dns(monkeypatch: pytest.MonkeyPatch) -> FakeDNS:
    return FakeDNS(monkeypatch)


class Receiver:
    """A real HTTP server on ``address:port`` (port 0: any) answering every POST with ``status`` and
    ``headers``; records the request headers."""

    def __init__(self, address: str = "127.0.0.1", port: int = 0, status: int = 204,
                 headers: dict[str, str] | None = None, tls: ssl.SSLContext | None = None) -> None:  # fmt: skip
        self.requests: list[dict[str, str]] = []
        me = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802
                self.rfile.read(int(self.headers.get("content-length") or 0))
                me.requests.append({k.lower(): v for k, v in self.headers.items()})
                self.send_response(status)
                for k, v in (headers or {}).items():
                    self.send_header(k, v)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer((address, port), Handler)
        self.server.daemon_threads = True
        if tls is not None:
            self.server.socket = tls.wrap_socket(self.server.socket, server_side=True)
        self.port = int(self.server.server_address[1])
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05},
                                       daemon=True)  # fmt: skip
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receivers() -> Iterator[list[Receiver]]:
    made: list[Receiver] = []
    yield made
    for r in made:
        r.close()


def delivery_for(settings: Settings, url: str) -> str:
    """A farm, an alert, a webhook to ``url`` and its pending delivery; the delivery's id."""
    from service.db.models import Alert, Webhook, WebhookDelivery
    from service.db.session import session_scope
    from service.usecases.farms import create_farm

    with session_scope(settings.resolved_database_url) as s:
        farm, _ = create_farm(s, "SSRF farm")
        alert = Alert(farm_id=farm.id, kind="overdue_scan", dedupe_key="overdue:x", status="open",
                      message="no scan for 9 days", evidence={})  # fmt: skip
        hook = Webhook(farm_id=farm.id, url=url, secret="whsec-test")
        s.add_all([alert, hook])
        s.flush()
        d = WebhookDelivery(farm_id=farm.id, webhook_id=hook.id, alert_id=alert.id, status="pending")
        s.add(d)
        s.flush()
        return d.id


def delivery_row(settings: Settings, delivery_id: str):  # type: ignore[no-untyped-def]
    from service.db.models import WebhookDelivery
    from service.db.session import session_scope

    with session_scope(settings.resolved_database_url) as s:
        d = s.get(WebhookDelivery, delivery_id)
        assert d is not None
        s.expunge(d)
        return d


# --- the address rule --------------------------------------------------------------------------------

REFUSED = {
    "100.64.0.1": "shared address space",
    "100.100.100.200": "shared address space",
    "100.127.255.254": "shared address space",
    "169.254.169.254": "link-local",
    "127.0.0.1": "loopback",
    "127.0.0.2": "loopback",
    "10.0.0.7": "private",
    "172.16.5.4": "private",
    "192.168.1.1": "private",
    "0.0.0.0": "unspecified",
    "224.0.0.1": "multicast",
    "240.0.0.1": "",  # reserved (also in the stdlib's private list)
    "255.255.255.255": "",
    "192.0.2.10": "",  # documentation
    "198.18.0.1": "",  # benchmarking
    "::1": "loopback",
    "::": "unspecified",
    "fe80::1": "link-local",
    "fc00::1": "private",
    "fec0::1": "site-local",
    "ff02::1": "multicast",
    "2001:db8::1": "",  # documentation
    "::ffff:127.0.0.1": "loopback (127.0.0.1 inside",
    "::ffff:169.254.169.254": "link-local (169.254.169.254",
    "::ffff:100.100.100.200": "shared address space",
    "::ffff:10.0.0.1": "private (10.0.0.1",
    "2002:7f00:1::": "loopback (127.0.0.1 inside 2002:7f00:1::)",  # 6to4 of loopback
    "2002:c0a8:101::": "private (192.168.1.1",  # 6to4 of a private address
    "2002:a9fe:a9fe::": "link-local (169.254.169.254",
    "2001:0:4136:e378:8000:63bf:3fff:fdd2": "",  # Teredo
    "2001:0:4136:e378:8000:63bf:f5ff:fffe": "private (10.0.0.1",  # Teredo whose client is 10.0.0.1
    "64:ff9b::a9fe:a9fe": "link-local (169.254.169.254",  # NAT64 of the metadata address
    "::7f00:1": "",  # IPv4-compatible (deprecated)
}
ALLOWED = ["8.8.8.8", "93.184.216.34", "1.1.1.1", "2606:4700:4700::1111", "2a00:1450:4001:80b::200e",
           "2002:808:808::"]  # fmt: skip


@pytest.mark.parametrize("address", sorted(REFUSED))
def test_non_global_addresses_are_refused(address: str):
    why = address_refusal(ipaddress.ip_address(address))
    assert why is not None, address
    assert why.startswith(REFUSED[address]), (address, why)


@pytest.mark.parametrize("address", ALLOWED)
def test_global_unicast_addresses_are_allowed(address: str):
    assert address_refusal(ipaddress.ip_address(address)) is None


def test_check_target_resolves_once_and_checks_every_address(dns: FakeDNS):
    dns.answers["internal.example.test"] = [["10.1.2.3"]]
    dns.answers["mixed.example.test"] = [["93.184.216.34", "100.100.100.200"]]
    dns.answers["metadata6.example.test"] = [["93.184.216.34"], ["::ffff:169.254.169.254"]]
    dns.answers[HOST] = [["93.184.216.34", "2606:4700:4700::1111"], ["127.0.0.1"]]
    for url, why in (("http://internal.example.test/hook", "10.1.2.3: private"),
                     ("https://mixed.example.test/", "100.100.100.200: shared address space")):  # fmt: skip
        with pytest.raises(TargetNotAllowed, match=why):
            check_target(url, allow_private=False)
    t = check_target(f"https://{HOST.upper()}:8443/hook?x=1", allow_private=False)
    assert t == Target(url=f"https://{HOST.upper()}:8443/hook?x=1", scheme="https", host=HOST, port=8443,
                       address="93.184.216.34")  # fmt: skip
    assert dns.calls[HOST] == 1
    with pytest.raises(TargetNotAllowed, match="cannot resolve"):
        check_target("http://no-such-host.invalid/", allow_private=False)
    for bad in ("ftp://example.com/", "http:///path", "http://example.com:99999/", "file:///etc/passwd"):
        with pytest.raises(TargetNotAllowed):
            check_target(bad, allow_private=True)  # the escape hatch never allows these


def test_registration_refuses_internal_targets(client, farm_key, dns: FakeDNS):
    dns.answers["internal.example.test"] = [["192.168.7.7"]]
    dns.answers["public.example.test"] = [["93.184.216.34"]]
    internal = ["http://100.100.100.200/latest/meta-data/", "http://100.64.0.1/", "http://169.254.169.254/",
                "http://[::ffff:127.0.0.1]:8000/", "http://[::ffff:a9fe:a9fe]/", "http://[2002:7f00:1::]/",
                "http://[fe80::1]/", "http://internal.example.test/hook"]  # fmt: skip
    for url in internal:
        r = client.post("/api/v1/webhooks", json={"url": url}, headers=auth(farm_key))
        assert r.status_code == 422 and r.json().get("field") == "url", (url, r.status_code, r.text)
    r = client.post(
        "/api/v1/webhooks", json={"url": "https://public.example.test/hook"}, headers=auth(farm_key)
    )
    assert r.status_code == 201, r.text


# --- delivery ----------------------------------------------------------------------------------------


def test_delivery_refuses_a_host_that_now_resolves_to_a_private_address(settings, dns, receivers):
    local = Receiver("127.0.0.1")
    receivers.append(local)
    dns.answers[HOST] = [["127.0.0.1"]]
    did = delivery_for(settings, f"http://{HOST}:{local.port}/hook")
    assert webhooks.deliver(did, settings=settings) == "failed"
    d = delivery_row(settings, did)
    assert d.status == "failed" and "not a public address (127.0.0.1: loopback)" in d.last_error
    assert local.requests == []


def test_rebinding_after_the_check_is_not_followed(settings, dns, receivers, monkeypatch):
    """First answer public (passes the check), every later one loopback where a receiver listens: the
    request goes to the checked public address (unreachable here), never to the loopback receiver."""
    monkeypatch.setattr(webhooks, "TIMEOUT_S", 0.5)
    local = Receiver("127.0.0.1")
    receivers.append(local)
    dns.answers[HOST] = [["93.184.216.34"], ["127.0.0.1"]]
    did = delivery_for(settings, f"http://{HOST}:{local.port}/hook")
    with pytest.raises(DeliveryFailed):
        webhooks.deliver(did, settings=settings)  # the public address does not answer on this port
    assert local.requests == []
    assert dns.calls[HOST] == 1, "resolved once per attempt"


def test_rebinding_with_the_escape_hatch_connects_to_the_first_answer(settings, dns, receivers):
    """With local receivers allowed (tests only): the first answer is 127.0.0.1, every later one 127.0.0.2,
    each with a receiver on the same port. The request goes to the first, with the name as Host."""
    first = Receiver("127.0.0.1")
    receivers.append(first)
    second = Receiver("127.0.0.2", first.port)
    receivers.append(second)
    dns.answers[HOST] = [["127.0.0.1"], ["127.0.0.2"]]
    lab = settings.model_copy(update={"webhook_allow_private": True})
    did = delivery_for(lab, f"http://{HOST}:{first.port}/hook")
    assert webhooks.deliver(did, settings=lab) == "delivered"
    assert len(first.requests) == 1 and second.requests == []
    assert first.requests[0]["host"] == f"{HOST}:{first.port}"
    assert first.requests[0]["x-leafgrow-delivery"] == did
    assert dns.calls[HOST] == 1


def test_redirects_are_not_followed(settings, receivers):
    inner = Receiver("127.0.0.1")
    receivers.append(inner)
    outer = Receiver("127.0.0.1", status=302, headers={"Location": f"http://127.0.0.1:{inner.port}/internal"})
    receivers.append(outer)
    lab = settings.model_copy(update={"webhook_allow_private": True})
    did = delivery_for(lab, f"http://127.0.0.1:{outer.port}/hook")
    assert webhooks.deliver(did, settings=lab) == "failed"  # for good: the receiver would redirect again
    d = delivery_row(lab, did)
    assert d.attempts == 1 and d.last_status_code == 302 and "redirects are not followed" in d.last_error
    assert len(outer.requests) == 1 and inner.requests == []


def test_the_escape_hatch_is_off_by_default():
    assert Settings.model_fields["webhook_allow_private"].default is False


# --- https: the connection is pinned, the certificate is checked against the name -------------------


@pytest.fixture(scope="module")
def cert(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A self-signed certificate for HOST only (no IP address in it)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    d = tmp_path_factory.mktemp("tls")
    crt, key = d / "hooks.crt", d / "hooks.key"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj",
                    f"/CN={HOST}", "-addext", f"subjectAltName=DNS:{HOST}", "-keyout", str(key), "-out",
                    str(crt)], check=True, capture_output=True, timeout=60)  # fmt: skip
    return crt, key


def test_https_is_pinned_with_sni_and_certificate_check_against_the_name(cert, receivers):
    crt, key = cert
    server_ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    server_ctx.load_cert_chain(crt, key)
    seen_sni: list[str | None] = []
    server_ctx.sni_callback = lambda sock, name, ctx: seen_sni.append(name)  # type: ignore[assignment,misc]
    tls = Receiver("127.0.0.1", tls=server_ctx)
    receivers.append(tls)
    trust = ssl.create_default_context(cafile=str(crt))
    # the name does not resolve at all: the connection can only go to the pinned address
    target = Target(url=f"https://{HOST}:{tls.port}/hook", scheme="https", host=HOST, port=tls.port,
                    address="127.0.0.1")  # fmt: skip
    r = webhooks.post_pinned(target, b"{}", {"Content-Type": "application/json"}, timeout_s=5, verify=trust)
    assert r.status_code == 204
    assert seen_sni == [HOST] and tls.requests[0]["host"] == f"{HOST}:{tls.port}"
    # the same server under another name: the certificate does not match it, so no request is sent
    other = Target(url=f"https://other.example.test:{tls.port}/hook", scheme="https",
                   host="other.example.test", port=tls.port, address="127.0.0.1")  # fmt: skip
    with pytest.raises(httpx.ConnectError, match="certificate"):
        webhooks.post_pinned(other, b"{}", {}, timeout_s=5, verify=trust)
    assert len(tls.requests) == 1


def test_the_pinned_transport_refuses_other_hosts():
    target = Target(url="http://hooks.example.test/", scheme="http", host=HOST, port=80, address="127.0.0.1")
    with (
        httpx.Client(transport=webhooks.PinnedTransport(target), trust_env=False) as c,
        pytest.raises(httpx.ConnectError, match="not the checked webhook host"),
    ):
        c.post("http://elsewhere.example.test/", content=b"{}")
