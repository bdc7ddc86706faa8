"""Leaf tracking across weekly scans on a truth-known toy plant (fixed seeds)."""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np
import pytest

from service.core.tracking import (
    LeafDetection,
    LocalMotionParams,
    PairParams,
    PoseParams,
    PositionParams,
    TrackingParams,
    TrackState,
    estimate_rigid_transform,
    rotation_angle_deg,
    track_scan,
    updated_tracks,
)
from service.core.types import LeafMeasurement

# ----------------------------------------------------------------------------------------------------
# truth-like generator: leaves on a stem (phyllotaxis), logistic growth, pose jitter, pruning, misses


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = math.radians(deg)
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def _unit(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=float) / float(np.linalg.norm(v))


@dataclass
class ToyScan:
    week: int
    detections: list[LeafDetection]
    truth: list[int]  # true leaf id per detection (same order)
    pose: np.ndarray  # (4, 4) true world -> scan frame jitter


def toy_season(
    seed: int,
    *,
    weeks: int = 10,
    n_leaves: int = 14,
    jitter_mm: float = 10.0,
    jitter_deg: float = 2.0,
    pivot_mm: tuple[float, float, float] = (0.0, -450.0, 300.0),
    miss_rate: float = 0.03,
    prune: dict[int, list[int]] | None = None,
    force_miss: dict[int, list[int]] | None = None,
    pos_noise_mm: float = 1.5,
    size_noise: float = 0.03,
    internode_mm: float = 20.0,
) -> Iterator[ToyScan]:
    """Weekly scans of one plant. Leaf k emerges at week 0.8 k; lengths grow logistically to 60-140 mm;
    leaves sit on a growing stem at 137.5 degree steps and move outward/upward as they grow. Each scan
    is seen through an independent rigid pose jitter (uniform +-jitter_mm per axis, +-jitter_deg about
    a random axis through ``pivot_mm``, e.g. the camera). ``prune`` {week: [leaf ids]} removes leaves
    from that week on; ``force_miss`` {week: [leaf ids]} hides them in that week only."""
    rng = np.random.default_rng(seed)
    lmax = rng.uniform(60, 140, n_leaves)
    emerge = 0.8 * np.arange(n_leaves) - 3.0  # some leaves exist at week 0
    az0 = np.radians(137.5) * np.arange(n_leaves) + rng.normal(0, 0.1, n_leaves)
    tilt = np.radians(rng.uniform(25, 50, n_leaves))
    pruned: set[int] = set()
    pivot = np.array(pivot_mm)
    for week in range(weeks):
        for k in (prune or {}).get(week, []):
            pruned.add(k)
        R = _rot(rng.normal(size=3), rng.uniform(-jitter_deg, jitter_deg))
        t = rng.uniform(-jitter_mm, jitter_mm, 3)
        pose = np.eye(4)
        pose[:3, :3] = R
        pose[:3, 3] = pivot - R @ pivot + t
        dets: list[LeafDetection] = []
        truth: list[int] = []
        order = rng.permutation(n_leaves)  # detection order carries no identity
        for k in order.tolist():
            age = week - emerge[k]
            if age < 0 or k in pruned:
                continue
            length = lmax[k] / (1 + math.exp(-0.9 * (age - 2.5)))
            if length < 12:
                continue
            if k in (force_miss or {}).get(week, []) or rng.random() < miss_rate:
                continue
            z = internode_mm * k + 2.0 * min(age, 4.0) + 0.15 * length
            r = 8 + 0.45 * length
            az = az0[k]
            c = np.array([r * math.cos(az), r * math.sin(az), z])
            n = np.array(
                [math.sin(tilt[k]) * math.cos(az), math.sin(tilt[k]) * math.sin(az), math.cos(tilt[k])]
            )
            c_obs = pose[:3, :3] @ c + pose[:3, 3] + rng.normal(0, pos_noise_mm, 3)
            n_obs = pose[:3, :3] @ (n + rng.normal(0, 0.06, 3))
            n_obs /= np.linalg.norm(n_obs)
            if rng.random() < 0.5:
                n_obs = -n_obs  # plane normals have no meaningful sign
            L = length * (1 + rng.normal(0, size_noise))
            W = 0.6 * length * (1 + rng.normal(0, size_noise))
            dets.append(
                LeafDetection(
                    index=len(dets),
                    centroid_mm=(float(c_obs[0]), float(c_obs[1]), float(c_obs[2])),
                    normal=(float(n_obs[0]), float(n_obs[1]), float(n_obs[2])),
                    length_mm=float(L),
                    width_mm=float(W),
                    valid=True,
                )
            )
            truth.append(k)
        yield ToyScan(week, dets, truth, pose)


@dataclass
class SeasonRun:
    link_accuracy: float
    purity_accuracy: float
    n_obs: int
    tracks: list[TrackState]
    track_truth: dict[str, list[int]]  # track id -> true leaf ids of its observations
    results: list


