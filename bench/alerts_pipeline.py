"""Whole-pipeline shrink-alert benchmark: simulated seasons through detection, measurement, tracking and
the alert rules, scored against the simulator's shrink events.

``bench/alerts.py`` scores the alert RULES on simulated measurement series (truth + noise + flags). This
one runs what the service runs on every scan, in the same order, on every plant of simulated seasons:

    labels   <- the classical detector (``--detector classical``) or the simulator's true masks (``truth``)
    measure  <- service.adapters.fitters.measure (the scan's camera centre estimated once, as the worker)
    tracks   <- service.core.tracking.track_scan / updated_tracks (the track state a database would keep)
    alerts   <- service.core.alerts.evaluate_leaf on each track's length series, with its widths and areas
                and its plant's growth (peer_growth over the plant's tracks), every point as if the scans
                had arrived one by one
    views    <- service.core.visibility.view_status on the predicted place of every track missed in a scan

Clouds are moved into the frame of a robot that trusts its nominal pose (the simulator's default pose
jitter, as in ``bench/tracking.py --source measured``); ``--exact-frame`` keeps the exact world frame
(like ``leafgrow demo``, which uploads the simulator's files as they are). ``--fast-seeds``: those seasons
grow fast (about 10-20 % a week) with tip losses (``FAST``).

Truth: a measured leaf is the true leaf whose mask it overlaps with IoU >= 0.5 (else it is "no leaf":
a partial, merged or non-leaf detection). A track's candidates within two points of each other are one
alert (:func:`episodes`: the service keeps one open alert per leaf and kind and upgrades it); it is
``confirmed`` when one of them is. An alert is right when its first candidate's observation's true leaf
has a shrink event with start_week <= w <= end_week + 1 (or the first week the pipeline saw that leaf
trusted after the start); one up to two weeks after the window is counted apart ("late repeats"); the
rest are false alerts, split by cause: ``no leaf`` (the observation matched no true leaf), ``switch`` (the
reference size the alert was judged against was another true leaf's: an identity error), ``wilting`` (the
leaf's compound leaf wilts that week: it droops and bends, so less of it is seen, though its true length
holds), ``measured`` (the same healthy leaf measured smaller). False alerts are also given per 1000
healthy leaf-weeks (trusted observations outside any event window).

Recall is reported over OBSERVABLE events: the leaf at least ``--min-visible`` (0.8) visible (truth) and
not cut by the border in the week before the event and in a week of its window; the others are reported
apart ("unobservable events found"). Each missed one is put down to the first cause that applies:
``undetected`` (no observation of the leaf in one of those weeks), ``flagged`` (observed, but every
observation before or inside flagged: its size is not trusted), ``split`` (trusted observations before
and inside, but in different tracks), ``small`` (one track, but the measured drop did not pass the rule;
with --verbose the drop is printed, with both sizes, sigmas and widths). The "detectable" recall counts
only the events whose TRUE projected length fell by at least ``--detectable-fraction`` (10 %, the rule's
floor) between the week before and the event's weeks.

The out-of-view test: the share of plant-scans in which some missed track was ``out_of_view``, and each
verdict against the truth (whether the track's leaf had a pixel in the image).

``--views AZ:EL,...`` scans every plant-week from several viewpoints (azimuth: where the camera stands
seen from the plant, -90 is the simulator's; elevation above the horizontal, 50 is its), as a robot that
takes several shots per visit would: each view is one scan of the plant (20 minutes apart, each with its
own pose error), the tracker links them all, the views of a week count as one visit for its growth prior,
and the rules get one size per track and week (``one_per_visit``). A leaf is then counted as visible by
its best view.

Also scored: ``leaf_wilting`` alerts (``evaluate_wilting`` on the leaflets the tracker's droop pass linked
in a scan), per plant and week: right when the plant has a wilting compound leaf that week or the week
before; onsets found = weeks where a compound leaf starts to wilt that have one.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/alerts_pipeline.py --seeds 1001,1006 --fast-seeds 1006 \
        --plants 4 --weeks 8 --detector truth
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import pickle
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.core.alerts import (  # noqa: E402
    AlertCandidate,
    AlertRules,
    PeerGrowth,
    SeriesPoint,
    evaluate_leaf,
    evaluate_wilting,
    peer_growth,
    visit_representative,
)
from service.core.tracking import LeafDetection, TrackingParams, TrackState, track_scan, updated_tracks  # noqa: E402


@dataclass
class ScanRecord:
    """One measured scan of a plant: the tracker's inputs and each detection's truth."""

    week: int
    captured_at: Any
    detections: list[LeafDetection]
    sigmas: list[float]  # length_sigma_mm per detection
    truth_ids: list[str | None]  # true leaf of each detection (None: no leaf at IoU >= 0.5)
    visible: dict[str, float]  # true leaf -> visible fraction (0 when cut by the border)
    wilting: set[str] = field(default_factory=set)  # true leaves whose compound leaf wilts this week
    # true leaf -> its true projected length (mm: what an ideal plane-projection measurement gives)
    true_length: dict[str, float] = field(default_factory=dict)
    view: int = 0  # index of the viewpoint in --views (0: the simulator's camera)
    # the scan's geometry for the out-of-view test: the camera (CameraModel.to_dict, in the cloud's frame)
    # and the organized cloud read every 4th pixel ((H/4, W/4, 3) float32, mm)
    camera: dict[str, Any] | None = None
    xyz4: np.ndarray | None = None
    in_image: set[str] = field(default_factory=set)  # true leaves with at least one pixel in the image
    width_sigmas: list[float] = field(default_factory=list)  # width_sigma_mm per detection
    areas: list[float] = field(default_factory=list)  # area_mm2 per detection


@dataclass
class Season:
    seed: int
    plants: dict[str, list[ScanRecord]]
    events: dict[str, list[tuple[int, int, float]]]  # true leaf -> (start_week, end_week, fraction)


def _truth_ids(
    pred: np.ndarray, true: np.ndarray, label_to_leaf: dict[int, str], labels: Sequence[int]
) -> list[str | None]:
    """The true leaf (IoU >= 0.5) of each predicted label in ``labels``."""
    from service.core.detection.matching import iou_with_label_image  # noqa: PLC0415

    true = true.astype(np.int64)
    n_labels = int(true.max()) + 1
    areas = np.bincount(true.ravel(), minlength=n_labels).astype(np.float64)
    out: list[str | None] = []
    for lab in labels:
        iou = iou_with_label_image(pred == lab, true, n_labels, areas)
        j = int(np.argmax(iou))
        out.append(label_to_leaf.get(j) if iou[j] >= 0.5 else None)
    return out


def parse_views(text: str) -> list[tuple[float, float]]:
    """``"AZ:EL,AZ:EL"`` (degrees: where the camera stands seen from the plant, and its elevation) as
    a list of (azimuth, elevation); ``""`` is the simulator's one camera."""
    from service.synthetic import SimConfig  # noqa: PLC0415

    if not text.strip():
        return [(SimConfig.azimuth_deg, SimConfig.elevation_deg)]
    out = []
    for item in text.split(","):
        az, _, el = item.partition(":")
        out.append((float(az), float(el) if el else SimConfig.elevation_deg))
    return out


