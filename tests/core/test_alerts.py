"""Alert rules on crafted series with known answers."""

from __future__ import annotations

import json
from dataclasses import replace
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from service.core.alerts import (
    AlertRules,
    SeriesPoint,
    evaluate_disappearance,
    evaluate_height,
    evaluate_leaf,
    evaluate_overdue,
    one_per_visit,
    valid_values,
    visit_index,
    visit_representative,
)
from service.core.growth import logistic

T0 = datetime(2026, 3, 2, 9, 0, tzinfo=UTC)


def series(
    values: list[float], sigma: float = 1.0, flags: dict[int, tuple[str, ...]] | None = None
) -> list[SeriesPoint]:
    return [
        SeriesPoint(f"s{i}", T0 + timedelta(days=7 * i), float(v), sigma, (flags or {}).get(i, ()))
        for i, v in enumerate(values)
    ]


def test_clean_shrink_raises_with_evidence() -> None:
    pts = series([40, 60, 80, 95, 100, 82])
    (a,) = evaluate_leaf(pts)
    assert a.kind == "leaf_shrink" and a.scan_id == "s5"
    ev = a.evidence
    assert ev["rule"] == "drop"
    assert ev["previous"]["scan_id"] == "s4" and ev["current"]["value_mm"] == 82.0
    assert ev["drop_mm"] == pytest.approx(18.0) and ev["threshold_mm"] == pytest.approx(10.0)
    assert ev["current"]["captured_at"].startswith("2026-04-06")
    json.dumps(a.to_dict())  # JSON-ready
    assert "100.0" in a.message and "82.0" in a.message


def _with_widths(pts: list[SeriesPoint], widths: list[float]) -> list[SeriesPoint]:
    from dataclasses import replace

    return [replace(p, width_mm=float(w)) for p, w in zip(pts, widths, strict=True)]


def test_a_shorter_leaf_must_be_narrower_too() -> None:
    lengths = [40, 60, 80, 95, 100, 80]  # -20 % at s5
    # curling: the width drops with the length (-15 % >= 0.5 x 20 %): raised, the width in the evidence
    (a,) = evaluate_leaf(_with_widths(series(lengths), [20, 30, 40, 46, 50, 42.5]))
    assert a.evidence["width_drop_fraction"] == pytest.approx(0.15)
    assert a.evidence["current"]["width_mm"] == 42.5 and a.evidence["width_drop_ratio"] == 0.5
    assert a.message.endswith("; width 50.0 -> 42.5 mm")
    # the same length drop with the width unchanged (a mask that lost the leaf's tip): nothing ...
    steady = _with_widths(series(lengths), [20, 30, 40, 46, 50, 50])
    assert evaluate_leaf(steady) == []
    # ... and a width that fell by less than half the length's fraction (9 % < 10 %) is not enough
    assert evaluate_leaf(_with_widths(series(lengths), [20, 30, 40, 46, 50, 45.5])) == []
    # the farm can turn the corroboration off (length alone), and a series without widths is judged
    # on its length (the rule on measurement series, bench/alerts.py)
    (b,) = evaluate_leaf(steady, AlertRules(width_drop_ratio=0.0))
    assert "width_drop_fraction" in b.evidence and b.evidence["width_drop_ratio"] == 0.0
    (c,) = evaluate_leaf(series(lengths))
    assert "width_drop_fraction" not in c.evidence
    # the below-band rule obeys it too: a leaf well under its growth model, the same width, raises nothing
    t = np.arange(8) * 7.0
    grown = list(logistic(t, 100.0, 0.15, 20.0))
    low = [*grown[:-1], grown[-1] * 0.93]  # 7 % drop: under min_drop_fraction, under the band
    rules = AlertRules(min_drop_fraction=0.10, sigma_factor=1.0)
    assert [x.evidence["rule"] for x in evaluate_leaf(series(low, sigma=0.3), rules)] == ["below_band"]
    same_width = _with_widths(series(low, sigma=0.3), [0.5 * v for v in grown[:-1]] + [0.5 * grown[-2]])
    assert evaluate_leaf(same_width, rules) == []
    with pytest.raises(ValueError, match="width_drop_ratio"):
        AlertRules(width_drop_ratio=-0.1)


