"""Alert rules on crafted series with known answers."""

from __future__ import annotations

import json
from dataclasses import replace
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from service.core.alerts import (
    AlertRules,
    GrowthFactor,
    GrowthStep,
    PeerGrowth,
    SeriesPoint,
    evaluate_disappearance,
    evaluate_height,
    evaluate_leaf,
    evaluate_overdue,
    evaluate_wilting,
    growth_status,
    one_per_visit,
    peer_growth,
    valid_values,
    visit_index,
    visit_representative,
)
from service.core.growth import LogisticModel, logistic
from service.core.types import CameraModel
from service.core.visibility import grid_projection, view_status

T0 = datetime(2026, 3, 2, 9, 0, tzinfo=UTC)


def at(i: int) -> datetime:
    return T0 + timedelta(days=7 * i)


def series(
    values: list[float],
    sigma: float = 1.0,
    flags: dict[int, tuple[str, ...]] | None = None,
    widths: list[float] | None = None,
) -> list[SeriesPoint]:
    return [
        SeriesPoint(
            f"s{i}",
            at(i),
            float(v),
            sigma,
            (flags or {}).get(i, ()),
            float(widths[i]) if widths else float("nan"),
        )
        for i, v in enumerate(values)
    ]


def growing_peers(
    weeks: int, factor: float, *, n: int = 10, jitter: float = 0.01, seed: int = 0
) -> PeerGrowth:
    """A plant whose ``n`` other leaves all grow by ``factor`` a week (+- ``jitter``), as the caller builds it
    from their series (:func:`peer_growth`)."""
    rng = np.random.default_rng(seed)
    leaves = {}
    for k in range(n):
        size = 22.0 + k  # leaves of about the judged one's size
        pts = []
        for i in range(weeks):
            pts.append(SeriesPoint(f"s{i}", at(i), size, 0.6))
            size *= factor * (1 + rng.uniform(-jitter, jitter))
        leaves[f"peer{k}"] = pts
    return peer_growth(leaves)


# --------------------------------------------------------------------------------------------- the cases


def test_a_shorter_leaf_whose_width_holds_alerts_while_the_plant_grows() -> None:
    # the leaf: fully visible (sigma 0.55 mm), 31.3 -> 27.7 mm, width flat 19.8 -> 19.7 mm, while the
    # rest of the plant grows 12 % that week: about 21 % below where it would have grown to
    leaf = series([22.0, 27.5, 31.3, 27.7], sigma=0.55, widths=[14.0, 17.4, 19.8, 19.7])
    peers = growing_peers(4, 1.12)
    g = peers.factor(at(2), at(3), exclude="me")
    assert g.value == pytest.approx(1.12, abs=0.01) and g.n == 10 and g.source == "peers"
    (a,) = evaluate_leaf(leaf, peers=peers, leaf_id="me")
    ev = a.evidence
    assert a.kind == "leaf_shrink" and a.scan_id == "s3"
    assert ev["previous"]["scan_id"] == "s2" and ev["current"]["scan_id"] == "s3"
    assert ev["expected_mm"] == pytest.approx(31.3 * g.value, rel=1e-3) and ev["observed_mm"] == 27.7
    assert ev["drop_fraction"] == pytest.approx(0.21, abs=0.01) and ev["z"] >= 4
    assert ev["growth"]["value"] == pytest.approx(g.value, abs=1e-4) and ev["growth"]["source"] == "peers"
    # the width did not grow with the plant: 19.7 mm against 22.2 expected corroborates (z >= 2)
    assert ev["corroboration_z"]["width"] >= 2 and a.severity == ev["severity"] == "confirmed"
    assert "27.7 mm" in a.message and "x1.12" in a.message
    json.dumps(a.to_dict())
    # without the peers, the same drop (11.5 % below the last size, z 4.6) still alerts, on its length alone:
    # the flat width is no veto, it only fails to corroborate
    (b,) = evaluate_leaf(leaf)
    assert b.severity == "suspected" and b.evidence["growth"]["source"] == "none"
    assert b.evidence["expected_mm"] == pytest.approx(31.3) and "width" in b.evidence["corroboration_z"]