def view_seed_offset(azimuth_deg: float, elevation_deg: float) -> int:
    """Render-seed offset of a viewpoint: 0 for the simulator's own camera (its scans are those of
    ``simulate_season``), else a pure function of the viewpoint."""
    from service.synthetic import SimConfig  # noqa: PLC0415

    if (azimuth_deg, elevation_deg) == (SimConfig.azimuth_deg, SimConfig.elevation_deg):
        return 0
    return int(1000 * (azimuth_deg + 360) + elevation_deg)


FAST = {"growth_rate_factor": 0.2, "tip_loss_per_week": 0.3}
"""The simulator's options for a fast-growing season with tip losses (``--fast-seeds``): the plant grows about
10-20 % a week all season, and now and then one leaflet loses 20-30 % of its length and 0-5 % of its width."""


def fast_seeds(args: argparse.Namespace) -> set[int]:
    return {int(x) for x in str(getattr(args, "fast_seeds", "") or "").split(",") if x.strip()}


def season_config(seed: int, args: argparse.Namespace) -> Any:
    """The simulator's configuration of season ``seed`` (``FAST`` for the ``--fast-seeds``)."""
    from service.synthetic import SimConfig  # noqa: PLC0415

    base = SimConfig(event_rate=args.event_rate, **(FAST if seed in fast_seeds(args) else {}))
    return base.at_resolution(args.width, round(args.width * base.height / base.width))


def measure_season(seed: int, args: argparse.Namespace) -> Season:
    """Simulate, detect and measure one season (the expensive part; cached with ``--cache``).

    With several ``--views`` each plant-week is rendered from each viewpoint (the robot's nominal pose
    there, with its own pose error), 20 minutes apart, and every view is one scan of the plant."""
    from datetime import timedelta  # noqa: PLC0415

    from service.adapters.detectors import get_detector  # noqa: PLC0415
    from service.synthetic.render import render_scan  # noqa: PLC0415
    from service.synthetic.season import make_plants, scan_seed  # noqa: PLC0415

    base = season_config(seed, args)
    views = parse_views(getattr(args, "views", ""))
    cfgs = [replace(base, azimuth_deg=az, elevation_deg=el) for az, el in views]
    detector = (
        get_detector("classical", params=args.detector_overrides) if args.detector == "classical" else None
    )
    season = Season(seed, {}, {})
    plants = make_plants(args.plants, args.weeks, seed=seed, config=base)
    n = args.plants * args.weeks * len(views)
    t0 = time.perf_counter()
    k = 0
    for week in range(args.weeks):  # week-major, as simulate_season
        for plant in plants:
            state = plant.state(week)
            captured = state.captured_at + timedelta(minutes=plant.index)
            for vi, (cfg, (az, el)) in enumerate(zip(cfgs, views, strict=True)):
                state.captured_at = captured + timedelta(minutes=20 * vi)
                scan = render_scan(
                    state, cfg, seed=scan_seed(seed, plant.index, week) + view_seed_offset(az, el)
                )
                season.plants.setdefault(scan.plant_id, []).append(
                    _measured_record(scan, cfg, vi, args, detector)
                )
                _add_events(season, scan)
                k += 1
                if args.progress:
                    el_s = time.perf_counter() - t0
                    print(
                        f"\r  seed {seed}: {k}/{n} scans, {el_s:.0f} s", end="", file=sys.stderr, flush=True
                    )
    if args.progress:
        print(file=sys.stderr)
    for recs in season.plants.values():
        recs.sort(key=lambda r: (r.week, r.view))
    return season