def test_lookback_reference_uses_the_mean_width() -> None:
    # a shrink over two scans (-6 % then -8.5 %): caught against the mean of the last two, whose width
    # (the mean width) must have dropped too
    lengths = [60, 80, 100, 94, 86]
    (a,) = evaluate_leaf(_with_widths(series(lengths), [30, 40, 50, 47, 43]))
    assert a.evidence["previous"]["scan_id"] == "s2+s3" and a.evidence["previous"]["width_mm"] == 48.5
    assert evaluate_leaf(_with_widths(series(lengths), [30, 40, 50, 50, 50])) == []


def test_noise_sized_drop_does_not_raise() -> None:
    # 8 % drop < 10 %: no alert; a 12 % drop with huge sigmas: under 3 sigma, no alert
    assert evaluate_leaf(series([50, 80, 100, 92], sigma=1.0), AlertRules(use_model_band=False)) == []
    assert evaluate_leaf(series([10, 20, 25, 22], sigma=2.0)) == []  # 3 mm drop vs 3*2.83 mm
    # growing leaf with measurement noise: never raises
    rng = np.random.default_rng(0)
    t = np.arange(12) * 7.0
    v = logistic(t, 110.0, 0.12, 30.0) + rng.normal(0, 1.5, t.size)
    assert evaluate_leaf(series(list(v), sigma=1.5), newest_only=False) == []


def test_occluded_or_border_drop_does_not_raise() -> None:
    for flag in ("occluded", "border", "too_few_points", "fit_failed", "end_filled", "drooped"):
        pts = series([60, 80, 100, 55], flags={3: (flag,)})
        assert evaluate_leaf(pts) == []
    # the flagged point is also never the "previous": 100 -> (occluded 55) -> 101: nothing
    pts = series([60, 80, 100, 55, 101], flags={3: ("occluded",)})
    assert evaluate_leaf(pts) == []
    # ... and a real shrink after a flagged point compares with the last valid one
    pts = series([60, 80, 100, 55, 85], flags={3: ("occluded",)})
    (a,) = evaluate_leaf(pts)
    assert a.evidence["previous"]["scan_id"] == "s2" and a.evidence["skipped_invalid_scans"] == ["s3"]
    # NaN value is invalid too
    assert evaluate_leaf(series([60, 80, 100, float("nan")])) == []


def test_soft_end_and_end_filled_lengths() -> None:
    # an observation whose mask stops inside a surface at an end ("soft_end") is a valid size with its
    # own sigma: 100 -> 85 mm (15 %) with 1 mm sigmas raises
    (a,) = evaluate_leaf(series([60, 80, 100, 85], flags={3: ("soft_end",)}))
    assert a.scan_id == "s3" and a.evidence["current"]["sigma_mm"] == pytest.approx(1.0)
    # a length the fill placed at an end ("end_filled") is never taken: neither as the newest value ...
    ef = ("end_filled",)
    assert evaluate_leaf(series([60, 80, 100, 70], flags={3: ef})) == []
    # ... nor as the previous one: it is skipped and listed
    (a,) = evaluate_leaf(series([60, 80, 100, 99, 70], flags={3: ef}))
    assert a.evidence["previous"]["scan_id"] == "s2" and a.evidence["skipped_invalid_scans"] == ["s3"]


def test_stored_rules_with_keys_of_removed_switches_still_load() -> None:
    # a farm's stored rules may still hold the keys of switches that no longer exist: they are ignored
    stored = {"soft_end_sigma_mm": 2.0, "trust_end_filled": True, "confirm_scans": 1}
    rules = AlertRules.from_dict(stored)
    assert rules == AlertRules(confirm_scans=1)
    assert "soft_end_sigma_mm" not in rules.to_dict() and "trust_end_filled" not in rules.to_dict()
    with pytest.raises(TypeError):
        AlertRules(trust_end_filled=True)  # type: ignore[call-arg]