def test_growth_hides_no_drop_and_makes_one_visible() -> None:
    # a leaf that grew 3 % while its peers grew 15 % (homogeneously): 10.4 % below expectation, z > 4
    leaf = series([30.0, 35.0, 40.0, 41.2], sigma=0.5)
    fast = growing_peers(4, 1.15, jitter=0.005)
    (a,) = evaluate_leaf(leaf, peers=fast, leaf_id="me")
    assert a.evidence["basis"] == "growth" and a.evidence["drop_fraction"] >= 0.10
    # ... but nothing without peers (it grew), or when the peers' growth is spread widely (a young and
    # mature mix: the expectation is uncertain)
    assert evaluate_leaf(leaf) == []
    ratios = [1.0, 1.0, 1.02, 1.15, 1.4, 1.6]
    steps = tuple(
        GrowthStep(at(i - 1), at(i), tuple((f"p{k}", 35.0, r) for k, r in enumerate(ratios)))
        for i in range(1, 4)
    )
    mixed = PeerGrowth(steps)
    assert mixed.factor(at(2), at(3)).spread > 0.05  # (median 1.085 - 10th percentile 1.0) / 1.28
    assert evaluate_leaf(leaf, peers=mixed) == []
    # a wide spread never hides a drop below the previous size itself (a healthy leaf does not shrink)
    (b,) = evaluate_leaf(series([30.0, 35.0, 40.0, 33.0], sigma=0.5), peers=mixed)
    assert b.evidence["basis"] == "previous" and b.evidence["expected_mm"] == 40.0
    # the judged leaf's own ratio is left out of its plant's growth, and so are leaves of another size
    step = GrowthStep(
        at(0), at(1), (("me", 40.0, 0.5), *((f"p{k}", 40.0, 1.1) for k in range(5)), ("y", 10.0, 3.0))
    )
    pg = PeerGrowth((step,))
    assert pg.factor(at(0), at(1), exclude="me", size_mm=40.0).value == pytest.approx(1.1)
    assert pg.factor(at(0), at(1), exclude="me", size_mm=40.0).n == 5
    assert pg.factor(at(0), at(1), size_mm=40.0).n == 6
    assert pg.factor(at(0), at(1), exclude="me", size_mm=12.0) == GrowthFactor()  # one like-sized peer
    assert pg.factor(at(0), at(1), exclude="me").n == 6  # size unknown: every peer


def test_an_occluded_previous_size_is_a_lower_bound_that_can_still_show_a_drop() -> None:
    # the week before the drop the leaf was partly hidden (58 mm measured, at least that long); the clean
    # 44 mm after it is a real drop
    pts = series([40, 50, 58, 44], flags={2: ("occluded",)})
    assert pts[2].lower_bound and not pts[2].valid and pts[2].usable
    (a,) = evaluate_leaf(pts)
    assert a.evidence["previous"]["scan_id"] == "s2" and a.evidence["previous_is_lower_bound"] is True
    assert a.evidence["drop_fraction"] == pytest.approx(1 - 44 / 58, abs=1e-3)
    # a lower bound as the reference corroborates nothing (its width is cut off too): suspected
    assert a.severity == "suspected" and a.evidence["corroboration_z"] == {}
    # a low lower bound shows no drop: 50 -> (occluded 30) -> 51 raises nothing
    assert evaluate_leaf(series([40, 50, 30, 51], flags={2: ("occluded",)}), newest_only=False) == []


def test_a_flagged_current_size_alone_raises_nothing_and_never_confirms() -> None:
    # a partly hidden or cut-off size is a lower bound: 40 mm "at least" is no evidence of a drop from 58 mm,
    # whatever its width (cut off too) says
    widths = [20, 25, 29, 18]
    for flag in ("occluded", "border", "end_filled"):
        assert evaluate_leaf(series([40, 50, 58, 40], flags={3: (flag,)}, widths=widths)) == []
    # the same clean drop with the width corroborating is confirmed at once
    (c,) = evaluate_leaf(series([40, 50, 58, 40], widths=widths))
    assert c.severity == "confirmed" and c.evidence["corroboration_z"]["width"] >= 2
    # the trusted size after a flagged low one that stays low confirms the drop, from the flagged scan on
    pts = series([40, 50, 58, 40, 44], flags={3: ("occluded",)})
    (b,) = evaluate_leaf(pts)
    assert b.severity == "confirmed" and b.scan_id == "s4" and b.evidence["current"]["scan_id"] == "s3"
    assert b.evidence["current_is_lower_bound"] is True and b.evidence["confirmed_by"][0]["scan_id"] == "s4"
    # sizes that are no bound of the leaf's raise nothing and are no reference
    for flag in ("drooped", "too_few_points", "fit_failed"):
        assert evaluate_leaf(series([40, 50, 58, 40], flags={3: (flag,)}), newest_only=False) == []
        assert evaluate_leaf(series([40, 50, 90, 58], flags={2: (flag,)})) == []
    assert evaluate_leaf(series([60, 80, 100, float("nan")])) == []