def _add_events(season: Season, scan: Any) -> None:
    """The shrink events in ``scan``'s truth, each once per leaf."""
    for lf in scan.truth["leaves"]:
        for ev in lf.get("events") or []:
            if ev.get("type") != "shrink":
                continue
            s = int(ev["start_week"])
            item = (
                s,
                int(ev.get("end_week", s + int(ev.get("duration_weeks", 1)) - 1)),
                float(ev["fraction"]),
            )
            lst = season.events.setdefault(str(lf["leaf_id"]), [])
            if item not in lst:
                lst.append(item)


def _measured_record(scan: Any, cfg: Any, view: int, args: argparse.Namespace, detector: Any) -> ScanRecord:
    """Detect and measure one rendered scan, as the worker does (in the robot's frame)."""
    from service.adapters.fitters import measure  # noqa: PLC0415
    from service.core.camera_estimate import scan_camera_center  # noqa: PLC0415
    from service.core.types import ScanCloud  # noqa: PLC0415
    from service.synthetic.camera import nominal_pose  # noqa: PLC0415

    xyz = np.asarray(scan.cloud.xyz, dtype=np.float64)
    E = np.eye(4)
    if not args.exact_frame:
        E = nominal_pose(cfg) @ np.linalg.inv(np.asarray(scan.camera.pose, dtype=float))
        xyz = xyz @ E[:3, :3].T + E[:3, 3]
    cloud = ScanCloud(xyz=xyz.astype(np.float32), rgb=scan.cloud.rgb, camera=scan.cloud.camera)
    if detector is None:
        labels = np.asarray(scan.labels)
    else:
        labels = detector.detect(cloud.rgb, cloud).to_label_image()
    m = measure(cloud, labels, method="leafgrow", camera_center_mm=scan_camera_center(cloud))
    l2l = {int(lf["label"]): str(lf["leaf_id"]) for lf in scan.truth["leaves"]}
    tids = _truth_ids(labels, np.asarray(scan.labels), l2l, [int(lf.label) for lf in m.leaves])
    vis = {
        str(lf["leaf_id"]): 0.0 if lf.get("truncated") else float(lf.get("visible_fraction", 1.0))
        for lf in scan.truth["leaves"]
    }
    return ScanRecord(
        week=int(scan.week),
        captured_at=scan.captured_at,
        detections=[LeafDetection.from_measurement(i, lf) for i, lf in enumerate(m.leaves)],
        sigmas=[float(lf.length_sigma_mm) for lf in m.leaves],
        truth_ids=tids,
        visible=vis,
        wilting={
            str(lf["leaf_id"])
            for lf in scan.truth["leaves"]
            if any(ev.get("type") == "wilt" and ev.get("active") for ev in lf.get("events") or [])
        },
        true_length={str(lf["leaf_id"]): float(lf["projected_length_mm"]) for lf in scan.truth["leaves"]},
        view=view,
        camera={**scan.camera.to_dict(), "pose": (E @ np.asarray(scan.camera.pose, dtype=float)).tolist()},
        xyz4=xyz[::4, ::4].astype(np.float32),
        in_image={str(lf["leaf_id"]) for lf in scan.truth["leaves"]},
        width_sigmas=[float(lf.width_sigma_mm) for lf in m.leaves],
        areas=[float(lf.area_mm2) for lf in m.leaves],
    )


@dataclass
class Point:
    sp: SeriesPoint
    week: int
    truth: str | None
    det: LeafDetection | None = None  # the detection it was (its centroid and axis in its scan's frame)
    scan: ScanRecord | None = None


@dataclass
class ViewVerdict:
    """The out-of-view test of one track the tracker missed in a scan, and the truth about its leaf."""

    plant: str
    week: int
    track: str
    view: str  # service.core.visibility.view_status: out_of_view / hidden / visible
    truth: str | None  # the track's true leaf (its observations' most frequent), None: no leaf
    in_image: bool  # that leaf has at least one pixel in the scan's image


