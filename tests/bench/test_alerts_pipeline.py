"""The whole-pipeline alert benchmark's scoring on a hand-made season with known answers (the tracker runs
for real; detection and measurement are replaced by the detections they would give)."""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, datetime, timedelta

from bench.alerts_pipeline import (
    ScanRecord,
    Season,
    alerts_of,
    episodes,
    one_per_visit,
    parse_views,
    same_visit_alerts,
    score,
    track_season,
)
from service.core.alerts import AlertRules
from service.core.tracking import LeafDetection, TrackingParams

T0 = datetime(2026, 3, 2, 9, 0, tzinfo=UTC)
PLACES = {"A": (60.0, 0.0, 200.0), "B": (-60.0, 0.0, 260.0), "C": (0.0, 60.0, 320.0)}


def _season(
    lengths: dict[str, list[float]], flags: dict[tuple[str, int], tuple[str, ...]], events, true=None
) -> Season:
    true = true or lengths  # the true (projected) lengths: by default the measured ones
    recs = []
    for w in range(len(next(iter(lengths.values())))):
        dets, ids = [], []
        for k, (leaf, ls) in enumerate(lengths.items()):
            dets.append(
                LeafDetection(
                    index=k,
                    centroid_mm=PLACES[leaf],
                    normal=(0.0, 0.0, 1.0),
                    length_mm=ls[w],
                    width_mm=0.5 * ls[w],
                    flags=flags.get((leaf, w), ()),
                    axis=(1.0, 0.0, 0.0),
                )
            )
            ids.append(leaf)
        recs.append(
            ScanRecord(
                week=w,
                captured_at=T0 + timedelta(weeks=w),
                detections=dets,
                sigmas=[1.0] * len(dets),
                truth_ids=ids,
                visible=dict.fromkeys(lengths, 1.0),
                true_length={leaf: float(ls[w]) for leaf, ls in true.items()},
            )
        )
    return Season(seed=0, plants={"P01": recs}, events=events)


def test_a_true_shrink_a_false_dip_and_a_flagged_shrink_are_scored_as_such():
    measured = {"A": [50, 52, 53, 36, 37], "B": [60, 61, 62, 50, 62], "C": [40, 41, 42, 30, 30]}
    flags = {("C", 3): ("occluded",), ("C", 4): ("border",)}
    events = {"A": [(3, 3, 0.3)], "C": [(3, 3, 0.3)]}
    season = _season(measured, flags, events)
    series = track_season(season, TrackingParams())
    assert sorted(len(v) for v in series.values()) == [5, 5, 5]  # three tracks, one per leaf
    r = score(season, series, AlertRules(), min_visible=0.8)
    # A's shrink (its width drops with it: confirmed at once; the scan after updates the same alert) and B's
    # dip (a healthy leaf measured smaller, width too: a confirmed false alert); C is hidden, then cut off
    assert (r.tp, r.tp_c, r.fp_c) == (1, 1, 1) and dict(r.fp) == {"measured": 1}
    assert len(r.false_alerts) == 1 and r.false_alerts[0].startswith("measured (confirmed): P01-w3 ")
    assert r.false_alerts[0].endswith("[w0 B 60.0, w1 B 61.0, w2 B 62.0, w3 B 50.0]")
    assert (r.events, r.found, r.found_c) == (2, 1, 1) and dict(r.missed) == {"flagged": 1}
    assert r.precision == 0.5 and r.recall == 0.5 and r.precision_c == 0.5 and r.recall_c == 0.5
    assert (r.events_clear, r.found_clear) == (2, 1)  # both events' true lengths fell by >= 10 %
    # a shrink that growth hides (A's true length 53 -> 50 mm, 6 %) counts in the recall, not as detectable
    true = {"A": [50, 52, 53, 50, 51], "B": [60, 61, 62, 62, 62], "C": [40, 41, 42, 30, 30]}
    rt = score(_season(measured, flags, events, true=true), series, AlertRules(), min_visible=0.8)
    assert (rt.events, rt.found, rt.events_clear, rt.found_clear) == (2, 1, 1, 0)
    # with confirm_scans the dip raises nothing and A's shrink comes a scan later, still a hit
    r1 = score(season, series, AlertRules(confirm_scans=1), min_visible=0.8)
    assert r1.tp == r1.tp_c == 1 and sum(r1.fp.values()) == 0 and r1.found == 1
    # the episodes: candidates of one leaf within two of its points are one alert
    assert [
        len(e) for e in episodes(alerts_of(series, AlertRules())[_track_of(series, "A")], _order(series, "A"))
    ] == [2]