def test_a_suspected_shrink_is_confirmed_by_the_next_scan_that_stays_low() -> None:
    pts = series([40, 50, 58, 44, 45], widths=[20, 25, 29, 29, 29])
    (a,) = evaluate_leaf(pts[:4])  # the drop: the width holds, suspected
    assert a.severity == "suspected" and a.scan_id == "s3"
    (b,) = evaluate_leaf(pts)  # the next scan stays low: confirmed, about that scan
    assert b.severity == "confirmed" and b.scan_id == "s4"
    assert b.evidence["current"]["scan_id"] == "s3" and b.evidence["previous"]["scan_id"] == "s2"
    assert [p["scan_id"] for p in b.evidence["confirmed_by"]] == ["s4"] and "still 45.0 mm" in b.message
    # the whole series: the drop, then its upgrade (the database keeps one open alert and upgrades it)
    assert [(c.scan_id, c.severity) for c in evaluate_leaf(pts, newest_only=False)] == [
        ("s3", "suspected"),
        ("s4", "confirmed"),
    ]
    # a one-scan dip that recovers is not confirmed, and its recovery raises nothing
    dip = series([40, 50, 58, 44, 59])
    assert [(c.scan_id, c.severity) for c in evaluate_leaf(dip, newest_only=False)] == [("s3", "suspected")]


def test_confirm_scans_raises_only_confirmed_shrinks_later() -> None:
    rules = AlertRules(confirm_scans=1)
    assert evaluate_leaf(series([40, 60, 80, 95, 100, 80]), rules) == []
    (a,) = evaluate_leaf(series([40, 60, 80, 95, 100, 80, 81]), rules)
    assert a.severity == "confirmed" and a.scan_id == "s6" and a.evidence["current"]["scan_id"] == "s5"
    assert [p["scan_id"] for p in a.evidence["confirmed_by"]] == ["s6"]
    assert evaluate_leaf(series([40, 60, 80, 95, 100, 80, 99]), rules, newest_only=False) == []
    # only a trusted size confirms: after a drop to a partly hidden 50 mm, the trusted 82 mm does
    pts = series([40, 60, 80, 95, 100, 50, 82], flags={5: ("occluded",)})
    assert evaluate_leaf(pts[:6], rules) == []
    (b,) = evaluate_leaf(pts, rules)
    assert b.scan_id == "s6" and b.evidence["current"]["scan_id"] == "s5" and b.severity == "confirmed"
    with pytest.raises(ValueError, match="confirm_scans"):
        AlertRules(confirm_scans=-1)


def test_the_growth_status_of_a_shrunk_leaf_is_shrinking_with_the_model_from_before_the_drop() -> None:
    t = np.arange(9) * 7.0
    grown = list(logistic(t, 80.0, 0.12, 20.0))
    vals = [*grown[:7], grown[6] * 0.7, grown[6] * 0.71]  # a 30 % drop at s7, still low at s8
    pts = series(vals, sigma=0.5)
    st = growth_status(pts)
    assert st.status == "shrinking" and st.shrink is not None and st.shrink.severity == "confirmed"
    assert isinstance(st.model, LogisticModel) and st.model.n == 7  # the points before the drop
    assert st.model.final_size == pytest.approx(80.0, rel=0.05) and st.fitted_until == at(6)
    assert st.expected_mm == pytest.approx(float(logistic(np.array([56.0]), 80.0, 0.12, 20.0)[0]), rel=0.05)
    assert st.to_dict()["status"] == "shrinking"
    # a shrink seen after three sizes: no model before it ("model: not enough data"), still shrinking
    short = growth_status(series([30, 36, 40, 28, 28.5], sigma=0.5))
    assert short.status == "shrinking" and not short.model and short.model.reason == "too_few_points"
    # a leaf that grows back past its size before the drop is no longer shrinking; a healthy one grows
    assert growth_status(series([*vals, 80.0], sigma=0.5)).status != "shrinking"
    assert growth_status(series(grown[:6], sigma=0.5)).status == "growing"
    assert growth_status(series([50.0, 50.2, 49.9, 50.1], sigma=0.5)).status == "stable"
    assert growth_status(series([50.0])).status == "not_enough_data"


