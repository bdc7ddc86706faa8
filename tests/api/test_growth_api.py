"""The growth routes end to end, with known answers: a plant scanned four weeks through the API (two flat
elliptical leaves of known size; leaf 1 grows and then shrinks by a quarter, leaf 2 keeps growing), then its
tracks, curves (JSON and CSV), the shrink alert and its acknowledgement, tracker corrections (relink, merge,
split) and the caliper accuracy report. Runs on SQLite and on PostgreSQL."""

from __future__ import annotations

import io
from pathlib import Path

import pandas as pd
import pytest

from tests.conftest import auth, wait_for_scan
from tests.scanfiles import LEAVES, multipart, write_files

WEEKS = ["2026-03-02T08:00:00Z", "2026-03-09T08:00:00Z", "2026-03-16T08:00:00Z", "2026-03-23T08:00:00Z"]
SCALES = [(1.0, 1.0), (1.15, 1.1), (1.3, 1.2), (0.95, 1.3)]  # per week, per leaf: length / week-0 length
WIDTH_SCALES = [(1.0, 1.0), (1.0, 1.0), (1.0, 1.0), (0.8, 1.0)]  # leaf 1 narrows as it shrinks (curling)
TRUE_LENGTH = [[2 * LEAVES[k][2] * s[k] for k in range(2)] for s in SCALES]  # mm, per week, per leaf
TRUE_WIDTH = [[2 * LEAVES[k][3] * s[k] for k in range(2)] for s in WIDTH_SCALES]


def _scan(client, farm_key: str, plant_id: str, folder: Path, at: str, scales, **files_kw) -> str:
    """Upload one scan of the two test leaves (``tests.scanfiles.write_files(folder, scales, **files_kw)``)
    captured at ``at``, wait for it to be processed, and return its id."""
    files, data = multipart(write_files(folder, scales, **files_kw), captured_at=at)
    r = client.post(f"/api/v1/plants/{plant_id}/scans", files=files, data=data, headers=auth(farm_key))
    assert r.status_code == 202, r.text
    done = wait_for_scan(client, farm_key, r.json()["id"])
    assert done["status"] == "done", done
    return done["id"]


@pytest.fixture
def season(client, farm_key, tmp_path: Path) -> dict:
    h = auth(farm_key)
    r = client.post("/api/v1/plants", json={"code": "G1", "cultivar": "Moneymaker"}, headers=h)
    assert r.status_code == 201, r.text
    plant_id = r.json()["id"]
    scan_ids = []
    for week, (at, scales, widths) in enumerate(zip(WEEKS, SCALES, WIDTH_SCALES, strict=True)):
        scan_ids.append(
            _scan(client, farm_key, plant_id, tmp_path / f"w{week}", at, scales, width_scale=widths)
        )
    leaves = client.get(f"/api/v1/plants/{plant_id}/leaves", headers=h).json()["items"]
    # which track is which true leaf: by the first scan's labels (label k = LEAVES[k - 1])
    by_label = {
        lf["label"]: lf["leaf_id"]
        for lf in client.get(f"/api/v1/scans/{scan_ids[0]}/leaves", headers=h).json()["items"]
    }
    return {
        "plant_id": plant_id,
        "scans": scan_ids,
        "leaves": leaves,
        "leaf_ids": [by_label[1], by_label[2]],
        "h": h,
        "farm_key": farm_key,
    }


def _curve(client, s: dict, **params) -> dict:
    r = client.get(f"/api/v1/plants/{s['plant_id']}/growth", params=params, headers=s["h"])
    assert r.status_code == 200, r.text
    return r.json()


def test_tracks_keep_identity_and_report_latest_size(client, season):
    items = season["leaves"]
    assert len(items) == 2, "two leaves seen four times must stay two tracks"
    by_id = {lf["leaf_id"]: lf for lf in items}
    for k, leaf_id in enumerate(season["leaf_ids"]):
        lf = by_id[leaf_id]
        assert lf["observation_count"] == 4 and lf["status"] == "active"
        assert lf["latest"]["length_mm"] == pytest.approx(TRUE_LENGTH[-1][k], abs=1.5)
    one = client.get(f"/api/v1/leaves/{season['leaf_ids'][1]}", headers=season["h"]).json()
    assert [o["scan_id"] for o in one["observations"]] == season["scans"]
    assert [o["length_mm"] for o in one["observations"]] == pytest.approx(
        [w[1] for w in TRUE_LENGTH], abs=1.5
    )
    assert one["model"]  # a growth model (or the reason there is none) always comes with the leaf


