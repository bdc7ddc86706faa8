"""Dates from clients (issue #33).

* An upload's ``captured_at`` must lie in [2000-01-01T00:00:00Z, now + 10 min]: outside it is a 422 naming
  the field, answered before anything is stored. Year 1 (``0001-01-01Z``) used to be accepted and crashed
  the worker later with OverflowError; ``0001-01-01T00:00:00+14:00`` and ``9999-12-31T23:00-05:00`` were a
  500 (the conversion to UTC overflowed); ``2099-03-09`` was accepted.
* Date query parameters (``from``/``to`` of the growth report) may be any date but never give a 500.
* The growth models take the widest valid span (a scan on 2000-01-01 and one now) without overflowing.
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

from service.core import growth
from service.usecases.ingest_scan import UploadError, parse_captured_at
from tests.api.test_bad_uploads import leftovers, scan_rows
from tests.conftest import auth, wait_for_scan
from tests.scanfiles import multipart, write_files


def _stamp(dt: datetime) -> str:
    return dt.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


@pytest.fixture
def plant_id(client, farm_key) -> str:
    r = client.post("/api/v1/plants", json={"code": "DATES-1"}, headers=auth(farm_key))
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


OUT_OF_RANGE = [
    "0001-01-01Z",
    "0001-01-01T00:00:00+14:00",
    "9999-12-31T23:00-05:00",
    "9999-12-31T23:59:59.999999Z",
    "2099-03-09",
    "1999-12-31T23:59:59Z",
    "2000-01-01T00:00:00+00:01",  # 1999-12-31T23:59Z
    "1999-12-31T23:59:59.999999",  # naive: UTC
]


@pytest.mark.parametrize("value", OUT_OF_RANGE)
def test_captured_at_out_of_range_is_422_naming_the_field_and_stores_nothing(
    client, settings, farm_key, plant_id, tmp_path: Path, value: str
):
    files, data = multipart(write_files(tmp_path / "s"), captured_at=value)
    r = client.post(f"/api/v1/plants/{plant_id}/scans", files=files, data=data, headers=auth(farm_key))
    assert r.status_code == 422, (value, r.status_code, r.text)
    body = r.json()
    assert body["field"] == "captured_at" and body["detail"].startswith("captured_at: "), body
    assert "out of range" in body["detail"] and "2000-01-01T00:00:00Z" in body["detail"], body
    assert scan_rows(settings) == 0 and leftovers(settings) == []


def test_captured_at_in_the_future_beyond_ten_minutes_is_422(client, settings, farm_key, plant_id, tmp_path):
    files, data = multipart(
        write_files(tmp_path / "s"), captured_at=_stamp(datetime.now(UTC) + timedelta(minutes=12))
    )
    r = client.post(f"/api/v1/plants/{plant_id}/scans", files=files, data=data, headers=auth(farm_key))
    assert r.status_code == 422 and r.json()["field"] == "captured_at", r.text
    assert scan_rows(settings) == 0 and leftovers(settings) == []


@pytest.mark.parametrize("value", ["2000-01-01T00:00:00Z", "2000-01-01T05:30:00+05:30", "2000-01-01"])
def test_the_lower_bound_is_accepted(client, farm_key, plant_id, tmp_path: Path, value: str):
    files, data = multipart(write_files(tmp_path / "s"), captured_at=value)
    r = client.post(f"/api/v1/plants/{plant_id}/scans", files=files, data=data, headers=auth(farm_key))
    assert r.status_code == 202, r.text
    scan = client.get(r.headers["location"], headers=auth(farm_key)).json()
    assert scan["captured_at"] == "2000-01-01T00:00:00Z"


def test_parse_captured_at_bounds_exactly():
    now = datetime(2026, 3, 2, 8, 0, tzinfo=UTC)
    latest = now + timedelta(minutes=10)
    assert parse_captured_at("2026-03-02T08:10:00Z", now=now) == latest
    assert parse_captured_at("2026-03-02T09:10:00+01:00", now=now) == latest
    assert parse_captured_at("2026-03-02T08:10:00", now=now) == latest  # naive: UTC
    assert parse_captured_at("2000-01-01T00:00:00Z", now=now) == growth.as_utc(datetime(2000, 1, 1))
    for bad in ("2026-03-02T08:10:00.000001Z", "2026-03-02T08:10:01+00:00", "2026-03-02T03:10:01-05:00",
                "1999-12-31T23:59:59.999999Z", "0001-01-01T00:00:00+14:00", "9999-12-31T23:00-05:00",
                "0001-01-01T00:00:00-14:00", "9999-12-31T23:59:59+14:00"):  # fmt: skip
        with pytest.raises(UploadError) as e:
            parse_captured_at(bad, now=now)
        assert e.value.status == 422 and e.value.field == "captured_at", bad
    for bad in ("", None, "yesterday", "2026-13-01T00:00:00Z", "2026-03-02T08:00:00+25:00"):
        with pytest.raises(UploadError) as e:
            parse_captured_at(bad, now=now)
        assert e.value.status == 422 and e.value.field == "captured_at", bad


@pytest.mark.parametrize("value", ["0001-01-01T00:00:00+14:00", "9999-12-31T23:00-05:00", "0001-01-01T00:00:00Z",
                                   "9999-12-31T23:59:59.999999Z", "2099-03-09"])  # fmt: skip
def test_growth_report_date_parameters_never_500(client, farm_key, plant_id, value: str):
    for params in ({"from": value}, {"to": value}, {"from": value, "to": value}):
        r = client.get(f"/api/v1/plants/{plant_id}/growth", params=params, headers=auth(farm_key))
        assert r.status_code == 200, (params, r.status_code, r.text)
        assert r.json()["leaves"] == []


def test_as_utc_and_add_days_do_not_overflow_at_the_ends_of_the_datetime_range():
    assert growth.as_utc(datetime.fromisoformat("0001-01-01T00:00:00+14:00")) == growth.UTC_MIN
    assert growth.as_utc(datetime.fromisoformat("9999-12-31T23:00:00-05:00")) == growth.UTC_MAX
    # inside the range the conversion is exact
    assert growth.as_utc(datetime.fromisoformat("0001-01-01T12:00:00+11:00")) == datetime(
        1, 1, 1, 1, tzinfo=UTC
    )
    assert growth.add_days(datetime(1, 1, 1, tzinfo=UTC), -1.0) is None
    assert growth.add_days(datetime(9999, 12, 31, tzinfo=UTC), 2.0) is None
    assert growth.add_days(datetime(2000, 1, 1, tzinfo=UTC), float("nan")) is None
    assert growth.add_days(datetime(2000, 1, 1, tzinfo=UTC), 1e300) is None
    assert growth.add_days(datetime(2000, 1, 1), 1.5) == datetime(2000, 1, 2, 12, tzinfo=UTC)


def test_growth_models_take_the_widest_valid_span():
    """2000-01-01 and now, on the days axis of the models: fits, predictions, the inflection date inside the
    fit's bounds (3 spans either side) and the weekly table all stay in range."""
    now = datetime.now(UTC)
    times = [datetime(2000, 1, 1, tzinfo=UTC), now - timedelta(days=14), now - timedelta(days=7), now]
    values = [5.0, 40.0, 55.0, 60.0]
    t = growth.days_since(times)
    assert t[0] == 0 and t[-1] > 9000
    for fit in (growth.fit_logistic(t, values), *growth.fit_logistic_many([(t, values, None)])):
        if fit:
            assert np.isfinite(fit.predict(t)).all()
            assert growth.add_days(times[0], fit.inflection_day) is not None
    span = float(t[-1])
    for day in (-3 * span, 4 * span):  # the fit's bounds on the inflection day
        assert growth.add_days(times[0], day) is not None
    assert np.isfinite(growth.weekly_growth_rate(t, values))
    table = growth.weekly_table(growth.growth_series(times, values))
    assert len(table) == 4 and table["value"].iloc[-1] == 60.0


