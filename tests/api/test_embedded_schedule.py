"""``leafgrow serve`` without a broker runs the periodic maintenance itself: a plant not scanned for the farm's
overdue_days gets its overdue_scan alert on SQLite too (issue #32)."""

from __future__ import annotations

import threading
from datetime import timedelta

from service.config import Settings
from service.db.base import utcnow
from service.db.models import Plant, Scan
from service.db.session import session_scope
from service.usecases.schedule import EmbeddedSchedule
from tests.conftest import auth


def _old_scan(settings: Settings, farm_id: str, plant_id: str, days: float) -> None:
    with session_scope(settings.resolved_database_url) as s:
        s.add(
            Scan(
                farm_id=farm_id,
                plant_id=plant_id,
                captured_at=utcnow() - timedelta(days=days),
                status="done",
                content_sha256="0" * 64,
            )  # fmt: skip
        )


def test_the_embedded_schedule_opens_overdue_alerts_on_sqlite(client, farm_key, settings: Settings) -> None:
    h = auth(farm_key)
    late = client.post("/api/v1/plants", json={"code": "LATE-1"}, headers=h).json()
    fresh = client.post("/api/v1/plants", json={"code": "FRESH-1"}, headers=h).json()
    with session_scope(settings.resolved_database_url) as s:
        farm_id = s.get(Plant, late["id"]).farm_id
    _old_scan(settings, farm_id, late["id"], days=10)
    _old_scan(settings, farm_id, fresh["id"], days=2)
    assert client.get("/api/v1/alerts", params={"kind": "overdue_scan"}, headers=h).json()["items"] == []
    schedule = EmbeddedSchedule(settings)
    assert schedule.run_once()["overdue_opened"] == 1
    (a,) = client.get("/api/v1/alerts", params={"kind": "overdue_scan"}, headers=h).json()["items"]
    assert a["plant_id"] == late["id"] and a["status"] == "open" and a["severity"] is None
    assert a["evidence"]["days_since_last"] > 9.9 and a["evidence"]["overdue_days"] == 8.0
    assert schedule.run_once()["overdue_opened"] == 0  # one open alert per plant
    # the digest comes once a week
    assert "digest" in schedule.run_once(now=utcnow() + timedelta(days=8))


def test_serve_without_a_broker_runs_the_schedule(monkeypatch, settings: Settings) -> None:
    """``leafgrow serve`` starts the schedule's thread before the server and stops it after."""
    import argparse

    import uvicorn

    from service.commands import serve

    seen: list[bool] = []

    def fake_run(app: object, **kw: object) -> None:  # the web server itself is not under test
        seen.append(any(t.name == "schedule" and t.is_alive() for t in threading.enumerate()))

    monkeypatch.setattr(uvicorn, "run", fake_run)
    monkeypatch.setattr("service.config.get_settings", lambda: settings)
    args = argparse.Namespace(host="127.0.0.1", port=0, no_migrate=False, workers=1)
    assert serve.run(args) == 0
    assert seen == [True]
    assert not any(t.name == "schedule" and t.is_alive() for t in threading.enumerate())