def test_growth_curves_json_filters_and_metrics(client, season):
    g = _curve(client, season)
    assert g["plant_id"] == season["plant_id"] and g["metric"] == "length_mm"
    curves = {lf["leaf_id"]: lf for lf in g["leaves"]}
    assert set(curves) == set(season["leaf_ids"])
    for k, leaf_id in enumerate(season["leaf_ids"]):
        obs = curves[leaf_id]["observations"]
        assert [o["captured_at"][:10] for o in obs] == [w[:10] for w in WEEKS]
        assert [o["length_mm"] for o in obs] == pytest.approx([w[k] for w in TRUE_LENGTH], abs=1.5)
        assert [o["width_mm"] for o in obs] == pytest.approx([w[k] for w in TRUE_WIDTH], abs=1.5)
        for o in obs:
            assert o["length_sigma_mm"] > 0 and len(o["centroid_mm"]) == 3 and isinstance(o["flags"], list)
    assert len(g["height"]) == 4 and all(h["height_mm"] == pytest.approx(50.0, abs=6.0) for h in g["height"])
    # the date window keeps only the middle two scans
    mid = _curve(client, season, **{"from": "2026-03-08T00:00:00Z", "to": "2026-03-17T00:00:00"})
    assert all(len(lf["observations"]) == 2 for lf in mid["leaves"]) and len(mid["height"]) == 2
    width = _curve(client, season, metric="width_mm")
    assert width["metric"] == "width_mm" and len(width["leaves"]) == 2
    r = client.get(
        f"/api/v1/plants/{season['plant_id']}/growth", params={"metric": "volume"}, headers=season["h"]
    )
    assert r.status_code == 422 and "metric" in r.text


def test_growth_csv_is_one_row_per_observation(client, season):
    r = client.get(
        f"/api/v1/plants/{season['plant_id']}/growth", params={"format": "csv"}, headers=season["h"]
    )
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert 'filename="G1-growth.csv"' in r.headers["content-disposition"]
    df = pd.read_csv(io.StringIO(r.text))
    assert len(df) == 8 and set(df["leaf_id"]) == set(season["leaf_ids"])
    leaf2 = df[df["leaf_id"] == season["leaf_ids"][1]].sort_values("captured_at")
    assert list(leaf2["length_mm"]) == pytest.approx([w[1] for w in TRUE_LENGTH], abs=1.5)
    assert (df["plant_code"] == "G1").all()


def test_shrink_raises_one_alert_with_evidence_and_ack_closes_it(client, season):
    h, plant_id = season["h"], season["plant_id"]
    items = client.get("/api/v1/alerts", params={"status": "open", "plant_id": plant_id}, headers=h).json()[
        "items"
    ]
    shrinks = [a for a in items if a["kind"] == "leaf_shrink"]
    assert len(shrinks) == 1, items
    a = shrinks[0]
    assert a["leaf_id"] == season["leaf_ids"][0] and a["scan_id"] == season["scans"][3]
    ev = a["evidence"]
    assert ev["previous"]["value_mm"] == pytest.approx(TRUE_LENGTH[2][0], abs=1.5)
    assert ev["current"]["value_mm"] == pytest.approx(TRUE_LENGTH[3][0], abs=1.5)
    assert ev["drop_fraction"] == pytest.approx(1 - 0.95 / 1.3, abs=0.05)
    assert "shrank" in a["message"]
    r = client.post(f"/api/v1/alerts/{a['id']}/ack", headers=h)
    assert r.status_code == 200 and r.json()["status"] == "acknowledged"
    still_open = client.get(
        "/api/v1/alerts", params={"status": "open", "plant_id": plant_id}, headers=h
    ).json()
    assert a["id"] not in [x["id"] for x in still_open["items"]]
    acked = client.get("/api/v1/alerts", params={"status": "acknowledged"}, headers=h).json()["items"]
    assert [x["id"] for x in acked] == [a["id"]]
    # the curve carries the alert on its leaf
    curves = {lf["leaf_id"]: lf for lf in _curve(client, season)["leaves"]}
    assert [x["id"] for x in curves[season["leaf_ids"][0]]["alerts"]] == [a["id"]]
    assert curves[season["leaf_ids"][1]]["alerts"] == []