def track_season(
    season: Season, params: TrackingParams, verdicts: list[ViewVerdict] | None = None
) -> dict[str, list[Point]]:
    """Run the tracker over every plant as the worker does; returns track id -> its observations.

    The views of one week are one visit: their scans share the tracker's scan index (the growth prior
    counts visits, not views). With ``verdicts`` (a list), each track missed in a scan whose geometry is
    recorded gets the out-of-view test on its predicted place (``service.core.visibility.view_status``)."""
    from service.core.types import CameraModel  # noqa: PLC0415
    from service.core.visibility import view_status  # noqa: PLC0415

    series: dict[str, list[Point]] = {}
    for pid, recs in season.plants.items():
        tracks: list[TrackState] = []
        counter = itertools.count(1)
        visit = {w: i for i, w in enumerate(sorted({r.week for r in recs}))}
        for r in recs:
            res = track_scan(tracks, r.detections, scan_index=visit[r.week], params=params)
            born: dict[int, str] = {}  # detection index -> its new track
            tracks = updated_tracks(
                tracks,
                r.detections,
                res,
                lambda i, b=born, p=pid, n=counter: b.setdefault(i, f"{p}-T{next(n):03d}"),
            )
            seen_now = set()
            for a in res.assignments:
                tid = a.track_id if a.track_id is not None else born[a.detection_index]
                seen_now.add(tid)
                k = a.detection_index
                d = r.detections[k]
                sp = SeriesPoint(
                    scan_id=f"{pid}-w{r.week}" + (f"v{r.view}" if r.view else ""),
                    captured_at=r.captured_at,
                    value_mm=float(d.length_mm) if d.valid else math.nan,
                    sigma_mm=r.sigmas[k],
                    flags=a.observation_flags(d.flags),  # as the service stores them
                    width_mm=float(d.width_mm) if d.valid else math.nan,
                    width_sigma_mm=r.width_sigmas[k] if k < len(r.width_sigmas) else math.nan,
                    area_mm2=r.areas[k] if d.valid and k < len(r.areas) else math.nan,
                )
                series.setdefault(tid, []).append(Point(sp, r.week, r.truth_ids[k], d, r))
            if verdicts is None or r.camera is None or r.xyz4 is None:
                continue
            missed = [t for t in tracks if t.track_id not in seen_now and t.track_id in series]
            if not missed:
                continue
            cam = CameraModel.from_dict(r.camera)
            places = np.array([t.centroid_mm for t in missed], dtype=float)
            for t, v in zip(missed, view_status(places, r.xyz4, camera=cam), strict=True):
                ids = [p.truth for p in series[t.track_id] if p.truth is not None]
                truth = Counter(ids).most_common(1)[0][0] if ids else None
                verdicts.append(ViewVerdict(pid, r.week, t.track_id, v, truth, truth in r.in_image))
    return series


def plant_peers(series: dict[str, list[Point]], rules: AlertRules) -> dict[str, PeerGrowth]:
    """Each plant's growth between its visits from its tracks' series (``service.core.alerts.peer_growth``)."""
    by_plant: dict[str, dict[str, list[SeriesPoint]]] = {}
    for tid, pts in series.items():
        by_plant.setdefault(tid.rsplit("-T", 1)[0], {})[tid] = [p.sp for p in pts]
    return {pid: peer_growth(s, rules) for pid, s in by_plant.items()}


def alerts_of(series: dict[str, list[Point]], rules: AlertRules) -> dict[str, list[AlertCandidate]]:
    """Every track's shrink candidates over its whole series, given its plant's peers' growth."""
    peers = plant_peers(series, rules)
    out = {}
    for tid, pts in series.items():
        pts = sorted(pts, key=lambda p: p.sp.captured_at)
        pg = peers[tid.rsplit("-T", 1)[0]]
        out[tid] = evaluate_leaf([p.sp for p in pts], rules, newest_only=False, peers=pg, leaf_id=tid)
    return out


def episodes(cands: Sequence[AlertCandidate], order: dict[str, int]) -> list[list[AlertCandidate]]:
    """Candidates of one leaf grouped as the service keeps them: one open alert per leaf and kind, so a
    candidate within two points of the previous one (``order``: scan id -> position in the leaf's series)
    updates that alert (an upgrade to confirmed, or a repeat) instead of opening another."""
    out: list[list[AlertCandidate]] = []
    last = -10
    for c in sorted(cands, key=lambda c: order[c.scan_id or ""]):
        k = order[c.scan_id or ""]
        if out and k - last <= 2:
            out[-1].append(c)
        else:
            out.append([c])
        last = k
    return out


