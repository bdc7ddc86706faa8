"""Leaf-tracking accuracy benchmark.

Sources (``--source``, default ``all``):

* ``sim``: simulated seasons from ``service.synthetic`` (truth leaves in the scan's frame, with the
  simulator's pose jitter), turned into detections with measurement noise (centroid, normal, size),
  missed detections (low visible fraction and a random few %), border/occluded flags from the truth;
* ``measured``: the same seasons through the real measurement (``service.adapters.fitters.measure``),
  measured leaves matched to truth leaves via the mask labels (only when that module exists);
* ``toy``: the stand-alone toy plant used by the unit tests (no simulator needed);
* ``real``: the real two-date TomatoPGT tomato scan (instance ids persist across dates).

Scores: *link accuracy* = share of observations (after the first scan) that join the track whose previous
observation was the same true leaf, or start a new track when the true leaf is new; *purity* = share of
observations whose track's majority true leaf is their own; plus the counts of ID switches and of
spurious new tracks. Also compares with a naive peer (no pose correction) measured in the same run.
For simulated seasons the wrong links are broken down by cause (first that applies): ``wilt`` (the
leaf's compound leaf is wilting), ``gap`` (the leaf was missed in the previous scan), ``young`` (last
seen < 30 mm long), ``new`` (a leaf seen for the first time), ``shrink`` (shrink event), ``sibling``
(confused with a leaflet of the same compound leaf), ``other``; "gap N (K taken)": K of the N gap
errors are leaves whose track another leaf had taken while they were missed (the echo of that
earlier wrong link, counted under its own cause); "young N (own track: took a sibling S, unmatched U)":
of the N young errors, S are leaves whose own track (still holding the leaf) took a sibling leaflet's
detection instead (near-ties between young siblings) and U are leaves whose own track was left
unmatched (the true pair gated out or dearer than the alternatives).

The simulated detections carry the leaf's long axis by default (the measurement measures it,
``LeafMeasurement.axis``); ``--no-axis`` also reports the tracker without it.

Parameter search (``--search N``): a seeded hill climb over the :class:`TrackingParams` settings on
training seasons (simulated seeds ``--train-seeds``, 4 plants x 8 weeks, sim truth + noise in the robot
frame; measured seeds ``--train-measured``, 3 plants x 6 weeks), then the start and the found settings
are scored on ``--seed`` (held out; never tuned on). ``--params JSON`` overrides the defaults.

    .venv/bin/python bench/tracking.py --source all --plants 8 --weeks 10
    .venv/bin/python bench/tracking.py --search 60 --seed 0 --cache /tmp/leafgrow-bench
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import pickle
import random
import sys
import time
from collections import Counter
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.core.tracking import (  # noqa: E402
    LeafDetection,
    TrackingParams,
    TrackState,
    track_scan,
    updated_tracks,
)


@dataclass(frozen=True)
class TruthInfo:
    """What the simulator knows about a true leaf in one scan (for the failure breakdown)."""

    compound_id: str
    length_mm: float
    wilting: bool
    shrinking: bool


# detections, their true leaf ids, and (simulator only) the scan's true leaves by id
ScanObs = tuple[list[LeafDetection], list[Hashable], dict[Hashable, TruthInfo]]
CAUSES = ("wilt", "gap", "young", "new", "shrink", "sibling", "other")


def _truth_info(leaves: Sequence[Any]) -> dict[Hashable, TruthInfo]:
    out: dict[Hashable, TruthInfo] = {}
    for lf in leaves:
        ev = [e for e in _get(lf, "events", []) or [] if e.get("active")]
        out[_get(lf, "leaf_id")] = TruthInfo(
            compound_id=str(_get(lf, "compound_id", "")),
            length_mm=float(_get(lf, "length_mm", math.nan)),
            wilting=any(e.get("type") == "wilt" for e in ev),
            shrinking=any(e.get("type") == "shrink" for e in ev),
        )
    return out


@dataclass
class Score:
    link_ok: int = 0
    links: int = 0
    pure: int = 0
    n_obs: int = 0
    switches: int = 0  # matched to a track whose last leaf was another true leaf
    spurious_new: int = 0  # new track for an already tracked true leaf
    missed_new: int = 0  # a new true leaf matched to an existing track
    low_conf_wrong: int = 0
    wrong: int = 0
    mature_links: int = 0  # links of leaves last seen >= 30 mm long
    mature_ok: int = 0
    causes: Counter[str] = field(default_factory=Counter)  # wrong links by cause (simulator only)
    # "gap" links whose leaf's last track had meanwhile been taken by another leaf (the gap error is
    # then the echo of that earlier wrong link: the leaf's track is gone whatever the tracker does)
    gap_taken: int = 0
    # "young" links whose leaf's own track (still holding it as its latest leaf) took a sibling's
    # detection instead (a near-tie between young siblings), or was left unmatched in this scan
    young_sibling: int = 0
    young_unmatched: int = 0

    def add(self, o: Score) -> None:
        for k in self.__dataclass_fields__:
            setattr(self, k, getattr(self, k) + getattr(o, k))

    def causes_text(self) -> str:
        if not self.causes:
            return ""
        txt = " ".join(f"{c} {self.causes[c]}" for c in CAUSES if self.causes[c])
        if self.causes["gap"]:
            txt = txt.replace(
                f"gap {self.causes['gap']}", f"gap {self.causes['gap']} ({self.gap_taken} taken)"
            )
        if self.causes["young"]:
            txt = txt.replace(
                f"young {self.causes['young']}",
                f"young {self.causes['young']} (own track: took a sibling {self.young_sibling}, "
                f"unmatched {self.young_unmatched})",
            )
        return "wrong by cause: " + txt

    @property
    def link_accuracy(self) -> float:
        return self.link_ok / max(self.links, 1)

    @property
    def mature_accuracy(self) -> float:
        return self.mature_ok / max(self.mature_links, 1)

    @property
    def purity(self) -> float:
        return self.pure / max(self.n_obs, 1)


def score_season(scans: Iterable[ScanObs], params: TrackingParams | None = None) -> Score:
    """Track one plant's season and score it against the truth ids."""
    counter = itertools.count()
    tracks: list[TrackState] = []
    last_truth: dict[str, Hashable] = {}
    seen: set[Hashable] = set()
    last_len: dict[Hashable, float] = {}
    track_truth: dict[str, list[Hashable]] = {}
    last_scan: dict[Hashable, int] = {}
    last_track: dict[Hashable, str] = {}  # true leaf -> the track of its latest observation
    prev_info: dict[Hashable, TruthInfo] = {}
    sc = Score()
    for s_i, (dets, truth, info) in enumerate(scans):
        res = track_scan(tracks, dets, scan_index=s_i, params=params)
        new_of: dict[int, str] = {}  # detection index -> its new track
        tracks = updated_tracks(
            tracks, dets, res, new_id=lambda i, b=new_of: b.setdefault(i, f"t{next(counter)}")
        )
        pos = {d.index: k for k, d in enumerate(dets)}
        got_leaf = {
            a.track_id: truth[pos[a.detection_index]] for a in res.assignments if a.track_id is not None
        }
        for a in res.assignments:
            leaf = truth[pos[a.detection_index]]
            tid = a.track_id if a.track_id is not None else new_of[a.detection_index]
            if s_i > 0:
                sc.links += 1
                if a.track_id is None:
                    ok = leaf not in seen
                    sc.spurious_new += not ok
                else:
                    ok = last_truth.get(a.track_id) == leaf
                    if not ok:
                        if leaf in seen:
                            sc.switches += 1
                        else:
                            sc.missed_new += 1
                sc.link_ok += ok
                if last_len.get(leaf, 0.0) >= 30.0:
                    sc.mature_links += 1
                    sc.mature_ok += ok
                if not ok:
                    sc.wrong += 1
                    sc.low_conf_wrong += a.confidence < 0.5
                    if info:
                        other = last_truth.get(a.track_id) if a.track_id is not None else None
                        cause = _cause(leaf, other, s_i, info, prev_info, seen, last_scan)
                        sc.causes[cause] += 1
                        if cause == "gap" and last_truth.get(last_track.get(leaf, "")) != leaf:
                            sc.gap_taken += 1
                        own = last_track.get(leaf, "")
                        if cause == "young" and last_truth.get(own) == leaf:
                            taker = got_leaf.get(own)
                            if taker is None:
                                sc.young_unmatched += 1
                            elif getattr(info.get(taker), "compound_id", None) == info[leaf].compound_id:
                                sc.young_sibling += 1
            last_truth[tid] = leaf
            last_track[leaf] = tid
            last_len[leaf] = dets[pos[a.detection_index]].length_mm
            track_truth.setdefault(tid, []).append(leaf)
            seen.add(leaf)
            last_scan[leaf] = s_i
        prev_info = info
    sc.pure = sum(max(v.count(x) for x in set(v)) for v in track_truth.values())
    sc.n_obs = sum(len(v) for v in track_truth.values())
    return sc