def test_relink_merge_and_split_and_the_curves_follow(client, season, settings, tmp_path: Path):
    from service.db.models import LeafObservation
    from service.db.session import session_scope

    h = season["h"]
    leaf1, leaf2 = season["leaf_ids"]
    obs1 = client.get(f"/api/v1/leaves/{leaf1}", headers=h).json()["observations"]
    # say the tracker had been unsure of that link ("ambiguous"): a person's relink settles it
    with session_scope(settings.resolved_database_url) as db:
        o = db.get(LeafObservation, obs1[-1]["observation_id"])
        o.flags = [*(o.flags or []), "ambiguous"]
    # relink leaf 1's last observation to a new leaf
    r = client.post(
        f"/api/v1/observations/{obs1[-1]['observation_id']}/relink", json={"leaf_id": None}, headers=h
    )
    assert r.status_code == 200, r.text
    assert "ambiguous" not in r.json()["flags"]
    new_id = r.json()["leaf_id"]
    assert new_id not in (leaf1, leaf2)
    counts = {lf["leaf_id"]: len(lf["observations"]) for lf in _curve(client, season)["leaves"]}
    assert counts == {leaf1: 3, leaf2: 4, new_id: 1}
    assert client.get(f"/api/v1/leaves/{leaf1}", headers=h).json()["last_seen_at"][:10] == WEEKS[2][:10]
    # relinking onto a leaf already seen in that scan is refused
    r = client.post(
        f"/api/v1/observations/{obs1[-1]['observation_id']}/relink", json={"leaf_id": leaf2}, headers=h
    )
    assert r.status_code == 409 and "already has an observation" in r.text
    # merge it back
    r = client.post(f"/api/v1/leaves/{new_id}/merge", json={"into": leaf1}, headers=h)
    assert r.status_code == 200 and r.json()["observation_count"] == 4
    assert {
        lf["leaf_id"]
        for lf in client.get(f"/api/v1/plants/{season['plant_id']}/leaves", headers=h).json()["items"]
    } == {leaf1, leaf2}
    merged = client.get(
        f"/api/v1/plants/{season['plant_id']}/leaves", params={"include_merged": True}, headers=h
    ).json()["items"]
    assert {lf["leaf_id"]: lf["status"] for lf in merged}[new_id] == "merged"
    # two leaves seen in the same scans cannot be one leaf
    r = client.post(f"/api/v1/leaves/{leaf1}/merge", json={"into": leaf2}, headers=h)
    assert r.status_code == 409 and "same scan" in r.text
    # split leaf 2 from week 3 on
    r = client.post(f"/api/v1/leaves/{leaf2}/split", json={"from_captured_at": WEEKS[2]}, headers=h)
    assert r.status_code == 200, r.text
    part2 = r.json()["new_leaf"]["leaf_id"]
    curves = {lf["leaf_id"]: lf for lf in _curve(client, season)["leaves"]}
    assert [o["captured_at"][:10] for o in curves[leaf2]["observations"]] == [w[:10] for w in WEEKS[:2]]
    assert [o["captured_at"][:10] for o in curves[part2]["observations"]] == [w[:10] for w in WEEKS[2:]]
    r = client.post(f"/api/v1/leaves/{leaf2}/split", json={"from_captured_at": WEEKS[0]}, headers=h)
    assert r.status_code == 409 and "both sides" in r.text
    # the tracker goes on from the corrected tracks: week 5 joins leaf 1 and the split-off part of leaf 2
    _scan(
        client, season["farm_key"], season["plant_id"], tmp_path / "w5", "2026-03-30T08:00:00Z", (1.0, 1.35)
    )
    counts = {lf["leaf_id"]: len(lf["observations"]) for lf in _curve(client, season)["leaves"]}
    assert counts == {leaf1: 5, leaf2: 2, part2: 3}