def one_per_visit(series: dict[str, list[Point]], rules: AlertRules) -> dict[str, list[Point]]:
    """Each track's observations with one per week (visit): of several views, the one the service's rule
    would judge (``service.core.alerts.visit_representative``: of the sizes the shrink rule takes, the one
    with the smallest sigma). One view: unchanged. (The service groups a visit's scans by time,
    ``AlertRules.visit_minutes``; here the week is known.)"""
    out: dict[str, list[Point]] = {}
    for tid, pts in series.items():
        by_week: dict[int, list[Point]] = {}
        for p in pts:
            by_week.setdefault(p.week, []).append(p)
        kept = []
        for _w, ps in sorted(by_week.items()):
            rep = visit_representative([p.sp for p in ps], rules)
            kept.append(next(p for p in ps if p.sp is rep))
        out[tid] = kept
    return out


def same_visit_alerts(series: dict[str, list[Point]], rules: AlertRules) -> tuple[int, int]:
    """(shrink alerts, those whose previous size is a view of the same visit) when the rules get every
    view's size, without ``one_per_visit``: what a service that took each view for a visit would raise."""
    total = same = 0
    for pts in series.values():
        pts = sorted(pts, key=lambda p: p.sp.captured_at)
        week = {p.sp.scan_id: p.week for p in pts}
        for a in evaluate_leaf([p.sp for p in pts], rules, newest_only=False):
            total += 1
            prev = str(a.evidence["previous"]["scan_id"]).split("+")[0]  # a lookback mean joins its scans
            same += week.get(prev) == week[a.scan_id or ""]
    return total, same


@dataclass
class Result:
    """Counts over alerts (one per leaf episode, see :func:`episodes`) and observable events; ``*_c``: the
    same for the alerts that were (or became) ``confirmed``."""

    tp: int = 0
    fp: Counter[str] = field(default_factory=Counter)
    tp_c: int = 0
    fp_c: int = 0
    late: int = 0
    events: int = 0
    found: int = 0
    found_c: int = 0
    scans: int = 0  # plant-scans ...
    scans_out_of_view: int = 0  # ... where some missed track was out_of_view
    views: Counter[str] = field(default_factory=Counter)  # "verdict:truth" of the missed tracks' tests
    events_all: int = 0
    found_all: int = 0
    # the counted events whose TRUE projected length fell by at least --detectable-fraction between the
    # week before and the event's weeks (growth can hide a shrink), and how many of them were alerted
    events_clear: int = 0
    found_clear: int = 0
    missed: Counter[str] = field(default_factory=Counter)
    missed_drops: list[str] = field(default_factory=list)
    # "cause: scan message [the track's observations up to it: week, true leaf, length, * = flagged]"
    false_alerts: list[str] = field(default_factory=list)
    healthy_leaf_weeks: int = 0
    wilt_alerts: int = 0  # leaf_wilting alerts (plant-scans) ...
    wilt_right: int = 0  # ... in a week the plant has a wilting compound leaf, or the week after
    wilt_onsets: int = 0  # plant-weeks where a compound leaf starts to wilt ...
    wilt_found: int = 0  # ... with a leaf_wilting alert

    def add(self, o: Result) -> None:
        """Add another season's counts (counters, lists and numbers field by field)."""
        for f in fields(self):
            mine = getattr(self, f.name)
            if isinstance(mine, Counter):
                mine.update(getattr(o, f.name))
            elif isinstance(mine, list):
                mine.extend(getattr(o, f.name))
            else:
                setattr(self, f.name, mine + getattr(o, f.name))

    @property
    def precision(self) -> float:
        n = self.tp + sum(self.fp.values())
        return self.tp / n if n else math.nan

    @property
    def recall(self) -> float:
        return self.found / self.events if self.events else math.nan

    @property
    def precision_c(self) -> float:
        return self.tp_c / (self.tp_c + self.fp_c) if self.tp_c + self.fp_c else math.nan

    @property
    def recall_c(self) -> float:
        return self.found_c / self.events if self.events else math.nan

    @property
    def detectable_recall(self) -> float:
        return self.found_clear / self.events_clear if self.events_clear else math.nan


