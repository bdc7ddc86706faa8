"""The fast growth report (Core rows, batch fits, one json.dumps, ETag) against an independent reference
built from ORM entities and ``fit_logistic``: same JSON, models cached on the leaf rows and refitted when
an observation changes, conditional GETs. Rows are written directly (no pipeline). SQLite and PostgreSQL."""

from __future__ import annotations

import copy
import math
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from sqlalchemy import select

from service.core.growth import fit_logistic, logistic
from service.db.models import Alert, Farm, Leaf, LeafObservation, Plant, PlantObservation, Scan
from service.db.session import session_scope
from tests.conftest import auth

T0 = datetime(2026, 3, 2, 8, 0, tzinfo=UTC)
WEEKS = 6
TRUTH = {1: (120.0, 0.15, 20.0), 2: (80.0, 0.2, 14.0), 3: (60.0, 0.1, 30.0)}  # final, rate/day, inflection


@pytest.fixture
def plant(settings, farm_key) -> dict:
    """Three leaves over six weekly scans: leaf 1 clean, leaf 2 with an occluded week, leaf 3 seen in
    only three scans (too few points for a model); one untracked observation; heights; one alert."""
    rng = np.random.default_rng(7)
    with session_scope(settings.resolved_database_url) as s:
        farm = s.scalars(select(Farm).where(Farm.name == "Test farm")).one()
        p = Plant(farm_id=farm.id, code="F1", next_leaf_number=4)
        s.add(p)
        s.flush()
        leaves = {n: Leaf(farm_id=farm.id, plant_id=p.id, number=n, status="active") for n in (3, 1, 2)}
        s.add_all(leaves.values())
        scans = []
        for w in range(WEEKS):
            at = T0 + timedelta(days=7 * w, minutes=w)
            sc = Scan(farm_id=farm.id, plant_id=p.id, captured_at=at, status="done", content_sha256=f"{w:064d}",
                      pipeline_version="t", method="leafgrow")  # fmt: skip
            s.add(sc)
            s.flush()
            scans.append(sc)
            s.add(PlantObservation(farm_id=farm.id, plant_id=p.id, scan_id=sc.id, captured_at=at,
                                   height_mm=300.0 + 35.0 * w, leaf_count=3, pipeline_version="t"))  # fmt: skip
            for n, (K, r, t0) in TRUTH.items():
                if n == 3 and w < 3:
                    continue
                L = float(logistic(np.array([7.0 * w]), K, r, t0)[0]) + float(rng.normal(0, 0.5))
                flags = ["occluded"] if (n == 2 and w == 4) else []
                s.add(LeafObservation(
                    farm_id=farm.id, plant_id=p.id, scan_id=sc.id, leaf_id=leaves[n].id, captured_at=at, label=n,
                    length_mm=round(L, 3), width_mm=round(0.5 * L, 3), surface_length_mm=round(1.04 * L, 3),
                    area_mm2=round(0.4 * L * L, 2), projected_area_mm2=round(0.35 * L * L, 2),
                    length_sigma_mm=0.5, width_sigma_mm=0.4 if n != 1 else None, centroid_mm=[1.0 * n, -2.0, 400.0],
                    normal=[0.0, 0.0, 1.0], n_points=2000, flags=flags, match_confidence=0.9, method="leafgrow",
                    pipeline_version="t"))  # fmt: skip
            s.add(LeafObservation(farm_id=farm.id, plant_id=p.id, scan_id=sc.id, leaf_id=None, captured_at=at,
                                  label=9, length_mm=5.0, centroid_mm=[0.0, 0.0, 0.0], flags=[], method="leafgrow",
                                  pipeline_version="t"))  # fmt: skip
        s.add(Alert(farm_id=farm.id, plant_id=p.id, leaf_id=leaves[2].id, scan_id=scans[-1].id, kind="leaf_shrink",
                    dedupe_key=f"leaf_shrink:{leaves[2].id}", status="open", message="shrank", evidence={}))  # fmt: skip
        return {"plant_id": p.id, "leaf_ids": {n: lf.id for n, lf in leaves.items()}, "h": auth(farm_key)}