def run_season(scans: Iterator[ToyScan], params: TrackingParams | None = None) -> SeasonRun:
    """Track a whole season; score links (each observation joins the track whose previous observation
    was the same true leaf, or starts a new track when the leaf is new) and majority purity."""
    counter = itertools.count()
    tracks: list[TrackState] = []
    last_truth: dict[str, int] = {}
    seen_leaves: set[int] = set()
    track_truth: dict[str, list[int]] = {}
    good = total = 0
    results = []
    for s_i, scan in enumerate(scans):
        res = track_scan(tracks, scan.detections, scan_index=s_i, params=params)
        results.append(res)
        new_of: dict[int, str] = {}  # detection index -> its new track
        tracks = updated_tracks(
            tracks, scan.detections, res, new_id=lambda i, b=new_of: b.setdefault(i, f"t{next(counter)}")
        )
        for a in res.assignments:
            true_leaf = scan.truth[a.detection_index]
            tid = a.track_id if a.track_id is not None else new_of[a.detection_index]
            if s_i > 0:
                total += 1
                if a.track_id is None:
                    good += true_leaf not in seen_leaves
                else:
                    good += last_truth.get(a.track_id) == true_leaf
            last_truth[tid] = true_leaf
            track_truth.setdefault(tid, []).append(true_leaf)
            seen_leaves.add(true_leaf)
    pure = sum(max(v.count(x) for x in set(v)) for v in track_truth.values())
    n_obs = sum(len(v) for v in track_truth.values())
    return SeasonRun(good / max(total, 1), pure / max(n_obs, 1), n_obs, tracks, track_truth, results)


# ----------------------------------------------------------------------------------------------------


def test_identities_kept_under_jitter_and_growth() -> None:
    accs = []
    for seed in range(3):
        run = run_season(toy_season(seed, jitter_mm=10, jitter_deg=2, miss_rate=0.0))
        accs.append(run.link_accuracy)
        # one track per true leaf: no duplicates, no merges
        assert sorted(v[0] for v in run.track_truth.values()) == sorted(
            {x for v in run.track_truth.values() for x in v}
        )
    assert min(accs) >= 0.97, accs


def test_jitter_hard_mode_still_mostly_right() -> None:
    run = run_season(toy_season(7, jitter_mm=15, jitter_deg=3, miss_rate=0.03))
    assert run.link_accuracy >= 0.93
    assert run.purity_accuracy >= 0.93


def test_estimated_transform_recovers_pose_jitter() -> None:
    scans = list(toy_season(3, weeks=6, jitter_mm=12, jitter_deg=2.5, miss_rate=0.0, pos_noise_mm=0.5))
    a, b = scans[4], scans[5]
    common = sorted(set(a.truth) & set(b.truth))
    src = np.array([a.detections[a.truth.index(k)].centroid_mm for k in common])
    dst = np.array([b.detections[b.truth.index(k)].centroid_mm for k in common])
    # shuffle the detections: correspondences are not given
    perm = np.random.default_rng(0).permutation(len(dst))
    T, n_in = estimate_rigid_transform(src, dst[perm])
    true_rel = b.pose @ np.linalg.inv(a.pose)
    assert rotation_angle_deg(T[:3, :3] @ true_rel[:3, :3].T) < 1.5
    # displacement error at the plant (growth between weeks is not rigid: allow a few mm)
    err = np.linalg.norm(
        (src @ T[:3, :3].T + T[:3, 3]) - (src @ true_rel[:3, :3].T + true_rel[:3, 3]), axis=1
    )
    assert np.median(err) < 4.0
    assert n_in >= len(common) - 2


def test_new_leaves_start_new_tracks_and_pruned_become_inactive() -> None:
    run = run_season(toy_season(11, weeks=10, miss_rate=0.0, prune={6: [0, 1, 2]}))
    assert run.link_accuracy >= 0.97
    by_leaf = {v[0]: tid for tid, v in run.track_truth.items()}
    final = {t.track_id: t for t in run.tracks}
    for k in (0, 1, 2):
        t = final[by_leaf[k]]
        assert t.status == "inactive"
        assert t.last_seen_scan == 5
        assert run.track_truth[by_leaf[k]] == [k] * len(run.track_truth[by_leaf[k]])  # never re-used
    assert all(final[by_leaf[k]].status == "active" for k in by_leaf if k >= 3 and k in by_leaf)


def test_single_missed_detection_stays_active_and_relinks() -> None:
    scans = list(toy_season(5, weeks=8, miss_rate=0.0, force_miss={4: [3]}))
    counter = itertools.count()
    tracks: list[TrackState] = []
    tid_of_3 = None
    for i, scan in enumerate(scans):
        res = track_scan(tracks, scan.detections, scan_index=i)
        tracks = updated_tracks(tracks, scan.detections, res, new_id=lambda _i: f"t{next(counter)}")
        if i == 3:
            tid_of_3 = res.track_of(scan.truth.index(3))
        if i == 4:
            assert tid_of_3 in res.unmatched_tracks
            st = {t.track_id: t for t in tracks}[tid_of_3]
            assert st.status == "active" and st.last_seen_scan == 3
        if i == 5:
            assert res.track_of(scan.truth.index(3)) == tid_of_3
    assert tid_of_3 is not None