def test_caliper_measurements_give_the_accuracy_report(client, season):
    h = season["h"]
    for k, leaf_id in enumerate(season["leaf_ids"]):
        r = client.post(
            f"/api/v1/leaves/{leaf_id}/manual",
            headers=h,
            json={
                "measured_at": "2026-03-23T10:00:00Z",
                "length_mm": TRUE_LENGTH[3][k],
                "width_mm": TRUE_WIDTH[3][k],
            },
        )
        assert r.status_code == 201, r.text
    # a caliper reading far from any scan is not compared with anything
    r = client.post(
        f"/api/v1/leaves/{season['leaf_ids'][0]}/manual",
        headers=h,
        json={"measured_at": "2026-05-01T10:00:00Z", "length_mm": 99.0},
    )
    assert r.status_code == 201
    rep = client.get(f"/api/v1/plants/{season['plant_id']}/accuracy", headers=h).json()
    assert rep["length_mm"]["n"] == 2 and rep["width_mm"]["n"] == 2
    assert 0 <= rep["length_mm"]["rmse_mm"] <= 1.5 and abs(rep["length_mm"]["error_percent"]) <= 5.0
    assert rep["width_mm"]["rmse_mm"] <= 1.5
    assert client.get("/api/v1/accuracy", headers=h).json()["length_mm"]["n"] == 2
    r = client.post(f"/api/v1/leaves/{season['leaf_ids'][0]}/manual", json={"note": "no value"}, headers=h)
    assert r.status_code == 422 and "length_mm" in r.text


def test_a_leaf_gone_for_two_scans_raises_one_disappeared_alert(client, farm_key, tmp_path: Path):
    h = auth(farm_key)
    plant_id = client.post("/api/v1/plants", json={"code": "G2"}, headers=h).json()["id"]
    # leaf 2 is seen twice, then gone; a third leaf-free week later, still one alert
    for week, scales in enumerate([(1.0, 1.0), (1.1, 1.05), (1.2, 0), (1.3, 0), (1.4, 0)]):
        _scan(client, farm_key, plant_id, tmp_path / f"w{week}", f"2026-06-0{week + 1}T08:00:00Z", scales)
        alerts = client.get("/api/v1/alerts", params={"plant_id": plant_id}, headers=h).json()["items"]
        gone = [a for a in alerts if a["kind"] == "leaf_disappeared"]
        assert len(gone) == (1 if week >= 3 else 0), (week, gone)
    (a,) = gone
    leaves = {
        lf["leaf_id"]: lf for lf in client.get(f"/api/v1/plants/{plant_id}/leaves", headers=h).json()["items"]
    }
    assert leaves[a["leaf_id"]]["observation_count"] == 2 and leaves[a["leaf_id"]]["name"] in a["message"]
    assert a["evidence"]["missed_scans"] == 2 and a["evidence"]["times_seen"] == 2
    assert a["evidence"]["line_of_sight"] == "clear"  # the camera sees the soil where the leaf was
    # acknowledged, the same disappearance is not reported again the next week
    assert client.post(f"/api/v1/alerts/{a['id']}/ack", headers=h).status_code == 200
    _scan(client, farm_key, plant_id, tmp_path / "w5", "2026-06-06T08:00:00Z", (1.5, 0))
    alerts = client.get("/api/v1/alerts", params={"plant_id": plant_id}, headers=h).json()["items"]
    assert [x["id"] for x in alerts if x["kind"] == "leaf_disappeared"] == [a["id"]]