def score(
    season: Season,
    series: dict[str, list[Point]],
    rules: AlertRules,
    min_visible: float,
    detectable_fraction: float = 0.10,
    verdicts: list[ViewVerdict] | None = None,
) -> Result:
    res = Result()

    def ok(sp: SeriesPoint) -> bool:  # a size the shrink rule takes
        return sp.valid

    true_len: dict[tuple[str, int], float] = {
        (lid, r.week): v for recs in season.plants.values() for r in recs for lid, v in r.true_length.items()
    }
    # every observation of each true leaf: (week, track, valid)
    seen: dict[str, list[tuple[int, str, bool]]] = {}
    for tid, pts in series.items():
        for p in pts:
            if p.truth is not None:
                seen.setdefault(p.truth, []).append((p.week, tid, ok(p.sp)))
    visible: dict[str, dict[int, float]] = {}
    wilting: set[tuple[str, int]] = set()
    for recs in season.plants.values():
        for r in recs:
            for lid, v in r.visible.items():  # several views: the best-placed one's
                vw = visible.setdefault(lid, {})
                vw[r.week] = max(v, vw.get(r.week, 0.0))
            wilting.update((lid, r.week) for lid in r.wilting)

    def windows(lid: str) -> list[tuple[int, int]]:
        valid_w = sorted(w for w, _t, ok in seen.get(lid, []) if ok)
        # a confirmed alert (rules.confirm_scans) comes that many valid scans later
        out = []
        for s, e, _f in season.events.get(lid, []):
            end = max(e + 1, min((x for x in valid_w if x >= s), default=e + 1))
            later = [x for x in valid_w if x > end][: rules.confirm_scans]
            out.append((s, later[-1] if later else end + rules.confirm_scans))
        return out

    hits: set[tuple[str, int]] = set()
    hits_c: set[tuple[str, int]] = set()
    cands = alerts_of(series, rules)
    for tid, pts in series.items():
        pts = sorted(pts, key=lambda p: p.sp.captured_at)
        by_scan = {p.sp.scan_id: k for k, p in enumerate(pts)}
        for ep in episodes(cands[tid], by_scan):
            a = ep[0]
            confirmed = any(c.severity == "confirmed" for c in ep)
            k = by_scan[a.scan_id or ""]
            p = pts[k]
            wins = windows(p.truth) if p.truth is not None else []
            inside = [j for j, (s, e) in enumerate(wins) if s <= p.week <= e]
            if inside:
                res.tp += 1
                res.tp_c += confirmed
                hits.update((str(p.truth), j) for j in inside)
                if confirmed:
                    hits_c.update((str(p.truth), j) for j in inside)
                continue
            if any(e < p.week <= e + 2 for _s, e in wins):
                res.late += 1
                continue
            ref = by_scan.get(str(a.evidence.get("previous", {}).get("scan_id")))
            prev = [pts[ref]] if ref is not None else [q for q in pts[:k] if q.sp.usable]
            if p.truth is None:
                cause = "no leaf"
            elif prev and prev[-1].truth != p.truth:
                cause = "switch"  # the reference size the alert was judged against is another leaf's
            elif (p.truth, p.week) in wilting:
                cause = "wilting"
            else:
                cause = "measured"
            res.fp[cause] += 1
            res.fp_c += confirmed
            trail = ", ".join(
                f"w{q.week} {q.truth} {q.sp.value_mm:.1f}{'' if ok(q.sp) else '*'}" for q in pts[: k + 1]
            )
            tier = "confirmed" if confirmed else "suspected"
            res.false_alerts.append(f"{cause} ({tier}): {p.sp.scan_id} {a.message} [{trail}]")
        for j, p in enumerate(pts):
            truth = p.truth
            if (
                j > 0
                and ok(p.sp)
                and truth is not None
                and not any(s <= p.week <= e for s, e in windows(truth))
            ):
                res.healthy_leaf_weeks += 1
    for lid, evs in season.events.items():
        vis = visible.get(lid, {})
        obs = seen.get(lid, [])
        for j, ((s, e), (_s, ev_end, frac)) in enumerate(zip(windows(lid), evs, strict=True)):
            res.events_all += 1
            res.found_all += (lid, j) in hits
            inside_w = [w for w in range(s, e + 1) if vis.get(w, 0.0) >= min_visible]
            if vis.get(s - 1, 0.0) < min_visible or not inside_w:
                continue
            res.events += 1
            ref = true_len.get((lid, s - 1), math.nan)
            low = min((true_len.get((lid, w), math.inf) for w in range(s, ev_end + 1)), default=math.inf)
            clear = bool(ref > 0 and ref - low >= detectable_fraction * ref)
            res.events_clear += clear
            res.found_c += (lid, j) in hits_c
            if (lid, j) in hits:
                res.found += 1
                res.found_clear += clear
                continue
            before = [o for o in obs if o[0] == s - 1]
            during = [o for o in obs if s <= o[0] <= e]
            if not before or not during:
                cause = "undetected"
            elif not any(o[2] for o in before) or not any(o[2] for o in during):
                cause = "flagged"
            elif not ({o[1] for o in before if o[2]} & {o[1] for o in during if o[2]}):
                cause = "split"
            else:
                cause = "small"
                tid = next(iter({o[1] for o in before if o[2]} & {o[1] for o in during if o[2]}))
                pts = {p.week: p.sp for p in series[tid]}
                p0 = pts[s - 1]
                p1 = min(
                    (pts[w] for w in range(s, e + 1) if w in pts and ok(pts[w])), key=lambda q: q.value_mm
                )
                v0, v1 = p0.value_mm, p1.value_mm
                res.missed_drops.append(
                    f"{lid} {frac:.0%} true, {1 - v1 / v0:.0%} measured ({v0:.1f} +- {p0.sigma_mm:.1f} -> "
                    f"{v1:.1f} +- {p1.sigma_mm:.1f} mm, width {p0.width_mm:.1f} -> {p1.width_mm:.1f} mm)"
                )
            res.missed[cause] += 1
    _score_wilting(season, series, rules, res)
    if verdicts is not None:
        res.scans = sum(len(recs) for recs in season.plants.values())
        res.scans_out_of_view = len({(v.plant, v.week) for v in verdicts if v.view == "out_of_view"})
        res.views.update(f"{v.view}:{'in image' if v.in_image else 'outside'}" for v in verdicts)
    return res