def test_reactivation_after_long_absence() -> None:
    scans = list(toy_season(9, weeks=9, miss_rate=0.0, force_miss={3: [4], 4: [4], 5: [4]}))
    counter = itertools.count()
    tracks: list[TrackState] = []
    tid = None
    for i, scan in enumerate(scans):
        res = track_scan(tracks, scan.detections, scan_index=i)
        tracks = updated_tracks(tracks, scan.detections, res, new_id=lambda _i: f"t{next(counter)}")
        st = {t.track_id: t for t in tracks}
        if i == 2:
            tid = res.track_of(scan.truth.index(4))
        if i == 5:
            assert st[tid].status == "inactive"
        if i == 6:
            assert res.track_of(scan.truth.index(4)) == tid
            assert st[tid].status == "active" and st[tid].last_seen_scan == 6
    assert tid is not None


def test_detection_order_carries_no_identity() -> None:
    scans = list(toy_season(2, weeks=5, miss_rate=0.0))
    counter = itertools.count()
    tracks: list[TrackState] = []
    for i, scan in enumerate(scans[:4]):
        res = track_scan(tracks, scan.detections, scan_index=i)
        tracks = updated_tracks(tracks, scan.detections, res, new_id=lambda _i: f"t{next(counter)}")
    last = scans[4]
    res1 = track_scan(tracks, last.detections, scan_index=4)
    rev = [
        LeafDetection(100 + d.index, d.centroid_mm, d.normal, d.length_mm, d.width_mm)
        for d in last.detections[::-1]
    ]
    res2 = track_scan(tracks, rev, scan_index=4)
    m1 = {a.detection_index: a.track_id for a in res1.assignments}
    m2 = {a.detection_index - 100: a.track_id for a in res2.assignments}
    assert m1 == m2


def test_confidence_drops_for_ambiguous_leaves() -> None:
    mk = lambda tid, c, L=80.0: TrackState(tid, c, (0.0, 0.0, 1.0), L, 48.0, 0)  # noqa: E731
    tracks = [mk("a", (0.0, 0.0, 100.0)), mk("b", (14.0, 0.0, 100.0)), mk("c", (0.0, 200.0, 100.0))]
    dets = [
        LeafDetection(0, (5.0, 0.0, 100.0), (0.0, 0.0, 1.0), 82.0, 49.0),
        LeafDetection(1, (0.0, 201.0, 100.0), (0.0, 0.0, 1.0), 82.0, 49.0),
    ]
    res = track_scan(tracks, dets, scan_index=1, params=TrackingParams(pose=PoseParams(estimate_transform=False)))
    conf = {a.detection_index: a for a in res.assignments}
    assert conf[0].track_id == "a" and conf[1].track_id == "c"
    assert conf[1].confidence > 0.9
    assert conf[0].confidence < 0.75
    assert res.unmatched_tracks == ["b"]


def test_a_link_that_rests_on_size_alone_is_ambiguous() -> None:
    # a: a 50 mm leaf; b: an 80 mm one 35 mm beside it. A 50 mm detection right beside b is linked to a
    # (b shrinking to it is gated out by size), with full confidence, but by position b fits it better
    mk = lambda tid, c, L, W: TrackState(tid, c, (0.0, 0.0, 1.0), L, W, 0)  # noqa: E731
    tracks = [mk("a", (100.0, 0.0, 100.0), 50.0, 30.0), mk("b", (100.0, 35.0, 100.0), 80.0, 48.0)]
    p = TrackingParams(pose=PoseParams(estimate_transform=False))

    def link(y: float, params: TrackingParams = p):  # type: ignore[no-untyped-def]
        det = LeafDetection(0, (100.0, y, 100.0), (0.0, 0.0, 1.0), 50.0, 30.0)
        (a,) = track_scan(tracks, [det], scan_index=1, params=params).assignments
        return a

    near_a, near_b = link(2.0), link(30.0)
    assert near_a.track_id == near_b.track_id == "a"
    assert not near_a.ambiguous and near_a.observation_flags(("occluded",)) == ("occluded",)
    assert near_b.ambiguous and near_b.confidence > 0.99
    assert near_b.observation_flags(()) == ("ambiguous",)
    assert not link(30.0, p.with_overrides(ambiguous_margin=None)).ambiguous
    assert not link(30.0, p.with_overrides(ambiguous_margin=50.0)).ambiguous  # a wider margin forgives it


def test_new_tracks_are_named_by_their_detection() -> None:
    """``new_id`` gets the detection index, so callers map new tracks without relying on order."""
    dets = [
        LeafDetection(7, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 50.0, 30.0),
        LeafDetection(3, (200.0, 0.0, 0.0), (0.0, 0.0, 1.0), 20.0, 12.0),
        LeafDetection(5, (0.0, 200.0, 0.0), (0.0, 0.0, 1.0), 35.0, 20.0),
    ]
    res = track_scan([], dets, scan_index=0)
    asked: list[int] = []

    def new_id(i: int) -> str:
        asked.append(i)
        return f"leaf-{i}"

    tracks = updated_tracks([], dets, res, new_id=new_id)
    assert sorted(asked) == [3, 5, 7]
    by_id = {t.track_id: t for t in tracks}
    for d in dets:
        assert by_id[f"leaf-{d.index}"].centroid_mm == d.centroid_mm
        assert by_id[f"leaf-{d.index}"].length_mm == d.length_mm