@pytest.mark.parametrize(
    ("how", "if_hidden", "alerted"),
    [("hidden", False, False), ("hidden", True, True), ("unlabelled", True, False)],
)
def test_what_the_camera_sees_where_a_missing_leaf_was(
    client, farm_key, tmp_path: Path, how, if_hidden, alerted
):
    """Leaf 2 goes missing from the masks for three scans, either hidden behind a nearer surface (it may
    still be there: reported only when the farm asks for it, and said so) or still in plain view but not
    masked (a missed detection: never reported gone)."""
    h = auth(farm_key)
    r = client.put("/api/v1/farm/alert-rules", json={"disappear_if_hidden": if_hidden}, headers=h)
    assert r.status_code == 200 and r.json()["disappear_if_hidden"] is if_hidden
    plant_id = client.post("/api/v1/plants", json={"code": "G3"}, headers=h).json()["id"]
    for week in range(5):
        missing = {how: (2,)} if week >= 2 else {}
        _scan(client, farm_key, plant_id, tmp_path / f"w{week}", f"2026-07-0{week + 1}T08:00:00Z",
              (1.0 + week / 10, 1.0), **missing)  # fmt: skip
    alerts = client.get("/api/v1/alerts", params={"plant_id": plant_id}, headers=h).json()["items"]
    gone = [a for a in alerts if a["kind"] == "leaf_disappeared"]
    leaves = client.get(f"/api/v1/plants/{plant_id}/leaves", headers=h).json()["items"]
    assert sorted(lf["observation_count"] for lf in leaves) == [2, 5]  # leaf 2 unseen, its track kept
    if alerted:
        (a,) = gone
        assert a["evidence"]["line_of_sight"] == "hidden" and "hidden behind other leaves" in a["message"]
    else:
        assert gone == []


def test_a_farm_that_asks_for_confirmation_gets_the_shrink_alert_one_scan_later(
    client, farm_key, tmp_path: Path
):
    h = auth(farm_key)
    r = client.put("/api/v1/farm/alert-rules", json={"confirm_scans": 1}, headers=h)
    assert r.status_code == 200 and r.json()["confirm_scans"] == 1
    assert client.get("/api/v1/farm/alert-rules", headers=h).json()["confirm_scans"] == 1
    plant_id = client.post("/api/v1/plants", json={"code": "G4"}, headers=h).json()["id"]
    scans = []
    # leaf 1 stays small (and narrow) after its drop
    for week, (scales, widths) in enumerate(
        zip([*SCALES, (0.96, 1.35)], [*WIDTH_SCALES, (0.8, 1.0)], strict=True)
    ):
        at = f"2026-03-{2 + 7 * week:02d}T08:00:00Z"
        scans.append(_scan(client, farm_key, plant_id, tmp_path / f"w{week}", at, scales, width_scale=widths))
        shrinks = [
            a
            for a in client.get("/api/v1/alerts", params={"plant_id": plant_id}, headers=h).json()["items"]
            if a["kind"] == "leaf_shrink"
        ]
        assert len(shrinks) == (1 if week == 4 else 0), (week, shrinks)  # not at the drop (week 3) itself
    (a,) = shrinks
    assert a["scan_id"] == scans[4] and a["evidence"]["current"]["scan_id"] == scans[3]
    assert [p["scan_id"] for p in a["evidence"]["confirmed_by"]] == [scans[4]]
    assert a["evidence"]["current"]["value_mm"] == pytest.approx(2 * LEAVES[0][2] * 0.95, abs=1.5)
    r = client.put("/api/v1/farm/alert-rules", json={"confirm_scans": -1}, headers=h)
    assert r.status_code == 422 and "confirm_scans" in r.text


def test_stored_rules_with_removed_switches_still_load_and_putting_them_is_refused(
    client, farm_key, settings
):
    """``trust_end_filled`` and ``soft_end_sigma_mm`` are no longer rules: a farm whose stored rules still
    hold them keeps working (the keys are ignored), and a PUT naming them is refused like any unknown key."""
    from sqlalchemy import select

    from service.db.models import Farm
    from service.db.session import session_scope

    h = auth(farm_key)
    with session_scope(settings.resolved_database_url) as s:
        farm = s.scalars(select(Farm).where(Farm.name == "Test farm")).one()
        farm.alert_rules = {"trust_end_filled": True, "soft_end_sigma_mm": 2.0, "confirm_scans": 1}
    got = client.get("/api/v1/farm/alert-rules", headers=h)
    assert got.status_code == 200 and got.json()["confirm_scans"] == 1
    assert "trust_end_filled" not in got.json() and "soft_end_sigma_mm" not in got.json()
    for body in ({"trust_end_filled": True}, {"soft_end_sigma_mm": 2.0}, {"no_such_rule": 1}):
        r = client.put("/api/v1/farm/alert-rules", json=body, headers=h)
        assert r.status_code == 422 and next(iter(body)) in r.text, r.text
    assert client.get("/api/v1/farm/alert-rules", headers=h).json()["confirm_scans"] == 1  # unchanged