def test_views_of_one_visit_count_as_one_size_when_the_farm_says_so() -> None:
    # a visit starts at the first scan more than visit_minutes after the previous visit's start
    at = [T0, T0 + timedelta(minutes=10), T0 + timedelta(minutes=25), T0 + timedelta(minutes=31), T0]
    assert visit_index(at[:4], 30) == [0, 0, 0, 1]
    assert visit_index([T0, T0, at[1]], 0) == [0, 0, 1]  # 0: only scans at the same instant share one
    # week 1's three views: 100 mm, a 78 mm view (a mask error) and one hidden behind a nearer leaf
    week = [
        SeriesPoint("a", T0, 60.0, 1.0),
        SeriesPoint("b0", T0 + timedelta(days=7), 100.0, 1.2),
        SeriesPoint("b1", T0 + timedelta(days=7, minutes=10), 78.0, 1.5),
        SeriesPoint("b2", T0 + timedelta(days=7, minutes=20), 50.0, 0.8, ("occluded",)),
    ]
    (a,) = evaluate_leaf(week, newest_only=False)  # scan by scan: b1 is a shrink against b0
    assert a.scan_id == "b1" and a.evidence["previous"]["scan_id"] == "b0"
    rules = AlertRules(visit_minutes=60)
    assert [p.scan_id for p in one_per_visit(week, rules)] == ["a", "b0"]  # the trusted one, smallest sigma
    assert evaluate_leaf(week, rules, newest_only=False) == []
    # the visit is judged against the last one: a shrink the next week is still raised, about its scan
    nxt = [*week, SeriesPoint("c0", T0 + timedelta(days=14), 70.0, 1.0)]
    (a,) = evaluate_leaf(nxt, rules)
    assert a.scan_id == "c0" and a.evidence["previous"]["scan_id"] == "b0"
    # no trusted view: the newest one stands for the visit (it raises nothing)
    hidden = [replace(p, flags=("occluded",)) for p in week[1:]]
    assert visit_representative(hidden, rules).scan_id == "b2"
    assert AlertRules.from_dict({"visit_minutes": 60}).visit_minutes == 60
    with pytest.raises(ValueError):
        AlertRules(visit_minutes=-1)


def test_ambiguous_link_raises_no_shrink_but_stays_a_valid_size() -> None:
    # the tracker linked the 55 mm observation to this leaf against the geometry ("ambiguous"): the drop
    # may be another leaf's size, so no alert; the size still counts as the next drop's reference
    pts = series([60, 80, 100, 55], flags={3: ("ambiguous",)})
    assert pts[3].valid and evaluate_leaf(pts) == []
    (a,) = evaluate_leaf(pts, AlertRules(ignore_ambiguous=False))
    assert a.scan_id == "s3"
    pts = series([60, 80, 100, 101, 80], flags={3: ("ambiguous",)})
    (a,) = evaluate_leaf(pts)
    assert a.scan_id == "s4" and a.evidence["previous"]["scan_id"] == "s3"
    # with confirm_scans the drop's own point is judged: ambiguous, nothing
    pts = series([60, 80, 100, 55, 56], flags={3: ("ambiguous",)})
    assert evaluate_leaf(pts, AlertRules(confirm_scans=1)) == []
    assert AlertRules.from_dict({"ignore_ambiguous": False}).ignore_ambiguous is False