def _cause(
    leaf: Hashable,
    other: Hashable | None,
    s_i: int,
    info: dict[Hashable, TruthInfo],
    prev_info: dict[Hashable, TruthInfo],
    seen: set[Hashable],
    last_scan: dict[Hashable, int],
) -> str:
    """Why a wrong link happened (the first cause that applies; see the module docstring)."""
    me, before = info[leaf], prev_info.get(leaf)
    if me.wilting or (before is not None and before.wilting):
        return "wilt"
    if leaf in seen and last_scan[leaf] < s_i - 1:
        return "gap"
    if before is not None and before.length_mm < 30.0:
        return "young"
    if leaf not in seen:
        return "new"
    if me.shrinking:
        return "shrink"
    if other is not None:
        o = info.get(other) or prev_info.get(other)
        if o is not None and o.compound_id == me.compound_id:
            return "sibling"
    return "other"


# ----------------------------------------------------------------------------------------------------
# simulator truth -> noisy detections


def _get(obj: Any, key: str, default: Any = None) -> Any:
    if isinstance(obj, dict):
        return obj.get(key, default)
    return getattr(obj, key, default)


def _noisy_detections(
    leaves: Sequence[Any], rng: np.random.Generator, *, pos_sigma: float, angle_sigma_deg: float,
    size_sigma: float, miss_rate: float, min_visible: float, use_axis: bool = False,
) -> ScanObs:  # fmt: skip
    dets: list[LeafDetection] = []
    truth: list[Hashable] = []
    order = rng.permutation(len(leaves))
    for k in order.tolist():
        lf = leaves[k]
        vis = float(_get(lf, "visible_fraction", 1.0))
        if vis < min_visible or rng.random() < miss_rate:
            continue
        c = np.asarray(_get(lf, "centroid_mm"), dtype=float) + rng.normal(0, pos_sigma, 3)
        n = np.asarray(_get(lf, "normal"), dtype=float)
        n = n + rng.normal(0, math.radians(angle_sigma_deg), 3)
        n = n / np.linalg.norm(n) * (1 if rng.random() < 0.5 else -1)
        flags: list[str] = []
        if _get(lf, "truncated", False):
            flags.append("border")
        if vis < 0.85:
            flags.append("occluded")
        shrink = vis if flags else 1.0  # cut-off / hidden leaves measure smaller
        L = float(_get(lf, "length_mm")) * shrink * (1 + rng.normal(0, size_sigma))
        W = float(_get(lf, "width_mm")) * min(1.0, shrink + 0.2) * (1 + rng.normal(0, size_sigma))
        axis: tuple[float, ...] = (math.nan, math.nan, math.nan)
        if use_axis and _get(lf, "tip_mm") is not None:
            ax = np.asarray(_get(lf, "tip_mm"), dtype=float) - np.asarray(_get(lf, "base_mm"), dtype=float)
            # a cut-off / hidden leaf's axis is that of its visible part: noisier, and now and then
            # any in-plane direction (rates in line with this bench's measured seasons)
            p_bad = 0.3 if "border" in flags else (0.08 if flags else 0.0)
            if rng.random() < p_bad:
                ax = np.cross(n, rng.normal(size=3))
            else:
                sig = angle_sigma_deg * (1.4 if flags else 1.0)
                ax = ax / np.linalg.norm(ax) + rng.normal(0, math.radians(sig), 3)
            axis = tuple((ax / np.linalg.norm(ax)).tolist())
        dets.append(
            LeafDetection(len(dets), tuple(c.tolist()), tuple(n.tolist()), L, W, True, tuple(flags), axis)  # type: ignore[arg-type]
        )
        truth.append(_get(lf, "leaf_id"))
    return dets, truth, _truth_info(leaves)