# --------------------------------------------------------------------------------------------- out of view


def _camera() -> CameraModel:
    # looking along +z from the origin, 400 x 200 px
    return CameraModel(fx=200.0, fy=200.0, cx=199.5, cy=99.5, width=400, height=200, pose=np.eye(4))


def _wall(cam: CameraModel, depth: float, hole: tuple[slice, slice] | None = None) -> np.ndarray:
    """The organized cloud of a corrugated wall about ``depth`` mm away, with a hole (NaN) where ``hole`` says."""
    v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(float)
    depth = depth + 40.0 * np.sin(u / 25.0)
    xyz = np.stack(
        [(u - cam.cx) / cam.fx * depth, (v - cam.cy) / cam.fy * depth, np.full_like(u, depth)], axis=2
    )
    if hole is not None:
        xyz[hole] = np.nan
    return xyz


def test_a_leaf_moved_out_of_the_frame_is_out_of_view_and_raises_no_disappearance() -> None:
    cam = _camera()
    xyz = _wall(cam, 800.0, hole=(slice(60, 140), slice(160, 240)))  # a hole in the wall around the centre
    places = np.array(
        [
            [0.0, 0.0, 500.0],  # in front of the wall, through the hole: nothing nearer, visible
            [600.0, 0.0, 500.0],  # x/z = 1.2 -> u = 440: right of the image
            [0.0, -400.0, 500.0],  # above it
            [0.0, 0.0, -100.0],  # behind the camera
            [-300.0, 0.0, 1000.0],  # inside the image, behind the wall: hidden
            [np.nan, 0.0, 500.0],  # unknown place: the rule alone decides
        ]
    )
    got = view_status(places, xyz, camera=cam)
    assert got == ["visible", "out_of_view", "out_of_view", "out_of_view", "hidden", "visible"]
    # without the camera, the projection comes from the grid itself (also read every n-th pixel)
    assert view_status(places, xyz) == got
    P = grid_projection(xyz[::2, ::2])
    assert P is not None
    q = P @ np.array([600.0, 0.0, 500.0, 1.0])
    assert q[0] / q[2] == pytest.approx(220.25, abs=0.3)  # its pixel 439.5 of 400 is 219.75 of 200
    assert view_status(places[:2], xyz, camera=cam, margin_px=45.0) == ["visible", "visible"]
    # the disappearance rule: nothing for a track out of view or hidden, the rule for a visible one
    assert evaluate_disappearance(5, 7, view="out_of_view") == []
    assert evaluate_disappearance(5, 7, view="hidden") == []
    (a,) = evaluate_disappearance(5, 7, view="visible", track_id="L3")
    assert a.evidence["view"] == "visible"
    assert len(evaluate_disappearance(5, 7, AlertRules(disappear_if_hidden=True), view="hidden")) == 1
    assert evaluate_disappearance(5, 7, AlertRules(disappear_if_hidden=True), view="out_of_view") == []
    # and a shrink is never judged across a scan without a size: the leaf out of view has no point there
    pts = [p for p in series([40, 50, 60, 61, 62]) if p.scan_id != "s3"]
    assert evaluate_leaf(pts, newest_only=False) == []


# --------------------------------------------------------------------------------------------- the rest


def test_noise_sized_drops_and_growing_leaves_raise_nothing() -> None:
    assert evaluate_leaf(series([50, 80, 100, 92], sigma=1.0)) == []  # 8 %: under 10 %
    assert evaluate_leaf(series([10, 20, 25, 22], sigma=2.0)) == []  # 12 %, but z 1.1
    rng = np.random.default_rng(0)
    t = np.arange(12) * 7.0
    for k in range(5):
        v = logistic(t, 110.0, 0.12, 30.0 + 3 * k) + rng.normal(0, 1.5, t.size)
        assert evaluate_leaf(series(list(v), sigma=1.5), newest_only=False) == []
    # with the leaf's own curve: a stalling leaf (grows slower than predicted) is no shrink
    v = list(logistic(np.arange(7) * 7.0, 120.0, 0.15, 25.0))
    assert evaluate_leaf(series([*v, v[-1] + 0.2], sigma=0.5)) == []