def _reference(url: str, plant_id: str, metric: str) -> dict:
    """The report computed the slow way: ORM entities, fit_logistic per leaf."""
    unreliable = {"border", "occluded", "too_few_points", "fit_failed"}
    with session_scope(url) as s:
        plant = s.get(Plant, plant_id)
        assert plant is not None
        obs = list(s.scalars(select(LeafObservation).where(LeafObservation.plant_id == plant_id,
                                                           LeafObservation.leaf_id.is_not(None))))  # fmt: skip
        leaves = sorted(s.scalars(select(Leaf).where(Leaf.plant_id == plant_id)), key=lambda lf: lf.number)
        alerts = list(s.scalars(select(Alert).where(Alert.plant_id == plant_id)))
        heights = sorted(s.scalars(select(PlantObservation).where(PlantObservation.plant_id == plant_id)),
                         key=lambda h: h.captured_at)  # fmt: skip
        out = []
        for lf in leaves:
            mine = sorted((o for o in obs if o.leaf_id == lf.id), key=lambda o: o.captured_at)
            good = [o for o in mine if getattr(o, metric) is not None and not set(o.flags) & unreliable]
            t = np.array([(o.captured_at - good[0].captured_at).total_seconds() / 86400 for o in good])
            sig = "width_sigma_mm" if metric == "width_mm" else "length_sigma_mm"
            fit = fit_logistic(
                t,
                [getattr(o, metric) for o in good],
                sigma=[getattr(o, sig) if getattr(o, sig) is not None else math.nan for o in good],
            )
            out.append({
                "leaf_id": lf.id, "number": lf.number, "name": f"L{lf.number}", "status": lf.status,
                "observations": [{
                    "observation_id": o.id, "scan_id": o.scan_id, "captured_at": o.captured_at.isoformat(),
                    "length_mm": o.length_mm, "width_mm": o.width_mm, "surface_length_mm": o.surface_length_mm,
                    "area_mm2": o.area_mm2, "projected_area_mm2": o.projected_area_mm2,
                    "length_sigma_mm": o.length_sigma_mm, "width_sigma_mm": o.width_sigma_mm,
                    "centroid_mm": o.centroid_mm, "flags": o.flags, "match_confidence": o.match_confidence,
                    "method": o.method, "pipeline_version": o.pipeline_version} for o in mine],
                "fit": fit,
                "alerts": [{"id": a.id, "kind": a.kind, "status": a.status, "scan_id": a.scan_id,
                            "created_at": a.created_at.isoformat()} for a in alerts if a.leaf_id == lf.id],
                "out_of_view": [],  # these scans saw every leaf
            })  # fmt: skip
        return {"plant_id": plant.id, "plant_code": plant.code, "metric": metric, "leaves": out,
                "height": [{"scan_id": h.scan_id, "captured_at": h.captured_at.isoformat(), "height_mm": h.height_mm,
                            "leaf_count": h.leaf_count} for h in heights]}  # fmt: skip


def _check(got: dict, ref: dict) -> None:
    got, ref = copy.deepcopy(got), copy.deepcopy(ref)
    assert [lf["number"] for lf in got["leaves"]] == [1, 2, 3]
    for key in ("plant_id", "plant_code", "metric", "height"):
        assert got[key] == ref[key]
    assert got["height_weekly_growth_rate_mm"] == pytest.approx(35.0 * 7 / (7 + 1 / 1440), rel=1e-6)
    for g, r in zip(got["leaves"], ref["leaves"], strict=True):
        fit = r.pop("fit")
        model = g.pop("model")
        assert g == r
        assert model["metric"] == ref["metric"] and model["ok"] is bool(fit)
        if not fit:
            assert model["reason"] == fit.reason
            continue
        assert model["n"] == fit.n
        for k in ("final_size", "rate_per_day", "inflection_day", "rmse"):
            assert model[k] == pytest.approx(getattr(fit, k), rel=1e-4, abs=1e-6), k
        day = datetime.fromisoformat(model["inflection_date"]) - datetime.fromisoformat(
            r["observations"][0]["captured_at"]
        )
        assert day.total_seconds() / 86400 == pytest.approx(model["inflection_day"], abs=1e-6)


@pytest.mark.parametrize("metric", ["length_mm", "width_mm"])
def test_report_matches_the_orm_reference_and_known_sizes(client, settings, plant, metric) -> None:
    url = settings.resolved_database_url
    r = client.get(
        f"/api/v1/plants/{plant['plant_id']}/growth", params={"metric": metric}, headers=plant["h"]
    )
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    got = r.json()
    _check(got, _reference(url, plant["plant_id"], metric))
    # the models are the known curves (leaf 1 and 2, noise 0.5 mm; widths are half the lengths)
    scale = 0.5 if metric == "width_mm" else 1.0
    for lf in got["leaves"][:2]:
        assert lf["model"]["final_size"] == pytest.approx(scale * TRUTH[lf["number"]][0], rel=0.05)
    assert [lf["observations"][4]["flags"] for lf in got["leaves"][:2]] == [[], ["occluded"]]
    assert got["leaves"][1]["model"]["n"] == WEEKS - 1 and len(got["leaves"][2]["observations"]) == 3
    assert [a["kind"] for lf in got["leaves"] for a in lf["alerts"]] == ["leaf_shrink"]