def _score_wilting(season: Season, series: dict[str, list[Point]], rules: AlertRules, res: Result) -> None:
    """leaf_wilting alerts per plant and week (evaluate_wilting on the tracks linked by the droop pass in that
    week's views) against the truth: right when the plant has a wilting compound leaf that week or the week
    before (recovery)."""
    drooped: dict[tuple[str, int], set[str]] = {}
    for tid, pts in series.items():
        for p in pts:
            if "drooped" in p.sp.flags:
                drooped.setdefault((p.sp.scan_id.rsplit("-w", 1)[0], p.week), set()).add(tid)
    for pid, recs in season.plants.items():
        weeks: dict[int, set[str]] = {}  # the week's wilting leaves (several views: one visit)
        for r in recs:
            weeks.setdefault(r.week, set()).update(r.wilting)
        wilting = {w for w, s in weeks.items() if s}
        prev: set[str] = set()
        for w, now in sorted(weeks.items()):
            alert = bool(evaluate_wilting(sorted(drooped.get((pid, w), ())), rules))
            res.wilt_alerts += alert
            res.wilt_right += alert and (w in wilting or w - 1 in wilting)
            if now - prev:
                res.wilt_onsets += 1
                res.wilt_found += alert
            prev = now


def _params_tag(args: argparse.Namespace) -> str:
    """'' for the detector's defaults, else a short hash of its overrides (one cache file each)."""
    import hashlib  # noqa: PLC0415
    import json  # noqa: PLC0415

    ov = args.detector_overrides if args.detector == "classical" else {}
    tag = "_" + hashlib.sha256(json.dumps(ov, sort_keys=True).encode()).hexdigest()[:10] if ov else ""
    views = parse_views(getattr(args, "views", ""))
    if views != parse_views(""):
        tag += "_v" + "_".join(f"{az:g}:{el:g}" for az, el in views)
    return tag


def _cached_season(seed: int, args: argparse.Namespace) -> Season:
    if args.cache is None:
        return measure_season(seed, args)
    from service.core.detection.classical import CLASSICAL_VERSION  # noqa: PLC0415
    from service.core.types import PIPELINE_VERSION  # noqa: PLC0415

    key = (
        f"alerts_pipeline_s{seed}_p{args.plants}_w{args.weeks}_{args.width}_{args.detector}_r{args.event_rate:g}"
        f"_{'exact' if args.exact_frame else 'robot'}_{PIPELINE_VERSION}_{CLASSICAL_VERSION}{_params_tag(args)}"
        f"{'_fast' if seed in fast_seeds(args) else ''}_g.pkl"
    )
    f = args.cache / key
    if f.exists():  # plain containers (a pickled class of a script would be __main__'s)
        with f.open("rb") as fh:
            blob = pickle.load(fh)  # noqa: S301 - our own cache files
        plants = {pid: [ScanRecord(**r) for r in recs] for pid, recs in blob["plants"].items()}
        out = Season(blob["seed"], plants, blob["events"])
        if all(r.true_length for recs in plants.values() for r in recs):
            return out
        _add_true_lengths(out, args)  # a cache written before the true lengths were recorded
    else:
        out = measure_season(seed, args)
    args.cache.mkdir(parents=True, exist_ok=True)
    with f.open("wb") as fh:
        plain = {pid: [vars(r) for r in recs] for pid, recs in out.plants.items()}
        pickle.dump({"seed": out.seed, "plants": plain, "events": out.events}, fh)
    return out


def _add_true_lengths(season: Season, args: argparse.Namespace) -> None:
    """Fill each record's ``true_length`` from the simulator's plant states (no rendering needed)."""
    from service.synthetic.season import make_plants  # noqa: PLC0415
    from service.synthetic.truth import leaf_truth  # noqa: PLC0415

    cfg = season_config(season.seed, args)
    for plant in make_plants(args.plants, args.weeks, seed=season.seed, config=cfg):
        for r in season.plants.get(plant.plant_id, []):
            r.true_length = {
                lf.leaf_id: float(leaf_truth(lf)["projected_length_mm"]) for lf in plant.state(r.week).leaves
            }