def test_below_band_raises_when_drop_under_ten_percent() -> None:
    t = np.arange(8) * 7.0
    v = list(logistic(t, 100.0, 0.15, 20.0) + np.random.default_rng(1).normal(0, 0.5, t.size))
    prev = v[-1]
    v.append(prev * 0.93)  # 7 % shrink: below the 10 % rule, far below the model band
    pts = series(v, sigma=0.5)
    (a,) = evaluate_leaf(pts)
    assert a.evidence["rule"] == "below_band"
    assert a.evidence["band"]["lo_mm"] > v[-1]
    assert a.evidence["band"]["predicted_mm"] == pytest.approx(100.0, abs=2.0)
    assert evaluate_leaf(pts, AlertRules(use_model_band=False)) == []
    # too few earlier points for a model: nothing
    assert evaluate_leaf(pts[-4:]) == []


def test_below_band_needs_an_actual_drop() -> None:
    # a leaf that stalls (grows slower than the model predicts) is not a shrink
    t = np.arange(7) * 7.0
    v = list(logistic(t, 120.0, 0.15, 25.0))
    v.append(v[-1] + 0.2)
    assert evaluate_leaf(series(v, sigma=0.5)) == []


def test_whole_series_mode_finds_each_event_once() -> None:
    v = [30, 50, 70, 85, 95, 80, 80, 81, 60]
    got = evaluate_leaf(series(v), newest_only=False)
    assert [a.scan_id for a in got] == ["s5", "s8"]
    assert evaluate_leaf(series(v))[0].scan_id == "s8"


def test_height_drop() -> None:
    (a,) = evaluate_height(series([300, 350, 400, 340], sigma=3.0))
    assert a.kind == "height_drop" and a.evidence["threshold_mm"] == pytest.approx(40.0)
    assert evaluate_height(series([300, 350, 400, 370], sigma=3.0)) == []
    assert evaluate_height(series([300, 350, 400, 300], sigma=3.0, flags={3: ("border",)})) == []


def test_disappearance_and_overdue() -> None:
    assert evaluate_disappearance(5, 6) == []
    (a,) = evaluate_disappearance(5, 7, scan_id="s7", track_id="L3")
    assert a.kind == "leaf_disappeared" and a.scan_id == "s7" and a.evidence["missed_scans"] == 2
    assert evaluate_disappearance(5, 7, AlertRules(disappear_after_scans=3)) == []
    # a track seen only once (a stray detection) is not missed; twice or more it is
    assert evaluate_disappearance(5, 7, times_seen=1) == []
    (b,) = evaluate_disappearance(5, 7, times_seen=2, track_id="L4")
    assert b.evidence["times_seen"] == 2 and "L4" in b.message
    assert len(evaluate_disappearance(5, 7, AlertRules(disappear_min_observations=1), times_seen=1)) == 1
    with pytest.raises(ValueError):
        AlertRules(disappear_min_observations=0)
    last = T0
    assert evaluate_overdue(last, T0 + timedelta(days=8)) == []
    (o,) = evaluate_overdue(last, T0 + timedelta(days=8, hours=1))
    assert o.kind == "overdue_scan" and o.evidence["days_since_last"] == pytest.approx(8 + 1 / 24, abs=1e-3)
    # naive datetimes are UTC
    assert evaluate_overdue(last.replace(tzinfo=None), (T0 + timedelta(days=9)).replace(tzinfo=None))
    assert evaluate_overdue(None, T0) == []


def test_rules_round_trip_and_validation() -> None:
    r = AlertRules(min_drop_fraction=0.15, sigma_factor=2.5, use_model_band=False, overdue_days=10)
    d = json.loads(json.dumps(r.to_dict()))
    assert AlertRules.from_dict(d) == r
    assert AlertRules.from_dict({}) == AlertRules()
    assert AlertRules.from_dict({"sigma_factor": 4, "unknown": 1}).sigma_factor == 4.0
    with pytest.raises(ValueError):
        AlertRules.from_dict({"min_drop_fraction": 1.5})
    with pytest.raises(ValueError):
        AlertRules.from_dict({"use_model_band": "yes"})