def test_models_are_cached_refitted_on_change_and_conditional_get(client, settings, plant) -> None:
    url, path, h = settings.resolved_database_url, f"/api/v1/plants/{plant['plant_id']}/growth", plant["h"]
    first = client.get(path, headers=h)
    with session_scope(url) as s:
        cached = {
            lf.number: lf.models for lf in s.scalars(select(Leaf).where(Leaf.plant_id == plant["plant_id"]))
        }
    assert all(set(m) == {"length_mm"} and len(m["length_mm"]["key"]) == 40 for m in cached.values())
    assert cached[1]["length_mm"]["model"] == first.json()["leaves"][0]["model"]
    # a cached read gives the same bytes and ETag; If-None-Match answers 304 without a body
    again = client.get(path, headers=h)
    assert again.content == first.content and again.headers["etag"] == first.headers["etag"]
    assert again.headers["cache-control"] == "private, no-cache"
    r304 = client.get(path, headers=h | {"If-None-Match": f'"nope", W/{first.headers["etag"]}'})
    assert r304.status_code == 304 and r304.content == b"" and r304.headers["etag"] == first.headers["etag"]
    assert client.get(path, headers=h | {"If-None-Match": '"nope"'}).status_code == 200
    # a changed observation changes the body, the ETag and the (refitted, re-cached) model of that leaf
    with session_scope(url) as s:
        o = s.scalars(select(LeafObservation).where(LeafObservation.leaf_id == plant["leaf_ids"][1])
                      .order_by(LeafObservation.captured_at.desc())).first()  # fmt: skip
        assert o is not None
        o.length_mm = 200.0
    changed = client.get(path, headers=h | {"If-None-Match": first.headers["etag"]})
    assert changed.status_code == 200 and changed.headers["etag"] != first.headers["etag"]
    got = changed.json()
    _check(got, _reference(url, plant["plant_id"], "length_mm"))
    # a last size of 200 mm makes no growth curve the sizes determine (its inflection would lie past the
    # season): reported as not fitted, never as a final size (#32)
    assert got["leaves"][0]["model"]["ok"] is False and got["leaves"][0]["model"]["reason"] == "inflection_outside"
    assert got["leaves"][1]["model"] == first.json()["leaves"][1]["model"]
    with session_scope(url) as s:
        lf1 = s.get(Leaf, plant["leaf_ids"][1])
        assert lf1 is not None and lf1.models is not None
        assert lf1.models["length_mm"]["model"] == got["leaves"][0]["model"]
        assert lf1.models["length_mm"]["key"] != cached[1]["length_mm"]["key"]


def test_csv_and_window(client, plant) -> None:
    path, h = f"/api/v1/plants/{plant['plant_id']}/growth", plant["h"]
    r = client.get(path, params={"format": "csv", "metric": "area_mm2"}, headers=h)
    assert r.status_code == 200 and r.headers["content-type"] == "text/csv; charset=utf-8"
    assert r.headers["content-disposition"] == 'attachment; filename="F1-growth.csv"' and r.headers["etag"]
    lines = r.text.strip().splitlines()
    assert lines[0].split(",")[:3] == ["plant_code", "leaf", "leaf_id"] and len(lines) == 1 + 6 + 6 + 3
    assert (
        client.get(
            path, params={"format": "csv"}, headers=h | {"If-None-Match": r.headers["etag"]}
        ).status_code
        == 304
    )
    w = client.get(
        path, params={"from": "2026-03-16T00:00:00Z", "to": "2026-03-30T12:00:00"}, headers=h
    ).json()
    assert [len(lf["observations"]) for lf in w["leaves"]] == [3, 3, 2]
    assert [x["captured_at"][:10] for x in w["height"]] == ["2026-03-16", "2026-03-23", "2026-03-30"]
    assert w["leaves"][0]["model"]["ok"] is False and w["leaves"][0]["model"]["reason"] == "too_few_points"


def test_a_date_window_does_not_replace_the_cached_model(client, settings, plant) -> None:
    url, path, h = settings.resolved_database_url, f"/api/v1/plants/{plant['plant_id']}/growth", plant["h"]
    full = client.get(path, headers=h).json()

    def cached() -> dict:
        with session_scope(url) as s:
            return {lf.id: lf.models for lf in s.scalars(select(Leaf).where(Leaf.plant_id == plant["plant_id"]))}

    before = cached()
    client.get(path, params={"from": "2026-03-16T00:00:00Z"}, headers=h)
    assert cached() == before  # the window's fit was served, not stored
    assert client.get(path, headers=h).json()["leaves"] == full["leaves"]