def summary(r: Result) -> str:
    """One line of a result: both tiers' precision and recall over observable events, false alerts per 1000
    healthy leaf-weeks, the missed events by cause, the unobservable events apart, the out-of-view tests."""
    n, fp = r.tp + sum(r.fp.values()), sum(r.fp.values())
    hw = max(r.healthy_leaf_weeks, 1)
    unobs, unobs_found = r.events_all - r.events, r.found_all - r.found
    return (
        f"confirmed+suspected: precision {r.precision:.3f} ({r.tp}/{n}) recall {r.recall:.3f} "
        f"({r.found}/{r.events})  confirmed: precision {r.precision_c:.3f} ({r.tp_c}/{r.tp_c + r.fp_c}) recall "
        f"{r.recall_c:.3f} ({r.found_c}/{r.events})  false alerts per 1000 healthy leaf-weeks "
        f"{1000.0 * fp / hw:.2f} (confirmed {1000.0 * r.fp_c / hw:.2f}; {fp}/{r.healthy_leaf_weeks}: "
        f"{dict(r.fp)})  missed {dict(r.missed)}  detectable {r.detectable_recall:.3f} "
        f"({r.found_clear}/{r.events_clear})  unobservable events found {unobs_found}/{unobs}  late repeats "
        f"{r.late}  scans with a track out_of_view {r.scans_out_of_view}/{r.scans} "
        f"({r.scans_out_of_view / max(r.scans, 1):.1%}; tests {dict(sorted(r.views.items()))})  "
        f"leaf_wilting right {r.wilt_right}/{r.wilt_alerts}, onsets found {r.wilt_found}/{r.wilt_onsets}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0", help="simulated seasons, comma-separated")
    ap.add_argument("--plants", type=int, default=8)
    ap.add_argument("--weeks", type=int, default=10)
    ap.add_argument("--width", type=int, default=960, help="render width (the demo's; 1920 = full Zivid)")
    ap.add_argument("--detector", choices=["classical", "truth"], default="classical")
    ap.add_argument(
        "--event-rate", type=float, default=3.0, help="simulator shrink/wilt/prune rate multiplier"
    )
    ap.add_argument("--exact-frame", action="store_true", help="no robot pose error (as the demo uploads)")
    ap.add_argument(
        "--min-visible", type=float, default=0.8, help="recall counts events of leaves this visible"
    )
    ap.add_argument(
        "--params", default="", help="JSON object of TrackingParams overrides (by name or by stage)"
    )
    ap.add_argument(
        "--detector-params",
        default="",
        help="JSON object of ClassicalParams overrides (as LEAFGROW_DETECTOR_PARAMS)",
    )
    ap.add_argument("--rules", default="", help="JSON object of AlertRules overrides")
    ap.add_argument(
        "--detectable-fraction",
        type=float,
        default=0.10,
        help="true projected-length drop that makes an event detectable (the rule's 10 %% floor)",
    )
    ap.add_argument(
        "--views",
        default="",
        help="viewpoints 'AZ:EL,...' in degrees (default: the simulator's camera, -90:50); several: each "
        "plant-week is scanned from each, the alert rules get one size per week (see one_per_visit)",
    )
    ap.add_argument(
        "--fast-seeds",
        default="",
        help="seasons (comma-separated, also to be listed in --seeds) simulated fast-growing with tip losses "
        "(FAST: the plant grows about 10-20 %% a week, a leaflet now and then loses 20-30 %% of its length, "
        "little width)",
    )
    ap.add_argument("--cache", type=Path, default=None, help="cache the measured seasons here")
    ap.add_argument("--verbose", action="store_true", help="list the missed events and the false alerts")
    ap.add_argument("--no-progress", dest="progress", action="store_false")
    args = ap.parse_args(argv)
    import json  # noqa: PLC0415

    args.detector_overrides = json.loads(args.detector_params) if args.detector_params else {}
    params = TrackingParams.from_overrides(json.loads(args.params)) if args.params else TrackingParams()
    rules = AlertRules.from_dict(json.loads(args.rules)) if args.rules else AlertRules()
    total = Result()
    t0 = time.perf_counter()
    for seed in [int(s) for s in args.seeds.split(",") if s.strip()]:
        season = _cached_season(seed, args)
        verdicts: list[ViewVerdict] = []
        every = track_season(season, params, verdicts)
        r = score(
            season, one_per_visit(every, rules), rules, args.min_visible, args.detectable_fraction, verdicts
        )
        total.add(r)
        if len(parse_views(args.views)) > 1:
            n_all, n_same = same_visit_alerts(every, rules)
            print(
                f"[seed {seed}] given every view's size the rules propose {n_all} shrink-alert candidates, "
                f"{n_same} of them between two views of one visit"
            )
        print(f"[seed {seed}{' fast' if seed in fast_seeds(args) else ''}] {summary(r)}")
        if args.verbose and r.missed_drops:
            print("   small drops:", "; ".join(r.missed_drops))
        if args.verbose:
            for line in r.false_alerts:
                print("   false alert", line)
    print(f"[{args.detector}, {args.plants}x{args.weeks}, seeds {args.seeds}] {summary(total)}  "
          f"{time.perf_counter() - t0:.0f} s")  # fmt: skip
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    raise SystemExit(main())