def test_the_leafs_own_curve_gives_its_expectation_with_enough_points() -> None:
    # a young leaf (its peers are mature and grow nothing) that stops growing at 55 % of its size: the curve
    # fitted to its 6 earlier sizes expects about 60 mm, 45 mm is 25 % below (8 % below its last size)
    t = np.arange(7) * 7.0
    v = list(logistic(t[:6], 110.0, 0.08, 42.0))
    pts = series([*v, v[-1] * 0.92], sigma=0.4)
    (a,) = evaluate_leaf(pts)
    assert a.evidence["growth"]["source"] == "curve" and a.evidence["drop_fraction"] > 0.15
    assert evaluate_leaf(pts, AlertRules(curve_min_points=7)) == []  # too few points: no curve, 8 %


def test_stored_rules_with_keys_of_removed_rules_still_load() -> None:
    # a farm's stored rules hold every field of their day (to_dict); the rules this redesign replaced,
    # and older switches, are ignored
    stored = {
        "width_drop_ratio": 0.5,
        "use_model_band": True,
        "band_min_points": 5,
        "band_min_drop_sigmas": 1.0,
        "lookback_mode": "mean",
        "soft_end_sigma_mm": 2.0,
        "trust_end_filled": True,
        "confirm_scans": 1,
        "sigma_factor": 3.0,
    }
    rules = AlertRules.from_dict(stored)
    assert rules == AlertRules(confirm_scans=1)
    assert not {"width_drop_ratio", "use_model_band", "lookback_mode"} & set(rules.to_dict())
    with pytest.raises(TypeError):
        AlertRules(width_drop_ratio=0.5)  # type: ignore[call-arg]


def test_rules_round_trip_and_validation() -> None:
    r = AlertRules(min_drop_fraction=0.15, shrink_min_z=5.0, send_suspected=False, overdue_days=10)
    assert AlertRules.from_dict(json.loads(json.dumps(r.to_dict()))) == r
    assert AlertRules.from_dict({}) == AlertRules()
    assert AlertRules.from_dict({"shrink_min_z": 3, "unknown": 1}).shrink_min_z == 3.0
    for bad in ({"min_drop_fraction": 1.5}, {"shrink_min_z": -1}, {"curve_min_points": 3}):
        with pytest.raises(ValueError):
            AlertRules.from_dict(bad)
    with pytest.raises(ValueError):
        AlertRules.from_dict({"send_suspected": "yes"})
    # the defaults the issue asks for
    assert (AlertRules().min_drop_fraction, AlertRules().shrink_min_z, AlertRules().corroborate_min_z) == (
        0.10,
        4.0,
        2.0,
    )


def test_peer_growth_takes_one_trusted_size_per_leaf_and_visit() -> None:
    a = series([10.0, 11.0, 12.1])
    b = series([20.0, 22.0, 24.2], flags={1: ("occluded",)})
    c = series([30.0, 33.0, 36.3], flags={2: ("ambiguous",)})
    pg = peer_growth({"a": a, "b": b, "c": c}, AlertRules(peer_min_leaves=1))
    assert [len(s.ratios) for s in pg.steps] == [2, 1]  # b is flagged in visit 1, c ambiguous in visit 2
    assert pg.factor(at(0), at(2)).value == pytest.approx(1.21)
    assert pg.factor(at(1), at(1)) == GrowthFactor()  # no step between


def test_views_of_one_visit_count_as_one_size_when_the_farm_says_so() -> None:
    times = [T0, T0 + timedelta(minutes=10), T0 + timedelta(minutes=25), T0 + timedelta(minutes=31)]
    assert visit_index(times, 30) == [0, 0, 0, 1]
    assert visit_index([T0, T0, times[1]], 0) == [0, 0, 1]
    week = [
        SeriesPoint("a", T0, 60.0, 1.0),
        SeriesPoint("b0", T0 + timedelta(days=7), 100.0, 1.2),
        SeriesPoint("b1", T0 + timedelta(days=7, minutes=10), 78.0, 1.5),  # a mask error
        SeriesPoint("b2", T0 + timedelta(days=7, minutes=20), 50.0, 0.8, ("occluded",)),
    ]
    (a,) = evaluate_leaf(week[:3], newest_only=False)  # scan by scan: b1 is a drop against b0
    assert a.scan_id == "b1" and a.evidence["previous"]["scan_id"] == "b0"
    rules = AlertRules(visit_minutes=60)
    assert [p.scan_id for p in one_per_visit(week, rules)] == ["a", "b0"]
    assert evaluate_leaf(week, rules, newest_only=False) == []
    (b,) = evaluate_leaf([*week, SeriesPoint("c0", T0 + timedelta(days=14), 70.0, 1.0)], rules)
    assert b.scan_id == "c0" and b.evidence["previous"]["scan_id"] == "b0"
    hidden = [replace(p, flags=("occluded",)) for p in week[1:]]
    assert visit_representative(hidden, rules).scan_id == "b0"  # no trusted view: the largest lower bound
    with pytest.raises(ValueError):
        AlertRules(visit_minutes=-1)