def test_a_leaf_that_gets_shorter_but_not_narrower_raises_a_suspected_shrink_the_next_scan_confirms(
    client, farm_key, tmp_path: Path
):
    """Leaf 1 loses a quarter of its length in week 3 while it gets wider, so that its area holds: the length
    alone raises the alert (no width veto), ``suspected`` (neither width nor area corroborates it); when the
    next scan stays low the same alert is upgraded in place to ``confirmed`` (#32). The width rule that
    vetoed such drops is gone: its key is unknown now."""
    h = auth(farm_key)
    plant_id = client.post("/api/v1/plants", json={"code": "G6"}, headers=h).json()["id"]
    wider = (1.3 / 0.95, 1.0)  # leaf 1's area stays as it was
    for week, (at, scales) in enumerate(zip(WEEKS, SCALES, strict=True)):
        _scan(
            client,
            farm_key,
            plant_id,
            tmp_path / f"w{week}",
            at,
            scales,
            width_scale=wider if week == 3 else 1.0,
        )

    def shrinks() -> list[dict]:
        items = client.get("/api/v1/alerts", params={"plant_id": plant_id}, headers=h).json()["items"]
        return [a for a in items if a["kind"] == "leaf_shrink"]

    (a,) = shrinks()
    assert a["severity"] == "suspected" and a["evidence"]["severity"] == "suspected", {
        k: a["evidence"][k] for k in ("previous", "current", "corroboration_z")
    }
    assert a["evidence"]["drop_fraction"] == pytest.approx(1 - 0.95 / 1.3, abs=0.05)
    assert a["evidence"]["corroboration_z"]["width"] < 2 and a["evidence"]["corroboration_z"]["area"] < 2
    later = _scan(
        client, farm_key, plant_id, tmp_path / "w4", "2026-03-30T08:00:00Z", (0.96, 1.3), width_scale=wider
    )
    (b,) = shrinks()
    assert b["id"] == a["id"] and b["severity"] == "confirmed" and b["scan_id"] == later
    assert (
        b["evidence"]["current"]["scan_id"] == a["scan_id"]
        and b["evidence"]["confirmed_by"][0]["scan_id"] == later
    )
    r = client.put("/api/v1/farm/alert-rules", json={"width_drop_ratio": 0.5}, headers=h)
    assert r.status_code == 422 and "width_drop_ratio" in r.text


def test_an_observation_linked_by_the_droop_pass_is_flagged_drooped():
    """The tracker's verdict is stored with the observation: its size raises no shrink alert and stays out of
    the growth models (a wilting compound leaf is seen bent or folded), like an occluded one."""
    from datetime import UTC, datetime
    from types import SimpleNamespace

    from service.core.alerts import SeriesPoint
    from service.core.tracking import Assignment
    from service.core.types import UNTRUSTED_SIZE_FLAGS, LeafMeasurement, ScanMeasurement
    from service.usecases.growth_models import fit_inputs as _good
    from service.usecases.recording import observation_row as _observation

    leaf = LeafMeasurement(
        label=3,
        length_mm=40.0,
        width_mm=20.0,
        surface_length_mm=41.0,
        area_mm2=600.0,
        projected_area_mm2=590.0,
        centroid_mm=(0.0, 0.0, 400.0),
        normal=(0.0, 0.0, 1.0),
        n_points=500,
        inlier_ratio=0.9,
        rms_mm=0.5,
        length_sigma_mm=0.6,
        width_sigma_mm=0.4,
        flags=("low_inliers",),
    )
    result = ScanMeasurement(leaves=(leaf,), plant_height_mm=300.0, method="leafgrow", version="x", params={})
    scan = SimpleNamespace(farm_id="f", plant_id="p", id="s", captured_at=datetime(2026, 3, 2, tzinfo=UTC))
    assert _observation(scan, leaf, "l", 0.9, result).flags == ["low_inliers"]
    match = Assignment(detection_index=0, track_id="l", confidence=0.9, cost=1.0, drooped=True)
    obs = _observation(scan, leaf, "l", 0.9, result, flags=match.observation_flags(leaf.flags))
    assert obs.flags == ["low_inliers", "drooped"]
    assert list(Assignment(0, "l", 0.9, 1.0).observation_flags(leaf.flags)) == ["low_inliers"]
    assert "drooped" in UNTRUSTED_SIZE_FLAGS
    assert _good([{"length_mm": 40.0, "flags": obs.flags}], "length_mm") == []  # out of the growth models
    assert not SeriesPoint("s", scan.captured_at, 40.0, 0.6, tuple(obs.flags)).valid