def test_edge_cases_empty_and_invalid() -> None:
    d = [LeafDetection(0, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 50.0, 30.0)]
    res = track_scan([], d, scan_index=0)
    assert [a.track_id for a in res.assignments] == [None]
    assert np.allclose(res.transform, np.eye(4))
    tracks = updated_tracks([], d, res, new_id=lambda _i: "x")
    assert tracks[0].track_id == "x" and tracks[0].status == "active"
    res = track_scan(tracks, [], scan_index=1)
    assert res.unmatched_tracks == ["x"] and res.assignments == []
    # unmeasured detection: no centroid -> skipped; far away -> no new track; near -> continues the track
    nan3 = (math.nan, math.nan, math.nan)
    dets = [
        LeafDetection(0, nan3, nan3, math.nan, math.nan, valid=False),
        LeafDetection(1, (500.0, 0.0, 0.0), nan3, math.nan, math.nan, valid=False),
        LeafDetection(2, (2.0, 1.0, 0.0), nan3, math.nan, math.nan, valid=False),
    ]
    res = track_scan(tracks, dets, scan_index=1)
    assert res.skipped_detections == [0, 1]
    assert [(a.detection_index, a.track_id) for a in res.assignments] == [(2, "x")]
    t2 = updated_tracks(tracks, dets, res, new_id=lambda _i: "y")
    assert len(t2) == 1 and t2[0].length_mm == 50.0 and t2[0].centroid_mm == (2.0, 1.0, 0.0)


def test_occluded_smaller_leaf_still_matches_and_keeps_size() -> None:
    t = [TrackState("a", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 100.0, 60.0, 0)]
    d = [LeafDetection(0, (3.0, 0.0, 0.0), (0.0, 0.0, 1.0), 35.0, 30.0, valid=True, flags=("occluded",))]
    res = track_scan(t, d, scan_index=1)
    assert res.assignments[0].track_id == "a"
    assert updated_tracks(t, d, res, new_id=lambda _i: "n")[0].length_mm == 100.0
    # the same small size unflagged is a different (new) leaf
    d2 = [LeafDetection(0, (3.0, 0.0, 0.0), (0.0, 0.0, 1.0), 35.0, 30.0)]
    assert track_scan(t, d2, scan_index=1).assignments[0].track_id is None


def test_round_trips_and_from_measurement() -> None:
    t = TrackState("t1", (1.0, 2.0, 3.0), (0.0, 0.0, 1.0), 50.0, math.nan, 4, "inactive")
    back = TrackState.from_dict(json.loads(json.dumps(t.to_dict(), allow_nan=False)))
    assert back.track_id == "t1" and back.centroid_mm == (1.0, 2.0, 3.0) and math.isnan(back.width_mm)
    assert back.status == "inactive" and back.last_seen_scan == 4
    p = TrackingParams(position=PositionParams(gate_sigmas=3.5), plant_axis_xy=(1.0, 2.0))
    assert TrackingParams.from_dict(json.loads(json.dumps(p.to_dict()))) == p
    m = LeafMeasurement(
        label=7, length_mm=40.0, width_mm=20.0, surface_length_mm=41.0, area_mm2=600.0,
        projected_area_mm2=590.0, centroid_mm=(1.0, 2.0, 3.0), normal=(0.0, 1.0, 0.0), n_points=500,
        inlier_ratio=0.9, rms_mm=0.5, length_sigma_mm=1.0, width_sigma_mm=1.0, flags=("border",),
    )  # fmt: skip
    d = LeafDetection.from_measurement(3, m)
    assert d.index == 3 and d.valid and d.flags == ("border",) and not d.size_reliable


def test_settings_by_name_alone_or_by_stage() -> None:
    # a setting may be given by its name alone (the names are unique across the stages) or in its stage
    by_name = TrackingParams.from_overrides({"gate_sigmas": 3.5, "droop_motion": False, "up": [0, 1, 0]})
    by_stage = TrackingParams.from_overrides({"position": {"gate_sigmas": 3.5}, "droop": {"droop_motion": False}})
    assert by_name.position.gate_sigmas == by_stage.position.gate_sigmas == 3.5
    assert not by_name.droop.droop_motion and not by_stage.droop.droop_motion
    assert by_name.up == (0.0, 1.0, 0.0) and by_stage.up == TrackingParams().up
    assert by_name.pose == TrackingParams().pose  # the other stages keep their defaults
    q = by_name.with_overrides(droop_penalty=1.0)
    assert q.droop.droop_penalty == 1.0 and not q.droop.droop_motion and by_name.droop.droop_penalty == 0.5
    flat = TrackingParams().flat()
    assert len(flat) == 74 and flat["droop_penalty"] == 0.5 and flat["inactive_after_scans"] == 2
    assert TrackingParams.from_overrides(flat) == TrackingParams()
    with pytest.raises(ValueError, match="gap_sigma_exponent"):
        TrackingParams.from_overrides({"gap_sigma_exponent": 0.03})  # unknown (a removed setting)
    with pytest.raises(ValueError, match="pose.gate_sigmas"):
        TrackingParams.from_overrides({"pose": {"gate_sigmas": 3.0}})  # in the wrong stage
    # stored settings: unknown names are ignored
    assert TrackingParams.from_dict({"gap_sigma_exponent": 0.03, "droop": {"x": 1}}) == TrackingParams()