def _sim_config(full_res: bool) -> Any:
    from service.synthetic import SimConfig  # noqa: PLC0415

    cfg = SimConfig()
    return cfg if full_res else cfg.at_resolution(960, 600)


def _sim_scans_by_plant(
    n_plants: int, n_weeks: int, seed: int, full_res: bool = False
) -> dict[Any, list[Any]]:
    from service.synthetic import simulate_season  # noqa: PLC0415

    out: dict[Any, list[Any]] = {}
    for scan in simulate_season(n_plants, n_weeks, seed=seed, config=_sim_config(full_res)):
        out.setdefault(scan.plant_id, []).append(scan)
    for v in out.values():
        v.sort(key=lambda s: s.week)
    return out


def _cached(cache: Path | None, key: str, make: Any) -> Any:
    """``make()``, or its pickled result under ``cache`` (opt-in, for iterating; delete to refresh)."""
    if cache is None:
        return make()
    f = cache / f"{key}.pkl"
    if f.exists():
        with f.open("rb") as fh:
            return pickle.load(fh)  # noqa: S301 - our own cache files
    out = make()
    cache.mkdir(parents=True, exist_ok=True)
    with f.open("wb") as fh:
        pickle.dump(out, fh)
    return out


def _sim_truth(
    n_plants: int, n_weeks: int, seed: int, full_res: bool, cache: Path | None
) -> dict[Any, list[tuple[np.ndarray, list[dict[str, Any]]]]]:
    """Per plant, per week: (robot pose error (4, 4), the truth leaves) of a simulated season."""

    def make() -> dict[Any, list[tuple[np.ndarray, list[dict[str, Any]]]]]:
        return {
            pid: [(pose_error(s, full_res), list(s.truth["leaves"])) for s in scans]
            for pid, scans in _sim_scans_by_plant(n_plants, n_weeks, seed, full_res).items()
        }

    return _cached(cache, f"simtruth_s{seed}_p{n_plants}_w{n_weeks}_{'full' if full_res else 'half'}", make)