def test_leaflets_the_droop_pass_linked_raise_one_wilting_alert_and_no_shrink(
    client, farm_key, tmp_path: Path, monkeypatch
):
    """The service side of the droop verdict (the tracker's droop pass itself is tested in tests/core): when
    the tracker says both leaves drooped in the fourth scan, their observations are flagged ``drooped``, the
    farm (wilt_min_leaflets 2) gets one plant-level ``leaf_wilting`` alert naming them, and leaf 1's drop in
    that scan raises no ``leaf_shrink``."""
    from dataclasses import replace

    import service.usecases.tracking as tracking

    real = tracking.track_scan

    def tracker(tracks, detections, *, scan_index, params=None):
        res = real(tracks, detections, scan_index=scan_index, params=params)
        if scan_index == 3:
            res = replace(res, assignments=[replace(a, drooped=True) for a in res.assignments])
        return res

    monkeypatch.setattr(tracking, "track_scan", tracker)
    h = auth(farm_key)
    assert client.put("/api/v1/farm/alert-rules", json={"wilt_min_leaflets": 2}, headers=h).status_code == 200
    plant_id = client.post("/api/v1/plants", json={"code": "G5"}, headers=h).json()["id"]
    scans = []
    for week, (at, scales, widths) in enumerate(zip(WEEKS, SCALES, WIDTH_SCALES, strict=True)):
        scans.append(_scan(client, farm_key, plant_id, tmp_path / f"w{week}", at, scales, width_scale=widths))
    alerts = client.get("/api/v1/alerts", params={"plant_id": plant_id}, headers=h).json()["items"]
    assert [a["kind"] for a in alerts] == ["leaf_wilting"], alerts
    (a,) = alerts
    assert a["leaf_id"] is None and a["scan_id"] == scans[3]
    leaves = client.get(f"/api/v1/plants/{plant_id}/leaves", headers=h).json()["items"]
    assert sorted(a["evidence"]["leaf_ids"]) == sorted(lf["leaf_id"] for lf in leaves)
    assert a["evidence"]["n_leaflets"] == 2 and "wilting" in a["message"]
    obs = client.get(f"/api/v1/scans/{scans[3]}/leaves", headers=h).json()["items"]
    assert all("drooped" in o["flags"] for o in obs) and len(obs) == 2
    only = client.get("/api/v1/alerts", params={"plant_id": plant_id, "kind": "leaf_wilting"}, headers=h)
    assert only.status_code == 200 and len(only.json()["items"]) == 1