def test_an_ambiguous_link_raises_no_shrink_but_stays_a_reference() -> None:
    pts = series([60, 80, 100, 55], flags={3: ("ambiguous",)})
    assert pts[3].valid and evaluate_leaf(pts) == []
    (a,) = evaluate_leaf(pts, AlertRules(ignore_ambiguous=False))
    assert a.scan_id == "s3"
    (b,) = evaluate_leaf(series([60, 80, 100, 101, 80], flags={3: ("ambiguous",)}))
    assert b.scan_id == "s4" and b.evidence["previous"]["scan_id"] == "s3"


def test_lookback_catches_a_shrink_spread_over_two_scans() -> None:
    pts = series([40, 70, 90, 100, 93, 86], sigma=1.0)  # -7 %, then -7.5 %: each step under 10 %
    assert evaluate_leaf(pts, AlertRules(lookback_scans=1, curve_min_points=10)) == []
    (a,) = evaluate_leaf(pts, AlertRules(curve_min_points=10))
    assert a.evidence["previous"]["scan_id"] == "s3" and a.evidence["expected_mm"] == 100.0


def test_height_drop() -> None:
    (a,) = evaluate_height(series([300, 350, 400, 340], sigma=3.0))
    assert a.kind == "height_drop" and a.evidence["threshold_mm"] == pytest.approx(40.0)
    assert a.severity is None
    assert evaluate_height(series([300, 350, 400, 370], sigma=3.0)) == []
    assert evaluate_height(series([300, 350, 400, 300], sigma=3.0, flags={3: ("border",)})) == []


def test_disappearance_and_overdue() -> None:
    assert evaluate_disappearance(5, 6) == []
    (a,) = evaluate_disappearance(5, 7, scan_id="s7", track_id="L3")
    assert a.kind == "leaf_disappeared" and a.scan_id == "s7" and a.evidence["missed_scans"] == 2
    assert evaluate_disappearance(5, 7, AlertRules(disappear_after_scans=3)) == []
    assert evaluate_disappearance(5, 7, times_seen=1) == []
    (b,) = evaluate_disappearance(5, 7, times_seen=2, track_id="L4")
    assert b.evidence["times_seen"] == 2 and "L4" in b.message
    with pytest.raises(ValueError):
        AlertRules(disappear_min_observations=0)
    assert evaluate_overdue(T0, T0 + timedelta(days=8)) == []
    (o,) = evaluate_overdue(T0, T0 + timedelta(days=8, hours=1))
    assert o.kind == "overdue_scan" and o.evidence["days_since_last"] == pytest.approx(8 + 1 / 24, abs=1e-3)
    assert evaluate_overdue(T0.replace(tzinfo=None), (T0 + timedelta(days=9)).replace(tzinfo=None))
    assert evaluate_overdue(None, T0) == []


def test_valid_values_helper() -> None:
    t, v = valid_values(series([1, 2, 3], flags={1: ("occluded",)}))
    assert list(v) == [1.0, 3.0] and list(t) == [0.0, 14.0]


def test_wilting_needs_enough_leaflets_linked_by_the_droop_pass() -> None:
    assert evaluate_wilting(["L3", "L4"]) == []
    (a,) = evaluate_wilting(["L4", "L3", "L5", "L3"], scan_id="s9")
    assert a.kind == "leaf_wilting" and a.scan_id == "s9" and a.evidence["leaves"] == ["L3", "L4", "L5"]
    (b,) = evaluate_wilting(["L1", "L2", "L3"], captured_at=T0)
    assert "since the last scan on 2026-03-02" in b.message
    assert len(evaluate_wilting(["L1", "L2"], AlertRules(wilt_min_leaflets=2))) == 1
    assert evaluate_wilting(["L1", "L2", "L3", "L4"], AlertRules(wilt_min_leaflets=0)) == []