def pose_error(scan: Any, full_res: bool = False) -> np.ndarray:
    """(4, 4) world -> "reported world" motion of a robot that trusts its NOMINAL pose while the camera
    really is at the jittered one: p_reported = P_nominal @ inv(P_actual) @ p_world. (The simulator's
    clouds are in the exact world frame, i.e. with the jitter already compensated.)"""
    from service.synthetic.camera import nominal_pose  # noqa: PLC0415

    return nominal_pose(_sim_config(full_res)) @ np.linalg.inv(np.asarray(scan.camera.pose, dtype=float))


def _moved_leaves(leaves: Sequence[dict[str, Any]], E: np.ndarray) -> list[dict[str, Any]]:
    out = []
    for lf in leaves:
        d = dict(lf)
        d["centroid_mm"] = (E[:3, :3] @ np.asarray(lf["centroid_mm"], dtype=float) + E[:3, 3]).tolist()
        d["normal"] = (E[:3, :3] @ np.asarray(lf["normal"], dtype=float)).tolist()
        for key in ("base_mm", "tip_mm"):
            if key in lf:
                d[key] = (E[:3, :3] @ np.asarray(lf[key], dtype=float) + E[:3, 3]).tolist()
        out.append(d)
    return out


def _sim_seasons(
    truth: dict[Any, list[tuple[np.ndarray, list[dict[str, Any]]]]],
    seed: int,
    args: argparse.Namespace,
    *,
    robot_frame: bool,
    use_axis: bool,
) -> list[list[ScanObs]]:
    """Noisy detections of every scan (seeded by ``seed``), in the robot's frame or the exact one."""
    rng = np.random.default_rng(seed)
    seasons: list[list[ScanObs]] = []
    for scans in truth.values():
        season = []
        for E, leaves in scans:
            season.append(
                _noisy_detections(
                    _moved_leaves(leaves, E if robot_frame else np.eye(4)),
                    rng,
                    pos_sigma=args.pos_sigma,
                    angle_sigma_deg=args.angle_sigma,
                    size_sigma=args.size_sigma,
                    miss_rate=args.miss_rate,
                    min_visible=args.min_visible,
                    use_axis=use_axis,
                )  # fmt: skip
            )
        seasons.append(season)
    return seasons