def _track_of(series, leaf):
    return next(t for t, pts in series.items() if pts[0].truth == leaf)


def _order(series, leaf):
    return {p.sp.scan_id: k for k, p in enumerate(series[_track_of(series, leaf)])}


def test_the_bench_runs_the_real_pipeline_and_catches_the_guaranteed_shrink(capsys):
    """One small simulated season through the simulator's masks, `measure`, the tracker and the rules: the
    season's guaranteed 30 % shrink is alerted, and nothing else."""
    from bench.alerts_pipeline import main

    argv = ["--seeds", "1", "--plants", "1", "--weeks", "3", "--width", "480", "--detector", "truth"]
    assert main([*argv, "--exact-frame", "--no-progress"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert "confirmed+suspected: precision 1.000 (1/1) recall 1.000 (1/1)" in last, last
    assert "confirmed: precision 1.000 (1/1) recall 1.000 (1/1)" in last and "detectable 1.000 (1/1)" in last
    assert (
        "scans with a track out_of_view" in last and "false alerts per 1000 healthy leaf-weeks 0.00" in last
    )


def test_several_views_are_one_visit_and_a_leaf_hidden_in_one_is_judged_from_the_other():
    """Two views a week: C is hidden in the first view from the week before its shrink on but seen whole in
    the second, so its shrink is found; the views of a week share the tracker's scan index and the rules
    get one size per track and week."""
    measured = {"A": [50, 52, 53, 36, 37], "B": [60, 61, 62, 62, 62], "C": [40, 41, 42, 30, 30]}
    events = {"A": [(3, 3, 0.3)], "C": [(3, 3, 0.3)]}
    one = _season(measured, {("C", w): ("occluded",) for w in (2, 3, 4)}, events)
    alone = score(one, one_per_visit(track_season(one, TrackingParams()), AlertRules()), AlertRules(), 0.8)
    assert (alone.events, alone.found) == (2, 1) and dict(alone.missed) == {"flagged": 1}
    recs = []
    for r in one.plants["P01"]:
        seen = replace(  # the second view, 20 minutes later: C unflagged, a little less well measured
            r,
            captured_at=r.captured_at + timedelta(minutes=20),
            detections=[replace(d, flags=()) for d in r.detections],
            sigmas=[1.5] * len(r.detections),
            view=1,
        )
        recs += [r, seen]
    two = Season(seed=0, plants={"P01": recs}, events=events)
    series = track_season(two, TrackingParams())
    assert sorted(len(v) for v in series.values()) == [10, 10, 10]  # both views linked to the same tracks
    visits = one_per_visit(series, AlertRules())
    assert sorted(len(v) for v in visits.values()) == [5, 5, 5]
    # of two usable sizes the smaller sigma's (view 0) is kept; C's hidden weeks take view 1's
    c = next(v for v in visits.values() if v[0].truth == "C")
    assert [p.sp.scan_id for p in c] == ["P01-w0", "P01-w1", "P01-w2v1", "P01-w3v1", "P01-w4v1"]
    r = score(two, visits, AlertRules(), min_visible=0.8)
    assert (r.events, r.found) == (2, 2) and sum(r.fp.values()) == 0
    # taken view by view, the same views raise no alert between two views of one visit ...
    assert same_visit_alerts(series, AlertRules())[1] == 0
    # ... until one view measures B a fifth shorter than the other view of its visit did
    b = recs[5].detections[1]  # week 2, view 1
    recs[5] = replace(
        recs[5],
        detections=[
            *recs[5].detections[:1],
            replace(b, length_mm=49.6, width_mm=24.8),
            *recs[5].detections[2:],
        ],
    )
    n_all, n_same = same_visit_alerts(
        track_season(Season(0, {"P01": recs}, events), TrackingParams()), AlertRules()
    )
    assert n_same == 1 and n_all > n_same
    assert parse_views("") == [(-90.0, 50.0)] and parse_views("-90:50,90") == [(-90.0, 50.0), (90.0, 50.0)]