def test_valid_values_helper() -> None:
    t, v = valid_values(series([1, 2, 3], flags={1: ("occluded",)}))
    assert list(v) == [1.0, 3.0] and list(t) == [0.0, 14.0]


def test_lookback_catches_a_shrink_spread_over_two_scans() -> None:
    pts = series([40, 70, 90, 100, 93, 86], sigma=1.0)  # -7 %, then -7.5 %: each step under 10 %
    assert evaluate_leaf(pts, AlertRules(use_model_band=False, lookback_scans=1)) == []
    (a,) = evaluate_leaf(pts, AlertRules(use_model_band=False))
    assert a.evidence["previous"]["scan_id"] == "s3+s4" and a.evidence["drop_mm"] == pytest.approx(10.5)
    (b,) = evaluate_leaf(pts, AlertRules(use_model_band=False, lookback_scans=2, lookback_mode="max"))
    assert b.evidence["previous"]["scan_id"] == "s3" and b.evidence["drop_mm"] == pytest.approx(14.0)
    with pytest.raises(ValueError):
        AlertRules(lookback_mode="median")


def test_confirm_scans_waits_for_the_next_valid_scan() -> None:
    rules = AlertRules(confirm_scans=1, use_model_band=False)
    # the drop alone raises nothing yet; the next scan that stays low raises it, about that scan
    assert evaluate_leaf(series([40, 60, 80, 95, 100, 80]), rules) == []
    (a,) = evaluate_leaf(series([40, 60, 80, 95, 100, 80, 81]), rules)
    assert a.scan_id == "s6" and a.evidence["current"]["scan_id"] == "s5"
    assert a.evidence["previous"]["scan_id"] == "s4"
    assert [p["scan_id"] for p in a.evidence["confirmed_by"]] == ["s6"]
    assert "still 81.0 mm" in a.message
    json.dumps(a.to_dict())
    # a one-scan dip (a mask error, a wilting leaf that recovers) is never raised
    assert evaluate_leaf(series([40, 60, 80, 95, 100, 80, 99]), rules, newest_only=False) == []
    # a flagged scan in between is skipped: the next valid one confirms
    pts = series([40, 60, 80, 95, 100, 80, 50, 82], flags={6: ("occluded",)})
    (b,) = evaluate_leaf(pts, rules)
    assert b.scan_id == "s7" and b.evidence["current"]["scan_id"] == "s5"
    # the default (0) raises on the drop itself, as before
    (c,) = evaluate_leaf(series([40, 60, 80, 95, 100, 80]), AlertRules(use_model_band=False))
    assert c.scan_id == "s5" and "confirmed_by" not in c.evidence
    with pytest.raises(ValueError, match="confirm_scans"):
        AlertRules(confirm_scans=-1)
    assert AlertRules.from_dict({"confirm_scans": 2}).confirm_scans == 2


def test_wilting_needs_enough_leaflets_linked_by_the_droop_pass() -> None:
    from service.core.alerts import evaluate_wilting

    assert evaluate_wilting(["L3", "L4"]) == []  # default: 3 leaflets
    (a,) = evaluate_wilting(["L4", "L3", "L5", "L3"], scan_id="s9")
    assert a.kind == "leaf_wilting" and a.scan_id == "s9"
    assert a.evidence["leaves"] == ["L3", "L4", "L5"] and a.evidence["n_leaflets"] == 3
    assert "L3, L4, L5" in a.message and "wilting" in a.message
    (b,) = evaluate_wilting(["L1", "L2", "L3"], captured_at=T0)
    assert "since the last scan on 2026-03-02" in b.message
    json.dumps(a.to_dict())
    assert len(evaluate_wilting(["L1", "L2"], AlertRules(wilt_min_leaflets=2))) == 1
    assert evaluate_wilting(["L1", "L2", "L3", "L4"], AlertRules(wilt_min_leaflets=0)) == []  # off
    with pytest.raises(ValueError, match="wilt_min_leaflets"):
        AlertRules(wilt_min_leaflets=-1)