def run_sim(n_plants: int, n_weeks: int, seed: int, args: argparse.Namespace) -> None:
    t0 = time.perf_counter()
    try:
        truth = _sim_truth(n_plants, n_weeks, seed, args.full_res, args.cache)
    except ImportError as e:
        print(f"[sim] simulator not available ({e}); skipped")
        return
    t_sim = time.perf_counter() - t0
    extra = f"{len(truth)} plants {sum(len(x) for x in truth.values())} scans, sim {t_sim:.0f} s"
    runs = [("robot trusts nominal pose (jitter uncorrected)", True, True)]
    if args.no_axis:
        runs.append(("robot frame, no leaf axis", True, False))
    runs.append(("exact world frame", False, True))
    for name, robot, axis in runs:
        seasons = _sim_seasons(truth, seed, args, robot_frame=robot, use_axis=axis)
        _report(f"sim truth+noise, {name}", seasons, args.peers, extra=extra)


def _score_all(seasons: Sequence[Sequence[ScanObs]], params: TrackingParams) -> Score:
    sc = Score()
    for season in seasons:
        sc.add(score_season(season, params))
    return sc


def _report(
    name: str, seasons: list[list[ScanObs]], peers: Sequence[tuple[str, TrackingParams]], extra: str = ""
) -> None:
    for label, params in peers:
        t0 = time.perf_counter()
        sc = _score_all(seasons, params)
        dt = time.perf_counter() - t0
        n_scans = sum(len(s) for s in seasons)
        print(
            f"[{name}] {label:27s} link accuracy {100 * sc.link_accuracy:6.2f} % ({sc.link_ok}/{sc.links})  "
            f"purity {100 * sc.purity:6.2f} %  leaves >=30 mm {100 * sc.mature_accuracy:6.2f} % "
            f"({sc.mature_ok}/{sc.mature_links})  switches {sc.switches}  spurious new {sc.spurious_new}  "
            f"missed new {sc.missed_new}  wrong with conf<0.5 {sc.low_conf_wrong}/{sc.wrong}  "
            f"{sc.causes_text()}  {1000 * dt / max(n_scans, 1):.1f} ms/scan  {extra}"
        )


# the settings the parameter search may change, with their ranges (in this order: it fixes the
# search's random stream)
SEARCH_SPACE: dict[str, tuple[float, float]] = {
    "sigma_radial_mm": (5, 25), "sigma_tangential_mm": (5, 25), "sigma_vertical_mm": (5, 25),
    "gate_sigmas": (3, 7), "max_residual_mm": (50, 150), "sigma_angle_deg": (8, 40),
    "gate_angle_deg": (40, 90), "sigma_axis_deg": (6, 40), "gate_axis_deg": (30, 90),
    "growth_max_log": (1.0, 2.0), "growth_mid_mm": (12, 35), "growth_width_mm": (3, 12),
    "sigma_log_size": (0.1, 0.5), "sigma_log_size_young": (0.05, 0.6), "min_size_ratio": (0.3, 0.7),
    "max_size_ratio": (4, 12), "new_track_cost": (10, 40), "radial_per_mm": (0.5, 2.5),
    "up_per_mm": (-0.2, 1.2), "growth_sigma_radial": (0.1, 1.2), "growth_sigma_tangential": (0.1, 1.2),
    "growth_sigma_vertical": (0.1, 1.2),
    "local_radius_mm": (10, 80), "local_size_log_sigma": (0.2, 2.0), "local_prior_weight": (0.05, 3),
    "local_max_cost": (4, 25), "local_sigma_shrink": (0, 0.95), "axis_unreliable_weight": (0, 1),
    "pair_weight": (0, 20), "pair_radius_mm": (10, 60),
    "pair_unreliable_factor": (0.5, 8), "gap_carry_motion": (0, 1),
    "unreliable_sigma_per_length": (0, 0.3), "local_base_shrink": (0, 0.3),
}  # fmt: skip


