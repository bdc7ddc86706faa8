"""Farms and API keys. Keys are shown once and stored as a SHA-256 hash (they are 256-bit random tokens,
so a fast hash is safe; a leaked database reveals no usable key)."""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.db.base import utcnow
from service.db.models import KEY_SCOPES, ApiKey, Farm

KEY_PREFIX = "lg_"


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class IssuedKey:
    key: str  # shown once, never stored
    key_id: str
    farm_id: str
    scopes: tuple[str, ...]


def parse_scopes(scopes: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    items = [s.strip() for s in (scopes.split(",") if isinstance(scopes, str) else scopes) if s.strip()]
    bad = [s for s in items if s not in KEY_SCOPES]
    if bad or not items:
        raise ValueError(f"invalid scope(s) {bad or items}; choose from {', '.join(KEY_SCOPES)}")
    return tuple(dict.fromkeys(items))


def issue_key(session: Session, farm: Farm, *, name: str = "", scopes: str = "admin") -> IssuedKey:
    scope_t = parse_scopes(scopes)
    token = secrets.token_urlsafe(32)
    key = f"{KEY_PREFIX}{token}"
    row = ApiKey(farm_id=farm.id, name=name, prefix=key[:10], key_hash=hash_key(key), scopes=",".join(scope_t))
    session.add(row)
    session.flush()
    return IssuedKey(key=key, key_id=row.id, farm_id=farm.id, scopes=scope_t)


def create_farm(session: Session, name: str, *, auto_create_plants: bool = True) -> tuple[Farm, IssuedKey]:
    name = name.strip()
    if not name:
        raise ValueError("farm name must not be empty")
    farm = Farm(name=name, auto_create_plants=auto_create_plants, alert_rules={})
    session.add(farm)
    session.flush()
    return farm, issue_key(session, farm, name="initial admin key", scopes="admin")


def authenticate(session: Session, key: str) -> ApiKey | None:
    if not key.startswith(KEY_PREFIX):
        return None
    row = session.scalar(select(ApiKey).where(ApiKey.key_hash == hash_key(key)))
    if row is None or row.revoked_at is not None:
        return None
    now = utcnow()
    if row.last_used_at is None or (now - row.last_used_at).total_seconds() > 60:
        row.last_used_at = now
    return row