@pytest.mark.parametrize("pivot", [(0.0, 0.0, 0.0), (0.0, -450.0, 300.0)])
def test_rotation_pivot_does_not_matter(pivot: tuple[float, float, float]) -> None:
    run = run_season(toy_season(21, jitter_mm=10, jitter_deg=2, pivot_mm=pivot, miss_rate=0.0))
    assert run.link_accuracy >= 0.97


def _droop_scene() -> tuple[list[TrackState], list[LeafDetection], dict[int, str]]:
    """Six steady leaves around the stem and one compound leaf (4 leaflets) that droops by 35 degrees
    about its base at the stem between two scans (a wilting event)."""
    rng = np.random.default_rng(3)
    tracks: list[TrackState] = []
    dets: list[LeafDetection] = []
    truth: dict[int, str] = {}
    for k in range(6):
        az = math.radians(60 * k + 10)
        c = np.array([90 * math.cos(az), 90 * math.sin(az), 60.0 + 35 * k])
        tracks.append(TrackState(f"s{k}", tuple(c.tolist()), (0.0, 0.0, 1.0), 60.0, 35.0, 0))  # type: ignore[arg-type]
        c2 = c + rng.normal(0, 1.5, 3)
        dets.append(LeafDetection(len(dets), tuple(c2.tolist()), (0.0, 0.0, 1.0), 60.5, 35.0))  # type: ignore[arg-type]
        truth[len(dets) - 1] = f"s{k}"
    base = np.array([0.0, 0.0, 150.0])
    R = _rot(np.array([0.0, 1.0, 0.0]), 35.0)  # drooping of a leaf pointing along +x
    for k, off in enumerate([(60, -25, 25), (60, 25, 25), (110, -20, 35), (110, 20, 35)]):
        c = base + np.array(off, dtype=float)
        tracks.append(TrackState(f"w{k}", tuple(c.tolist()), (0.0, 0.0, 1.0), 50.0 + 5 * k, 30.0, 0))  # type: ignore[arg-type]
        c2 = base + R @ (c - base) + rng.normal(0, 1.5, 3)
        n2 = R @ np.array([0.0, 0.0, 1.0])
        dets.append(LeafDetection(len(dets), tuple(c2.tolist()), tuple(n2.tolist()), 50.0 + 5 * k, 30.0))  # type: ignore[arg-type]
        truth[len(dets) - 1] = f"w{k}"
    return tracks, dets, truth


def test_droop_pass_follows_a_drooping_compound_leaf() -> None:
    # the droop pass (on by default) turns the group about a horizontal axis across its outward
    # direction from the stem; with the stem known it links all four drooped leaflets
    tracks, dets, truth = _droop_scene()
    p = TrackingParams(plant_axis_xy=(0.0, 0.0))
    res = track_scan(tracks, dets, scan_index=1, params=p)
    assert {a.detection_index: a.track_id for a in res.assignments} == truth
    # the four drooped leaflets are marked as linked by the droop pass (their sizes then raise no shrink
    # alert: a wilting leaf is seen folded), the six steady leaves are not
    assert [a.drooped for a in res.assignments] == [False] * 6 + [True] * 4
    off = track_scan(tracks, dets, scan_index=1, params=p.with_overrides(droop_motion=False))
    assert [a.track_id for a in off.assignments][6:] == [None] * 4
    assert not any(a.drooped for a in off.assignments)
    # the normals play no part: the same with the drooped leaflets' normals turned anyhow
    rng = np.random.default_rng(0)
    d2 = [
        x if i < 6 else replace(x, normal=tuple(_unit(rng.normal(size=3)).tolist()))
        for i, x in enumerate(dets)
    ]
    res2 = track_scan(tracks, d2, scan_index=1, params=p)
    assert {a.detection_index: a.track_id for a in res2.assignments} == truth
    # with the stem estimated from this lopsided scene (the median leaf, 60 mm off towards the drooped
    # leaf) the turn is not a plausible droop: the leaflets start new tracks rather than wrong ones
    est = track_scan(tracks, dets, scan_index=1)
    assert all(a.track_id in (None, truth[a.detection_index]) for a in est.assignments)


def test_droop_pass_rejects_a_sideways_shift() -> None:
    # the same four leaflets slid 110 mm sideways (round the stem) with no turn: not a droop
    tracks, dets, _ = _droop_scene()
    moved = [
        x if i < 6 else replace(x, centroid_mm=(tracks[i].centroid_mm[0], tracks[i].centroid_mm[1] + 110.0,
                                               tracks[i].centroid_mm[2]))
        for i, x in enumerate(dets)
    ]  # fmt: skip
    p = TrackingParams(plant_axis_xy=(0.0, 0.0))
    res = track_scan(tracks, moved, scan_index=1, params=p)
    off = track_scan(tracks, moved, scan_index=1, params=p.with_overrides(droop_motion=False))
    assert [a.track_id for a in res.assignments] == [a.track_id for a in off.assignments]
    # (two leaflets slid onto a neighbour's place are linked by the first pass, the other two start
    # new tracks); without the droop's plausibility checks the slide would pass for a turn
    assert [a.track_id for a in res.assignments][6:] == ["w1", None, "w3", None]
    loose = p.with_overrides(droop_pivot_radius_mm=1e9, droop_pivot_height_mm=1e9, droop_max_sideways_mm=1e9)
    res2 = track_scan(tracks, moved, scan_index=1, params=loose)
    assert [a.track_id for a in res2.assignments][6:] == ["w0", "w1", "w2", "w3"]