def search_params(
    seasons: Sequence[Sequence[ScanObs]], start: TrackingParams, n_iter: int, *, seed: int = 0
) -> tuple[TrackingParams, float]:
    """Seeded hill climb: each step changes 1-3 settings of the best so far by a Gaussian step (a
    quarter of the range, clipped to it) and keeps the change when the link accuracy over all
    ``seasons`` rises."""
    rng = random.Random(seed)
    best, best_acc = start, _score_all(seasons, start).link_accuracy
    print(f"[search] start {100 * best_acc:.2f} %", flush=True)
    for it in range(n_iter):
        kw: dict[str, Any] = {}
        for k in rng.sample(list(SEARCH_SPACE), rng.choice([1, 1, 2, 3])):
            lo, hi = SEARCH_SPACE[k]
            cur = kw.get(k, best.flat()[k])
            kw[k] = min(hi, max(lo, float(cur) + rng.gauss(0, 0.25) * (hi - lo)))
        cand = best.with_overrides(**kw)
        acc = _score_all(seasons, cand).link_accuracy
        if acc > best_acc:
            best, best_acc = cand, acc
            print(
                f"[search] {it}: {100 * acc:.2f} % {json.dumps({k: round(v, 3) for k, v in kw.items()})}",
                flush=True,
            )
    return best, best_acc


def _seeds(text: str) -> list[int]:
    return [int(x.split(":")[0]) for x in text.split(",") if x.strip()]


def _seed_sizes(text: str, plants: int, weeks: int) -> list[tuple[int, int, int]]:
    """ "1:8x10,3,4" -> [(1, 8, 10), (3, plants, weeks), (4, plants, weeks)]."""
    out = []
    for x in text.split(","):
        if not x.strip():
            continue
        seed, _, size = x.partition(":")
        p, w = (int(v) for v in size.split("x")) if size else (plants, weeks)
        out.append((int(seed), p, w))
    return out


def run_search(args: argparse.Namespace) -> None:
    """Search on the training seasons (simulated seeds ``--train-seeds``, 4 plants x 8 weeks unless
    given as SEED:PLANTSxWEEKS, and measured seeds ``--train-measured``, 3 plants x 6 weeks), then
    score the start and the found settings on the held-out seed ``--seed`` (4 x 8 simulated, 3 x 6
    measured)."""
    train: list[list[ScanObs]] = []
    for sd, n_p, n_w in _seed_sizes(args.train_seeds, 4, 8):
        truth = _sim_truth(n_p, n_w, sd, args.full_res, args.cache)
        train += _sim_seasons(truth, sd, args, robot_frame=True, use_axis=True)
    for sd, n_p, n_w in _seed_sizes(args.train_measured, 3, 6):
        key = f"measured_s{sd}_p{n_p}_w{n_w}_{'full' if args.full_res else 'half'}_{_pipeline_version()}"
        train += _cached(
            args.cache, key, lambda sd=sd, n_p=n_p, n_w=n_w: _measured_seasons(n_p, n_w, sd, args.full_res)
        )
    start = args.peers[0][1]
    best, acc = search_params(train, start, args.search, seed=0)
    changed = {
        k: round(float(best.flat()[k]), 4) for k in SEARCH_SPACE if best.flat()[k] != start.flat()[k]
    }
    print(f"[search] training {100 * acc:.2f} %; changed: {json.dumps(changed)}")
    test = _sim_seasons(
        _sim_truth(4, 8, args.seed, args.full_res, args.cache),
        args.seed,
        args,
        robot_frame=True,
        use_axis=True,
    )
    _report(f"held-out sim seed {args.seed}", test, [("start settings", start), ("searched settings", best)])
    key = f"measured_s{args.seed}_p3_w6_{'full' if args.full_res else 'half'}_{_pipeline_version()}"
    mtest = _cached(args.cache, key, lambda: _measured_seasons(3, 6, args.seed, args.full_res))
    _report(
        f"held-out measured seed {args.seed}", mtest, [("start settings", start), ("searched settings", best)]
    )


def _pipeline_version() -> str:
    from service.core.types import PIPELINE_VERSION  # noqa: PLC0415

    return PIPELINE_VERSION


