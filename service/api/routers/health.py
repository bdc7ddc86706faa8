from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from service.api.deps import app_state
from service.api.schemas import HealthOut, ReadyOut
from service.db.repositories import health

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthOut)
def healthz() -> dict[str, str]:
    """The process is up."""
    return {"status": "ok"}


@router.get("/readyz", response_model=ReadyOut,
            responses={503: {"description": "a dependency is unreachable", "model": ReadyOut}})  # fmt: skip
def readyz(request: Request) -> JSONResponse:
    """Database, storage and (when configured) the broker are reachable."""
    state = app_state(request)
    checks: dict[str, str] = {}
    try:
        health.ping(state.settings.resolved_database_url)
        checks["database"] = "ok"
    except Exception as exc:  # noqa: BLE001
        checks["database"] = f"error: {type(exc).__name__}"
    try:
        state.storage.check_writable()
        checks["storage"] = "ok"
    except Exception as exc:  # noqa: BLE001
        checks["storage"] = f"error: {type(exc).__name__}"
    if state.settings.broker_url:
        try:
            import redis

            redis.Redis.from_url(state.settings.broker_url, socket_timeout=2).ping()
            checks["broker"] = "ok"
        except Exception as exc:  # noqa: BLE001
            checks["broker"] = f"error: {type(exc).__name__}"
    else:
        checks["broker"] = "in-process"
    ok = all(v in ("ok", "in-process") for v in checks.values())
    return JSONResponse({"status": "ok" if ok else "unavailable", "checks": checks}, status_code=200 if ok else 503)
