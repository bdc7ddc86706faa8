"""Shared fixtures: databases (SQLite always, PostgreSQL when LEAFGROW_TEST_POSTGRES_URL is set), the app,
a farm with an API key, and simulated scan files.

With CI=true a missing PostgreSQL or Redis server fails the tests that need it instead of skipping them.
"""

from __future__ import annotations

import os
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.config import Settings

ROOT = Path(__file__).resolve().parents[1]
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
PG_URL = os.environ.get("LEAFGROW_TEST_POSTGRES_URL")
REDIS_URL = os.environ.get("LEAFGROW_TEST_REDIS_URL")
SHARED_DATA = Path(os.environ.get("LEAFGROW_SHARED_DATA", ROOT.parent / "shared" / "data" / "real"))


def need_server(kind: str, url: str | None) -> str:
    if url:
        return url
    msg = f"{kind} not configured (set LEAFGROW_TEST_{kind.upper()}_URL; `make test` does)"
    if IN_CI:
        pytest.fail(msg)
    pytest.skip(msg)


@pytest.fixture(scope="session")
def pg_template() -> Iterator[str]:
    """A PostgreSQL database migrated to head, used as a template for each test's fresh database."""
    url = need_server("postgres", PG_URL)
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    from service.db.migrate import upgrade

    admin = create_engine(url, isolation_level="AUTOCOMMIT")
    name = f"lg_tpl_{uuid.uuid4().hex[:8]}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    tpl_url = make_url(url).set(database=name).render_as_string(hide_password=False)
    upgrade(tpl_url)
    from service.db.session import dispose_engines

    dispose_engines()
    yield name
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


def fresh_pg_database(template: str) -> str:
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    assert PG_URL
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    name = f"lg_t_{uuid.uuid4().hex[:10]}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}" TEMPLATE "{template}"'))
    admin.dispose()
    return make_url(PG_URL).set(database=name).render_as_string(hide_password=False)


def drop_pg_database(url: str) -> None:
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    from service.db.session import dispose_engines

    dispose_engines()
    assert PG_URL
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{make_url(url).database}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A migrated, empty database on each backend."""
    if request.param == "sqlite":
        from service.db.migrate import upgrade

        url = f"sqlite:///{tmp_path / 'leafgrow.db'}"
        upgrade(url)
        yield url
        from service.db.session import dispose_engines

        dispose_engines()
    else:
        template = request.getfixturevalue("pg_template")
        url = fresh_pg_database(template)
        yield url
        drop_pg_database(url)


@pytest.fixture
def settings(db_url: str, tmp_path: Path) -> Settings:
    return Settings(data_dir=tmp_path / "data", database_url=db_url, storage_dir=tmp_path / "scans",
                    upload_rate_per_minute=1000)


@pytest.fixture
def client(settings: Settings) -> Iterator[object]:
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    with TestClient(create_app(settings)) as c:
        yield c


def new_farm_key(database_url: str, name: str) -> str:
    """Create a farm in that database; its admin API key (the secret, shown once)."""
    from service.db.session import session_scope
    from service.usecases.farms import create_farm

    with session_scope(database_url) as s:
        _, key = create_farm(s, name)
    return key.key


@pytest.fixture
def farm_key(settings: Settings) -> str:
    return new_farm_key(settings.resolved_database_url, "Test farm")


@pytest.fixture
def other_farm_key(settings: Settings) -> str:
    return new_farm_key(settings.resolved_database_url, "Other farm")


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def wait_for_scan(client: object, key: str, scan_id: str, timeout_s: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout_s
    body: dict = {}
    while time.monotonic() < deadline:
        r = client.get(f"/api/v1/scans/{scan_id}", headers=auth(key))  # type: ignore[attr-defined]
        body = r.json()
        if body.get("status") in ("done", "failed"):
            return body
        time.sleep(0.1)
    raise AssertionError(f"scan {scan_id} not finished after {timeout_s}s: {body}")