def run_toy(
    n_plants: int, n_weeks: int, seed: int, jitter_mm: float, jitter_deg: float,
    peers: Sequence[tuple[str, TrackingParams]],
) -> None:  # fmt: skip
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "core"))
    from test_tracking import toy_season  # noqa: PLC0415

    seasons: list[list[ScanObs]] = []
    for p in range(n_plants):
        seasons.append(
            [
                (s.detections, list(s.truth), {})
                for s in toy_season(
                    seed * 1000 + p,
                    weeks=n_weeks,
                    jitter_mm=jitter_mm,
                    jitter_deg=jitter_deg,
                    prune={6: [0, 1]},
                )
            ]
        )
    _report(f"toy +-{jitter_mm:g}mm +-{jitter_deg:g}deg", seasons, peers)


# ----------------------------------------------------------------------------------------------------
# measured leaves (real measurement pipeline on simulated scans)


def _measured_seasons(n_plants: int, n_weeks: int, seed: int, full_res: bool) -> list[list[ScanObs]]:
    from service.adapters.fitters import measure  # noqa: PLC0415
    from service.core.types import ScanCloud  # noqa: PLC0415

    seasons: list[list[ScanObs]] = []
    for scans in _sim_scans_by_plant(n_plants, n_weeks, seed, full_res).values():
        season: list[ScanObs] = []
        for s in scans:
            E = pose_error(s, full_res)
            xyz = np.asarray(s.cloud.xyz, dtype=np.float64) @ E[:3, :3].T + E[:3, 3]
            cloud = ScanCloud(xyz=xyz.astype(np.float32), rgb=s.cloud.rgb, camera=s.cloud.camera)
            m = measure(cloud, s.labels, method="leafgrow")
            by_label = {int(lf["label"]): lf["leaf_id"] for lf in s.truth["leaves"]}
            dets: list[LeafDetection] = []
            truth: list[Hashable] = []
            for i, leaf in enumerate(m.leaves):
                if int(leaf.label) not in by_label:
                    continue
                dets.append(LeafDetection.from_measurement(i, leaf))
                truth.append(by_label[int(leaf.label)])
            season.append((dets, truth, _truth_info(s.truth["leaves"])))
        seasons.append(season)
    return seasons


def run_measured(
    n_plants: int, n_weeks: int, seed: int, args: argparse.Namespace, full_res: bool = False
) -> None:
    try:
        import service.adapters.fitters  # noqa: F401, PLC0415
        import service.synthetic  # noqa: F401, PLC0415
    except ImportError as e:
        print(f"[measured] measurement or simulator not available ({e}); skipped")
        return
    t0 = time.perf_counter()
    key = f"measured_s{seed}_p{n_plants}_w{n_weeks}_{'full' if full_res else 'half'}_{_pipeline_version()}"
    seasons = _cached(args.cache, key, lambda: _measured_seasons(n_plants, n_weeks, seed, full_res))
    _report(
        "measured (fitters.measure)", seasons, args.peers, extra=f"measure {time.perf_counter() - t0:.0f} s"
    )


# ----------------------------------------------------------------------------------------------------
# real tomato, two dates


def _organs(path: Path, classes: set[int] | None) -> tuple[list[LeafDetection], list[Hashable]]:
    a = np.loadtxt(path)
    xyz = a[:, :3] * 1000.0  # metres -> mm
    cls = a[:, 6].astype(int)
    ins = a[:, 7].astype(int)
    dets: list[LeafDetection] = []
    truth: list[Hashable] = []
    for c, i in sorted(set(zip(cls.tolist(), ins.tolist(), strict=True))):
        if c < 0 or (classes is not None and c not in classes):
            continue
        p = xyz[(cls == c) & (ins == i)]
        if len(p) < 20:
            continue
        ctr = p.mean(axis=0)
        w, v = np.linalg.eigh(np.cov((p - ctr).T))
        proj = (p - ctr) @ v[:, ::-1]
        length = float(np.percentile(proj[:, 0], 99) - np.percentile(proj[:, 0], 1))
        width = float(np.percentile(proj[:, 1], 99) - np.percentile(proj[:, 1], 1))
        dets.append(LeafDetection(len(dets), tuple(ctr.tolist()), tuple(v[:, 0].tolist()), length, width))  # type: ignore[arg-type]
        truth.append((c, i))
    return dets, truth


