"""Request body limits, enforced before anything reads or parses a body (a pure ASGI middleware).

Every request body is limited. Upload routes (the routes whose documented request body is
``multipart/form-data``) may carry what their files add up to (each file is limited on its own to
``max_upload_mb`` while it streams, in usecases/multipart.py); every other route gets
``max_json_bytes`` (1 MiB by default). A ``Content-Length`` over the limit is answered 413 at once, before
the application runs (no authentication, no database, nothing read); a body without one (chunked) is
counted while it streams and cut with 413 when it passes the limit. FastAPI reads and parses a JSON body
before it resolves the dependencies, authentication included: without this limit anyone could make the
API buffer a body of any size.
"""

from __future__ import annotations

import json
import re
from typing import Any

from fastapi import FastAPI, HTTPException

from service.config import Settings

PART_OVERHEAD = 64 * 1024  # a multipart part's headers (the parser allows 8 of ~4 KiB) and its boundary


class BodyTooLarge(HTTPException):
    """413. An HTTPException, so that FastAPI's body reading passes it on (anything else it turns into a
    400) and the API's error handler answers it."""

    def __init__(self, limit_bytes: int) -> None:
        super().__init__(
            413, f"request body: larger than the limit of {describe(limit_bytes)} for this route"
        )
        self.limit_bytes = limit_bytes


def describe(n_bytes: int) -> str:
    if n_bytes >= 1024 * 1024:
        return f"{n_bytes / 1048576:.3g} MiB"
    return f"{n_bytes / 1024:.3g} KiB" if n_bytes >= 1024 else f"{n_bytes} bytes"


def upload_routes(app: FastAPI) -> list[tuple[str, re.Pattern[str]]]:
    """(method, path pattern) of the operations whose OpenAPI request body is multipart/form-data: the scan
    uploads. Read from the API's own document, so a moved or added upload route is found too."""
    out = []
    for path, operations in (app.openapi().get("paths") or {}).items():
        for method, op in operations.items():
            content = ((op.get("requestBody") or {}).get("content") or {}) if isinstance(op, dict) else {}
            if "multipart/form-data" in content:
                parts = (
                    "[^/]+" if p.startswith("{") and p.endswith("}") else re.escape(p)
                    for p in path.split("/")
                )
                out.append((method.upper(), re.compile("/".join(parts))))
    return out


def upload_body_limit(settings: Settings) -> int:
    """The most an upload's body may hold: every file field at its limit and every text field at its limit,
    each with its part headers."""
    from service.usecases.ingest_scan import FILE_FIELDS
    from service.usecases.multipart import MAX_TEXT_FIELD_BYTES, MAX_TEXT_FIELDS

    files = len(FILE_FIELDS) * (settings.max_upload_bytes + PART_OVERHEAD)
    return files + MAX_TEXT_FIELDS * (MAX_TEXT_FIELD_BYTES + PART_OVERHEAD) + PART_OVERHEAD


class BodyLimitMiddleware:
    def __init__(self, app: Any, *, json_limit: int, upload_limit: int) -> None:
        self.app = app
        self.json_limit = json_limit
        self.upload_limit = upload_limit
        self._uploads: list[tuple[str, re.Pattern[str]]] | None = None  # found at the first request

    def limit_for(self, scope: dict[str, Any]) -> int:
        if self._uploads is None:  # the routes are all there once requests come
            self._uploads = upload_routes(scope["app"])
        method, path, root = scope.get("method", ""), scope.get("path", ""), scope.get("root_path", "")
        path = path[len(root) :] if root and path.startswith(root) else path
        if any(m == method and rx.fullmatch(path) for m, rx in self._uploads):
            return self.upload_limit
        return self.json_limit

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope)
        declared = _content_length(scope)
        if declared is not None and declared > limit:
            await _reject(send, BodyTooLarge(limit))
            return
        received = 0
        started = tripped = False

        async def limited_receive() -> dict[str, Any]:
            nonlocal received, tripped
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    tripped = True
                    raise BodyTooLarge(limit)
            return message  # type: ignore[no-any-return]

        async def watched_send(message: dict[str, Any]) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                if tripped:  # the rest of the body is never read: close, or the server drains it all
                    message = dict(message, headers=[*message.get("headers", []), (b"connection", b"close")])
            await send(message)

        try:
            await self.app(scope, limited_receive, watched_send)
        except BodyTooLarge as exc:  # read outside a route's error handling (e.g. by another middleware)
            if started:
                raise
            await _reject(send, exc)


def _content_length(scope: dict[str, Any]) -> int | None:
    for k, v in scope.get("headers", ()):
        if k == b"content-length":
            try:
                return int(v)
            except ValueError:
                return None  # the server refuses a malformed length; the streamed count still applies
    return None


async def _reject(send: Any, exc: BodyTooLarge) -> None:
    body = json.dumps({"detail": exc.detail}).encode()
    await send({"type": "http.response.start", "status": 413, "headers": [
        (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
    ]})  # fmt: skip
    await send({"type": "http.response.body", "body": body})


def install_body_limits(app: FastAPI, settings: Settings) -> None:
    """Limit every request body (see the module docstring)."""
    app.add_middleware(
        BodyLimitMiddleware, json_limit=settings.max_json_bytes, upload_limit=upload_body_limit(settings)
    )