def test_fit_axis_rotation_known_motion() -> None:
    from service.core.tracking import fit_axis_rotation

    a = _unit(np.array([1.0, 2.0, 0.0]))
    R = _rot(a, 40.0)
    rng = np.random.default_rng(1)
    src = rng.normal(0, 50, (5, 3))
    dst = src @ R.T + np.array([3.0, -7.0, 11.0])
    T, deg = fit_axis_rotation(src, dst, a)
    assert deg == pytest.approx(40.0, abs=1e-6)
    assert np.allclose(T[:3, :3], R, atol=1e-9) and np.allclose(T[:3, 3], [3.0, -7.0, 11.0], atol=1e-9)


def test_axis_cue_separates_mirrored_leaflets() -> None:
    # a lateral pair: same size, 16 mm apart, pointing +-65 degrees off the rachis (x); both move
    # ~12 mm sideways, so on position alone the pairing is ambiguous
    a_l = (math.cos(math.radians(65)), -math.sin(math.radians(65)), 0.0)
    a_r = (math.cos(math.radians(65)), math.sin(math.radians(65)), 0.0)
    t = [
        TrackState("left", (0.0, -8.0, 0.0), (0.0, 0.0, 1.0), 40.0, 20.0, 0, axis=a_l),
        TrackState("right", (0.0, 8.0, 0.0), (0.0, 0.0, 1.0), 40.0, 20.0, 0, axis=a_r),
    ]
    d = [
        LeafDetection(0, (0.0, 4.0, 0.0), (0.0, 0.0, 1.0), 40.0, 20.0, axis=a_l),
        LeafDetection(1, (0.0, 20.0, 0.0), (0.0, 0.0, 1.0), 40.0, 20.0, axis=a_r),
    ]
    p = TrackingParams(pose=PoseParams(estimate_transform=False), position=PositionParams(growth_motion=False))
    res = track_scan(t, d, scan_index=1, params=p)
    assert [a.track_id for a in res.assignments] == ["left", "right"]
    assert min(a.confidence for a in res.assignments) > 0.9
    d_no = [replace(x, axis=(math.nan, math.nan, math.nan)) for x in d]
    res2 = track_scan(t, d_no, scan_index=1, params=p)
    assert max(a.confidence for a in res2.assignments) < 0.65  # ambiguous without the axis


def test_growth_prior_and_axis_point() -> None:
    from service.core.tracking import expected_log_growth, plant_axis_point

    p = TrackingParams()
    e, sd = expected_log_growth(np.array([8.0, p.size.growth_mid_mm, 80.0, math.nan]), np.ones(4))
    # half the maximum growth at the midpoint (and for an unknown size), none for a mature leaf
    half = p.size.growth_max_log / 2
    assert e[0] > 1.0 and e[1] == pytest.approx(half) and e[2] < 0.02 and e[3] == pytest.approx(half)
    assert sd[2] == pytest.approx(p.size.sigma_log_size, abs=0.01) and sd[0] > sd[2]
    e2, _ = expected_log_growth(np.array([8.0]), np.array([2.0]))
    assert e[0] < e2[0] < 2 * e[0]  # the second scan's growth is slower (the leaf is bigger)
    pts = np.array([[10.0, 0, 50], [-10, 0, 80], [0, 10, 20], [0, -10, 90], [0, 0, math.nan]])
    assert np.allclose(plant_axis_point(pts)[:2], [0.0, 0.0])
    assert np.allclose(plant_axis_point(pts, params=TrackingParams(plant_axis_xy=(5.0, 6.0))), [5, 6, 0])


