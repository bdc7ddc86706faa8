"""Error responses: every client error is ``{"detail": "<what is wrong>", "field": ...}`` with a 4xx."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DBAPIError
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.adapters.storage import StorageError, TooLarge
from service.usecases.ingest_scan import UploadError
from service.usecases.multipart import MultipartError

log = logging.getLogger("leafgrow.api")


class ApiError(Exception):
    def __init__(self, status: int, detail: str, *, field: str | None = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.field = field
        self.headers = headers


def not_found(what: str) -> ApiError:
    return ApiError(404, f"{what} not found")


def _body(detail: str, field: str | None = None) -> dict[str, object]:
    return {"detail": detail, "field": field} if field else {"detail": detail}


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse(_body(exc.detail, exc.field), status_code=exc.status, headers=exc.headers)

    @app.exception_handler(UploadError)
    async def _upload_error(_: Request, exc: UploadError) -> JSONResponse:
        return JSONResponse(_body(str(exc), exc.field), status_code=exc.status)

    @app.exception_handler(MultipartError)
    async def _multipart_error(_: Request, exc: MultipartError) -> JSONResponse:
        return JSONResponse(_body(str(exc)), status_code=422)

    @app.exception_handler(TooLarge)
    async def _too_large(_: Request, exc: TooLarge) -> JSONResponse:
        return JSONResponse(_body(str(exc), exc.field), status_code=413)

    @app.exception_handler(StorageError)
    async def _storage(_: Request, exc: StorageError) -> JSONResponse:
        log.error("storage error: %s", exc)
        return JSONResponse(_body("storage unavailable, try again later"), status_code=503,
                            headers={"Retry-After": "30"})

    @app.exception_handler(DBAPIError)
    async def _database(_: Request, exc: DBAPIError) -> JSONResponse:
        log.error("database error: %s", type(exc.orig).__name__ if exc.orig is not None else exc)
        return JSONResponse(_body("database unavailable, try again later"), status_code=503,
                            headers={"Retry-After": "30"})

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        parts = []
        for err in errors[:5]:
            loc = ".".join(str(x) for x in err.get("loc", ()) if x not in ("body", "query", "path"))
            parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
        return JSONResponse({"detail": "; ".join(parts) or "invalid request", "errors": _jsonable(errors)},
                            status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400:  # FastAPI: "There was an error parsing the body"
            return JSONResponse(_body(f"request body: cannot be parsed ({exc.detail})"), status_code=422)
        return JSONResponse(_body(str(exc.detail)), status_code=exc.status_code, headers=exc.headers)


ERROR_SCHEMA = {
    "title": "Error",
    "type": "object",
    "properties": {
        "detail": {"type": "string", "description": "what is wrong, naming the field"},
        "field": {"type": "string"},
        "errors": {"type": "array", "items": {"type": "object"}},
    },
    "required": ["detail"],
}


def document_errors(app: FastAPI) -> None:
    """Our 422 answers are ``{"detail": str, "field"?, "errors"?}``: say so in the OpenAPI document."""
    from fastapi.openapi.utils import get_openapi

    def openapi() -> dict:  # type: ignore[type-arg]
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, summary=app.summary, routes=app.routes)
            comps = schema.setdefault("components", {}).setdefault("schemas", {})
            comps["HTTPValidationError"] = ERROR_SCHEMA
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _jsonable(errors: list) -> list:  # type: ignore[type-arg]
    out = []
    for e in errors:
        out.append({k: (v if isinstance(v, str | int | float | list | tuple | None) else str(v))
                    for k, v in e.items() if k in ("loc", "msg", "type")})
    return out