def test_a_plant_scanned_in_2000_and_now_is_processed_and_reported(client, farm_key, plant_id, tmp_path):
    """Through the API and the pipeline: the scan on 2000-01-01 and three recent ones are all done (the
    worker's growth models and the cached leaf models do not overflow), and the growth report answers."""
    now = datetime.now(UTC)
    stamps = ["2000-01-01T00:00:00Z", *(_stamp(now - timedelta(days=d)) for d in (14, 7, 0))]
    for i, stamp in enumerate(stamps):
        files, data = multipart(write_files(tmp_path / f"s{i}", 1.0 + 0.1 * i), captured_at=stamp)
        r = client.post(f"/api/v1/plants/{plant_id}/scans", files=files, data=data, headers=auth(farm_key))
        assert r.status_code == 202, r.text
        body = wait_for_scan(client, farm_key, r.json()["id"], timeout_s=60)
        assert body["status"] == "done", body
    r = client.get(f"/api/v1/plants/{plant_id}/growth", headers=auth(farm_key))
    assert r.status_code == 200, r.text
    leaves = r.json()["leaves"]
    assert leaves and all(len(leaf["observations"]) == 4 for leaf in leaves)
    for leaf in leaves:
        if leaf["model"].get("ok"):
            inflection = datetime.fromisoformat(leaf["model"]["inflection_date"])
            assert datetime(1900, 1, 1, tzinfo=UTC) < inflection < datetime(2200, 1, 1, tzinfo=UTC)