def test_local_motion_is_the_leave_one_out_mean_of_near_neighbours() -> None:
    from service.core.tracking import local_motion

    p = TrackingParams(local=LocalMotionParams(local_radius_mm=40.0, local_prior_weight=0.5, local_size_log_sigma=0.67))
    pos = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [500.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    lengths = np.array([20.0, 20.0, 20.0, 80.0])
    C = np.full((4, 4), 50.0)
    res = np.zeros((4, 4, 3))
    for i, r in enumerate([(6.0, 0, 0), (2.0, 0, 0), (100.0, 0, 0), (0, 40.0, 0)]):
        C[i, i] = 0.0
        res[i, i] = r
    C[3, 3] = p.local.local_max_cost + 1.0  # a costly match is no evidence
    rows, cols = np.arange(4), np.arange(4)
    shift, support = local_motion(C, res, pos, lengths, rows, cols, params=p)
    w01 = math.exp(-0.5 * 100.0 / 40.0**2)
    assert shift[0] == pytest.approx([w01 * 2.0 / (w01 + 0.5), 0.0, 0.0])  # only track 1 counts
    assert shift[1] == pytest.approx([w01 * 6.0 / (w01 + 0.5), 0.0, 0.0])
    assert support[0] == pytest.approx(w01 / (w01 + 0.5))
    assert np.abs(shift[2]).max() < 1e-6 and support[2] < 1e-6  # far away: no consensus
    # a neighbour 4x longer counts less than one of the same size at the same distance
    w_size = math.exp(-0.5 * (math.log(4.0) / 0.67) ** 2)
    assert support[3] == pytest.approx(
        (math.exp(-0.5 * 100 / 1600) * w_size + math.exp(-0.5 * 200 / 1600) * w_size)
        / (math.exp(-0.5 * 100 / 1600) * w_size + math.exp(-0.5 * 200 / 1600) * w_size + 0.5)
    )
    # unmatched (new-track) assignments give no evidence
    shift2, support2 = local_motion(C, res, pos, lengths, rows, np.array([4, 5, 6, 7]), params=p)
    assert not shift2.any() and not support2.any()


def test_pair_refine_keeps_the_left_right_order_of_neighbours() -> None:
    from service.core.tracking.matching import pair_refine, solve_assignment

    # two tracks 10 mm apart; on cost alone the crossed assignment is cheaper (2 + 2 < 3 + 3)
    C = np.array([[3.0, 2.0], [2.0, 3.0]])
    tc = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    dc = np.array([[1.0, 0.0, 0.0], [11.0, 0.0, 0.0]])
    r, c = solve_assignment(C, 20.0)
    assert c.tolist() == [1, 0]
    p = TrackingParams(pair=PairParams(pair_weight=8.0, pair_radius_mm=30.0))
    r2, c2 = pair_refine(C, tc, dc, r, c, p)
    assert r2.tolist() == [0, 1] and c2.tolist() == [0, 1]  # the order along x is kept
    # a weak pair term does not outweigh the cost difference
    r3, c3 = pair_refine(C, tc, dc, r, c, p.with_overrides(pair_weight=1.0))
    assert c3.tolist() == [1, 0]


def test_hidden_leaf_axis_neither_gates_nor_replaces_the_track_axis() -> None:
    # a hidden leaf's measured axis is that of its visible part (here across the leaf)
    t = [TrackState("a", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 60.0, 35.0, 0, axis=(1.0, 0.0, 0.0))]
    d = LeafDetection(
        0, (2.0, 0.0, 0.0), (0.0, 0.0, 1.0), 40.0, 30.0, flags=("occluded",), axis=(0.0, 1.0, 0.0)
    )
    res = track_scan(t, [d], scan_index=1)
    assert res.assignments[0].track_id == "a"
    assert updated_tracks(t, [d], res, new_id=lambda _i: "n")[0].axis == (1.0, 0.0, 0.0)
    # the same 90 degree axis on a fully seen leaf of the same size is gated: a different leaf
    d2 = replace(d, length_mm=60.0, width_mm=35.0, flags=())
    assert track_scan(t, [d2], scan_index=1).assignments[0].track_id is None
    d3 = replace(d2, axis=(0.995, 0.0998, 0.0))  # ~6 degrees off: the same leaf, its axis is taken
    res3 = track_scan(t, [d3], scan_index=1)
    assert res3.assignments[0].track_id == "a"
    assert updated_tracks(t, [d3], res3, new_id=lambda _i: "n")[0].axis == (0.995, 0.0998, 0.0)


def test_pair_term_counts_more_for_cut_off_or_hidden_detections() -> None:
    from service.core.tracking.matching import pair_refine, solve_assignment

    # the crossed assignment is cheaper on cost alone, and a weak pair term does not undo it ...
    C = np.array([[3.0, 2.0], [2.0, 3.0]])
    tc = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    dc = np.array([[1.0, 0.0, 0.0], [11.0, 0.0, 0.0]])
    r, c = solve_assignment(C, 20.0)
    p = TrackingParams(pair=PairParams(pair_weight=1.0, pair_radius_mm=30.0, pair_unreliable_factor=4.0))
    assert pair_refine(C, tc, dc, r, c, p, np.array([False, False]))[1].tolist() == [1, 0]
    # ... unless one of the two detections is cut off / hidden: then the order along x is kept
    assert pair_refine(C, tc, dc, r, c, p, np.array([True, False]))[1].tolist() == [0, 1]
    # (pair term: 4 x w x (1 - cos 180 deg) / 2 = 4 w > the cost difference 2)


def test_position_sigma_does_not_grow_with_the_gap() -> None:
    from service.core.tracking import cost_matrix

    t = [TrackState("a", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), math.nan, math.nan, 0)]
    d = [LeafDetection(0, (0.0, 30.0, 0.0), (0.0, 0.0, 1.0), math.nan, math.nan)]
    # stem at x = -100: "outward" is +x, so the 30 mm residual is all tangential; a missed track is
    # carried along with its neighbours instead, so its position sigmas stay those of one scan
    p = TrackingParams(plant_axis_xy=(-100.0, 0.0), pose=PoseParams(estimate_transform=False))
    for scan_index in (1, 4):
        C = cost_matrix(t, d, scan_index=scan_index, params=p)
        assert C[0, 0] == pytest.approx((30.0 / p.position.sigma_tangential_mm) ** 2)