def run_real(root: Path, peers: Sequence[tuple[str, TrackingParams]]) -> None:
    d = root / "tomatopgt"
    f1, f2 = d / "BFS_05082025_annotated_ext.txt", d / "BFS_05152025_annotated_ext.txt"
    if not (f1.exists() and f2.exists()):
        print(f"[real] {d} not found; skipped")
        return
    # class 3 = compound leaves, the only leaf class; instance ids persist across the two dates.
    # (Mixing organ classes - nodes, stalks, stem - in one assignment is not meaningful for a leaf
    # tracker, so they are left out.) Coordinates are metres: a ~25 mm seedling, far smaller than
    # the greenhouse plants the default mm gates are made for.
    for name, classes in (("compound leaves (class 3)", {3}),):
        s1, s2 = _organs(f1, classes), _organs(f2, classes)
        for pname, params in (("default params", peers[0][1]),):
            res0 = track_scan([], s1[0], scan_index=0, params=params)
            tracks = updated_tracks([], s1[0], res0, new_id=lambda i: f"t{i}")
            tid_truth = {tr.track_id: s1[1][k] for k, tr in enumerate(tracks)}
            res = track_scan(tracks, s2[0], scan_index=1, params=params)
            ok = 0
            lines = []
            for a in res.assignments:
                tru = s2[1][a.detection_index]
                got = tid_truth.get(a.track_id) if a.track_id else None
                good = (got == tru) if tru in s1[1] else (a.track_id is None)
                ok += good
                lines.append(
                    f"{tru}->{got if a.track_id else 'new'}({a.confidence:.2f}){'' if good else '!'}"
                    f"{' drooped' if a.drooped else ''}"
                )
            shift = np.linalg.norm(res.transform[:3, 3])
            print(
                f"[real tomato 05-08 -> 05-15] {name:26s} {pname:18s} {ok}/{len(res.assignments)} linked right  "
                f"|t|={shift:.1f} mm  " + " ".join(lines)
            )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", choices=["all", "sim", "measured", "toy", "real"], default="all")
    ap.add_argument("--plants", type=int, default=8)
    ap.add_argument("--weeks", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pos-sigma", type=float, default=2.0, help="centroid noise, mm")
    ap.add_argument("--angle-sigma", type=float, default=5.0, help="normal noise, degrees")
    ap.add_argument("--size-sigma", type=float, default=0.04, help="relative length/width noise")
    ap.add_argument("--miss-rate", type=float, default=0.03, help="random missed detections")
    ap.add_argument(
        "--no-axis", action="store_true", help="also score simulated detections without the leaf's long axis"
    )
    ap.add_argument(
        "--params", default="", help="JSON object of TrackingParams overrides (by name or by stage) for leafgrow"
    )
    ap.add_argument("--search", type=int, default=0, help="parameter search steps on the training seeds")
    ap.add_argument("--train-seeds", default="1:8x10,3,4", help="simulated training seasons of --search")
    ap.add_argument("--train-measured", default="1,3", help="measured training seasons of --search")
    ap.add_argument("--cache", type=Path, default=None, help="cache simulated/measured seasons here")
    ap.add_argument("--full-res", action="store_true", help="render at 1920x1200 (default 960x600)")
    ap.add_argument("--min-visible", type=float, default=0.3, help="leaves less visible are not detected")
    args = ap.parse_args(argv)
    root = Path(
        os.environ.get(
            "LEAFGROW_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
        )
    )
    params = TrackingParams.from_overrides(json.loads(args.params)) if args.params else TrackingParams()
    args.peers = [
        ("leafgrow", params),
        ("naive (no pose correction)", params.with_overrides(estimate_transform=False)),
    ]
    if args.search:
        if args.seed in _seeds(args.train_seeds) + _seeds(args.train_measured):
            ap.error("--seed (the held-out season) must not be a training seed")
        run_search(args)
        return 0
    if args.source in ("all", "toy"):
        run_toy(args.plants, args.weeks, args.seed, 10.0, 2.0, args.peers)
        run_toy(args.plants, args.weeks, args.seed, 15.0, 3.0, args.peers)
    if args.source in ("all", "sim"):
        run_sim(args.plants, args.weeks, args.seed, args)
    if args.source in ("all", "measured"):
        run_measured(args.plants, args.weeks, args.seed, args, args.full_res)
    if args.source in ("all", "real"):
        run_real(root, args.peers)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
