"""Request dependencies: the unit of work (session + jobs), authentication and scopes."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from service.adapters.storage import Storage
from service.api.errors import ApiError
from service.api.ratelimit import MemoryRateLimiter, RateLimiter
from service.config import Settings
from service.db.models import ApiKey, Farm
from service.db.session import get_session_factory
from service.usecases.farms import authenticate
from service.usecases.jobs import Dispatcher, JobBuffer


@dataclass
class AppState:
    settings: Settings
    storage: Storage
    dispatcher: Dispatcher
    rate_limiter: RateLimiter = field(default_factory=MemoryRateLimiter)


def app_state(request: Request) -> AppState:
    return request.app.state.leafgrow  # type: ignore[no-any-return]


@dataclass
class UnitOfWork:
    session: Session
    jobs: JobBuffer
    state: AppState


def unit_of_work(request: Request) -> Iterator[UnitOfWork]:
    """Commit when the endpoint returns (before the response is sent), then send the queued jobs."""
    state = app_state(request)
    session = get_session_factory(state.settings.resolved_database_url)()
    uow = UnitOfWork(session=session, jobs=JobBuffer(), state=state)
    try:
        yield uow
        session.commit()
    except BaseException:
        session.rollback()
        uow.jobs.clear()
        for prefix in session.info.get("on_rollback_delete", []):
            state.storage.delete_prefix(prefix)
        raise
    finally:
        session.close()
    for prefix in session.info.get("after_commit_delete", []):
        state.storage.delete_prefix(prefix)
    uow.jobs.flush(state.dispatcher)


UoW = Annotated[UnitOfWork, Depends(unit_of_work, scope="function")]


@dataclass
class Principal:
    key: ApiKey
    farm: Farm
    uow: UnitOfWork

    @property
    def session(self) -> Session:
        return self.uow.session

    @property
    def scopes(self) -> set[str]:
        return set(self.key.scopes.split(","))


def _principal(request: Request, uow: UoW) -> Principal:
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise ApiError(401, "missing API key: send 'Authorization: Bearer <key>'")
    key = authenticate(uow.session, token.strip())
    if key is None:
        raise ApiError(401, "invalid or revoked API key")
    farm = uow.session.get(Farm, key.farm_id)
    if farm is None:
        raise ApiError(401, "invalid or revoked API key")
    # Authentication is a transaction of its own (it may write the key's last_used_at): committing it gives
    # the connection back to the pool and releases the lock on the key's row (PostgreSQL) or the database
    # (SQLite) before an upload's body streams, which may take minutes; the endpoint's first query opens the
    # unit of work's transaction. The key and the farm stay loaded (the session factory does not expire
    # objects on commit).
    uow.session.commit()
    request.state.farm_id = farm.id
    return Principal(key=key, farm=farm, uow=uow)


def require(*scopes: str):  # type: ignore[no-untyped-def]
    """``read`` for GETs, ``upload`` for scan uploads, ``admin`` for everything. admin implies all."""

    def dep(p: Annotated[Principal, Depends(_principal)]) -> Principal:
        have = p.scopes
        if "admin" in have or have & set(scopes):
            return p
        raise ApiError(
            403, f"this API key lacks the '{' or '.join(scopes)}' scope (it has: {', '.join(sorted(have))})"
        )

    return dep


Reader = Annotated[Principal, Depends(require("read"))]
Uploader = Annotated[Principal, Depends(require("upload"))]
ReaderOrUploader = Annotated[Principal, Depends(require("read", "upload"))]
Admin = Annotated[Principal, Depends(require("admin"))]