def test_missed_track_is_carried_along_with_its_matched_neighbours() -> None:
    # three leaflets of one compound leaf (and one far away); the compound leaf moves 8 mm in +y,
    # the third leaflet and the far leaf are missed this scan
    tracks = [
        TrackState(f"t{k}", (x, 0.0, 0.0), (0.0, 0.0, 1.0), 50.0, 25.0, 0)
        for k, x in enumerate((0.0, 10.0, 20.0, 500.0))
    ]
    dets = [
        LeafDetection(0, (0.0, 8.0, 0.0), (0.0, 0.0, 1.0), 50.0, 25.0),
        LeafDetection(1, (10.0, 8.0, 0.0), (0.0, 0.0, 1.0), 50.0, 25.0),
    ]
    p = TrackingParams(pose=PoseParams(estimate_transform=False), plant_axis_xy=(0.0, -200.0))
    res = track_scan(tracks, dets, scan_index=1, params=p)
    assert [a.track_id for a in res.assignments] == ["t0", "t1"]
    moved = {t.track_id: t.centroid_mm for t in updated_tracks(tracks, dets, res, new_id=lambda _i: "n")}
    # carried by gap_carry_motion x the neighbours' shrunk mean shift (< 8 mm)
    assert 0.5 < moved["t2"][1] < p.matching.gap_carry_motion * 8.0 + 1e-9
    assert moved["t2"][0] == pytest.approx(20.0, abs=1e-6) and moved["t2"][2] == pytest.approx(0.0, abs=1e-6)
    assert moved["t3"] == pytest.approx((500.0, 0.0, 0.0), abs=1e-3)  # no neighbours: not carried
    res0 = track_scan(tracks, dets, scan_index=1, params=p.with_overrides(gap_carry_motion=0.0))
    moved0 = {t.track_id: t.centroid_mm for t in updated_tracks(tracks, dets, res0, new_id=lambda _i: "n")}
    assert moved0["t2"] == (20.0, 0.0, 0.0)


def test_droop_pass_on_odd_inputs_keeps_a_one_to_one_assignment() -> None:
    # unknown sizes, axes and normals, unmeasured and cut-off detections, inactive tracks: the droop
    # pass never links two detections to one track and never fails
    rng = np.random.default_rng(4)
    nan3 = (math.nan, math.nan, math.nan)
    for trial in range(60):
        n, m = int(rng.integers(1, 12)), int(rng.integers(1, 12))
        tracks = [
            TrackState(
                f"t{k}",
                tuple(rng.normal(0, 60, 3).tolist()),  # type: ignore[arg-type]
                tuple(_unit(rng.normal(size=3)).tolist()) if rng.random() < 0.8 else nan3,  # type: ignore[arg-type]
                float(rng.uniform(5, 90)) if rng.random() < 0.9 else math.nan,
                float(rng.uniform(3, 40)),
                int(rng.integers(0, 3)),
                status="inactive" if rng.random() < 0.2 else "active",
                axis=tuple(_unit(rng.normal(size=3)).tolist()) if rng.random() < 0.5 else nan3,  # type: ignore[arg-type]
            )
            for k in range(n)
        ]
        dets = [
            LeafDetection(
                i,
                tuple(rng.normal(0, 60, 3).tolist()),  # type: ignore[arg-type]
                tuple(_unit(rng.normal(size=3)).tolist()),  # type: ignore[arg-type]
                float(rng.uniform(5, 90)) if rng.random() < 0.9 else math.nan,
                float(rng.uniform(3, 40)),
                valid=bool(rng.random() < 0.9),
                flags=("occluded",) if rng.random() < 0.3 else (),
            )
            for i in range(m)
        ]
        loose = TrackingParams().with_overrides(
            droop_pivot_radius_mm=1e9, droop_pivot_height_mm=1e9, droop_max_sideways_mm=1e9
        )
        for p in (TrackingParams(), loose):
            res = track_scan(tracks, dets, scan_index=3, params=p)
            ids = [a.track_id for a in res.assignments if a.track_id is not None]
            assert len(ids) == len(set(ids)), trial
            assert len(res.assignments) + len(res.skipped_detections) == m


def test_droop_pass_links_a_leaflet_that_curls_off_the_rigid_turn() -> None:
    # the rachis of a wilting leaf also curls: the outermost leaflet lands 40 mm below the group's rigid
    # turn; the default inlier residual (38 mm) still links it, 30 mm does not
    for dz, linked in ((40.0, True), (90.0, False)):
        tracks, dets, truth = _droop_scene()
        c = np.array(dets[9].centroid_mm) - np.array([0.0, 0.0, dz])
        dets[9] = replace(dets[9], centroid_mm=tuple(c.tolist()))  # type: ignore[arg-type]
        p = TrackingParams(plant_axis_xy=(0.0, 0.0))
        got = {
            a.detection_index: a.track_id
            for a in track_scan(tracks, dets, scan_index=1, params=p).assignments
        }
        assert [got[i] for i in range(6, 9)] == ["w0", "w1", "w2"]
        assert got[9] == ("w3" if linked else None)
        if linked:
            old = track_scan(tracks, dets, scan_index=1, params=p.with_overrides(droop_inlier_mm=30.0))
            assert {a.detection_index: a.track_id for a in old.assignments}[9] is None
