"""`alembic upgrade head` on an empty database matches the models, and every migration downgrades."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import create_engine, inspect

from service.db.base import Base
from service.db.migrate import alembic_config, downgrade, upgrade
from tests.conftest import drop_pg_database, fresh_pg_database


def _diff(url: str) -> list:
    engine = create_engine(url)
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        diff = compare_metadata(ctx, Base.metadata)
    engine.dispose()
    return diff


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def empty_url(request, tmp_path):
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'm.db'}"
    else:
        tpl = request.getfixturevalue("pg_template")
        url = fresh_pg_database(tpl)
        downgrade(url, "base")
        yield url
        drop_pg_database(url)


def test_upgrade_matches_models_and_downgrades_step_by_step(empty_url):
    upgrade(empty_url)
    assert _diff(empty_url) == []
    revisions = list(ScriptDirectory.from_config(alembic_config(empty_url)).walk_revisions())
    assert revisions, "no migrations found"
    for rev in revisions:  # newest first: step down one at a time
        downgrade(empty_url, rev.down_revision or "base")
    engine = create_engine(empty_url)
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    engine.dispose()
    upgrade(empty_url)  # and up again
    assert _diff(empty_url) == []