@pytest.mark.parametrize("visit_minutes", [None, 60])
def test_views_of_one_visit_are_compared_only_when_the_farm_says_they_are_one_visit(
    client, farm_key, tmp_path: Path, visit_minutes
):
    """A robot that shoots three views of a plant in one round, 10 minutes apart: the second view measures
    leaf 1 a fifth shorter and narrower than the first (still longer than last week) and leaf 2 is hidden
    in the second and third. Taken as three scans (the default) that is a shrink and a leaf gone for two
    scans; with ``visit_minutes`` 60 the views are one visit: no shrink (the visit's size is compared with
    last week's), nothing missed, and leaf 2 stays active."""
    h = auth(farm_key)
    if visit_minutes is not None:
        r = client.put("/api/v1/farm/alert-rules", json={"visit_minutes": visit_minutes}, headers=h)
        assert r.status_code == 200 and r.json()["visit_minutes"] == visit_minutes
    plant_id = client.post("/api/v1/plants", json={"code": "G7"}, headers=h).json()["id"]
    views = [
        ("2026-03-02T08:00:00Z", (1.0, 1.0), (1.0, 1.0)),
        ("2026-03-09T08:00:00Z", (1.3, 1.1), (1.0, 1.0)),
        ("2026-03-09T08:10:00Z", (1.05, 0), (0.8, 1.0)),
        ("2026-03-09T08:20:00Z", (1.3, 0), (1.0, 1.0)),
    ]
    for k, (at, scales, widths) in enumerate(views):
        _scan(client, farm_key, plant_id, tmp_path / f"v{k}", at, scales, width_scale=widths)
    kinds = sorted(
        a["kind"]
        for a in client.get("/api/v1/alerts", params={"plant_id": plant_id}, headers=h).json()["items"]
    )
    leaves = client.get(f"/api/v1/plants/{plant_id}/leaves", headers=h).json()["items"]
    assert len(leaves) == 2  # every view's leaf 1 is one track
    status = sorted(lf["status"] for lf in leaves)
    if visit_minutes is None:
        assert kinds == ["leaf_disappeared", "leaf_shrink"]
        assert status == ["active", "inactive"]
    else:
        assert kinds == []
        assert status == ["active", "active"]
    r = client.put("/api/v1/farm/alert-rules", json={"visit_minutes": -5}, headers=h)
    assert r.status_code == 422 and "visit_minutes" in r.text


def test_a_scan_that_could_not_see_a_leaf_records_it_out_of_view_and_the_api_shows_the_gap(client, season, settings):
    """The alerting step asks of every track a scan missed whether the camera could see its place at all
    (``view_status``): out of the image, or hidden, is stored per scan and leaf and shown with the leaf's
    series (leaf detail and growth report), where the dashboard draws a hollow gap (#32)."""
    from datetime import timedelta

    import numpy as np

    from service.core.types import CameraModel
    from service.db.models import Plant, Scan
    from service.db.session import session_scope
    from service.usecases.alerting import SceneView, record_views

    h, plant_id = season["h"], season["plant_id"]
    turned = np.diag([-1.0, 1.0, -1.0, 1.0])  # the camera turned away from the plant: every place behind it
    cam = CameraModel(fx=800.0, fy=800.0, cx=320.0, cy=240.0, width=640, height=480, pose=turned)
    wall = np.zeros((48, 64, 3))
    with session_scope(settings.resolved_database_url) as s:
        plant = s.get(Plant, plant_id)
        last = s.get(Scan, season["scans"][-1])
        scan = Scan(farm_id=plant.farm_id, plant_id=plant_id, captured_at=last.captured_at + timedelta(days=7),
                    status="done", content_sha256="1" * 64)  # fmt: skip
        s.add(scan)
        s.flush()
        views = record_views(s, plant, scan, set(), SceneView(wall, np.zeros(3), cam))
        assert sorted(views.values()) == ["out_of_view", "out_of_view"]
        scan_id = scan.id
    leaf = client.get(f"/api/v1/leaves/{season['leaf_ids'][0]}", headers=h).json()
    assert leaf["out_of_view"] == [{"scan_id": scan_id, "captured_at": leaf["out_of_view"][0]["captured_at"],
                                    "view": "out_of_view"}]  # fmt: skip
    report = client.get(f"/api/v1/plants/{plant_id}/growth", headers=h).json()
    assert all(lf["out_of_view"][0]["scan_id"] == scan_id for lf in report["leaves"])
    # a scan processed again replaces its verdicts: a camera that sees everything records none
    with session_scope(settings.resolved_database_url) as s:
        seeing = CameraModel(fx=800.0, fy=800.0, cx=320.0, cy=240.0, width=640, height=480, pose=np.eye(4))
        record_views(s, s.get(Plant, plant_id), s.get(Scan, scan_id), set(), SceneView(wall, np.zeros(3), seeing))
    assert client.get(f"/api/v1/leaves/{season['leaf_ids'][0]}", headers=h).json()["out_of_view"] in ([], None)
