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

    .venv/bin/python bench/tracking.py --source all --plants 8 --weeks 10
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import sys
import time
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass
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

ScanObs = tuple[list[LeafDetection], list[Hashable]]  # detections and their true leaf ids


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

    def add(self, o: Score) -> None:
        for k in self.__dataclass_fields__:
            setattr(self, k, getattr(self, k) + getattr(o, k))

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
    sc = Score()
    for s_i, (dets, truth) in enumerate(scans):
        res = track_scan(tracks, dets, scan_index=s_i, params=params)
        n_old = len(tracks)
        tracks = updated_tracks(tracks, dets, res, new_id=lambda: f"t{next(counter)}")
        new_ids = iter(t.track_id for t in tracks[n_old:])
        pos = {d.index: k for k, d in enumerate(dets)}
        for a in res.assignments:
            leaf = truth[pos[a.detection_index]]
            tid = a.track_id if a.track_id is not None else next(new_ids)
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
            last_truth[tid] = leaf
            last_len[leaf] = dets[pos[a.detection_index]].length_mm
            track_truth.setdefault(tid, []).append(leaf)
            seen.add(leaf)
    sc.pure = sum(max(v.count(x) for x in set(v)) for v in track_truth.values())
    sc.n_obs = sum(len(v) for v in track_truth.values())
    return sc


NAIVE = TrackingParams(estimate_transform=False)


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
            ax = ax / np.linalg.norm(ax) + rng.normal(0, math.radians(angle_sigma_deg), 3)
            axis = tuple((ax / np.linalg.norm(ax)).tolist())
        dets.append(
            LeafDetection(len(dets), tuple(c.tolist()), tuple(n.tolist()), L, W, True, tuple(flags), axis)  # type: ignore[arg-type]
        )
        truth.append(_get(lf, "leaf_id"))
    return dets, truth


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


def pose_error(scan: Any, full_res: bool = False) -> np.ndarray:
    """(4, 4) world -> "reported world" motion of a robot that trusts its NOMINAL pose while the camera
    really is at the jittered one: p_reported = P_nominal @ inv(P_actual) @ p_world. (The simulator's
    clouds are in the exact world frame, i.e. with the jitter already compensated.)"""
    from service.synthetic.camera import nominal_pose  # noqa: PLC0415

    return nominal_pose(_sim_config(full_res)) @ np.linalg.inv(np.asarray(scan.camera.pose, dtype=float))


def _moved_leaves(scan: Any, E: np.ndarray) -> list[dict[str, Any]]:
    out = []
    for lf in scan.truth["leaves"]:
        d = dict(lf)
        d["centroid_mm"] = (E[:3, :3] @ np.asarray(lf["centroid_mm"], dtype=float) + E[:3, 3]).tolist()
        d["normal"] = (E[:3, :3] @ np.asarray(lf["normal"], dtype=float)).tolist()
        for key in ("base_mm", "tip_mm"):
            if key in lf:
                d[key] = (E[:3, :3] @ np.asarray(lf[key], dtype=float) + E[:3, 3]).tolist()
        out.append(d)
    return out


def run_sim(n_plants: int, n_weeks: int, seed: int, args: argparse.Namespace) -> None:
    t0 = time.perf_counter()
    try:
        by_plant = _sim_scans_by_plant(n_plants, n_weeks, seed, args.full_res)
    except ImportError as e:
        print(f"[sim] simulator not available ({e}); skipped")
        return
    t_sim = time.perf_counter() - t0
    for mode in ("robot trusts nominal pose (jitter uncorrected)", "exact world frame"):
        rng = np.random.default_rng(seed)
        seasons: list[list[ScanObs]] = []
        for scans in by_plant.values():
            season = []
            for s in scans:
                E = pose_error(s, args.full_res) if mode.startswith("robot") else np.eye(4)
                season.append(
                    _noisy_detections(
                        _moved_leaves(s, E),
                        rng,
                        pos_sigma=args.pos_sigma,
                        angle_sigma_deg=args.angle_sigma,
                        size_sigma=args.size_sigma,
                        miss_rate=args.miss_rate,
                        min_visible=args.min_visible,
                        use_axis=args.axis,
                    )  # fmt: skip
                )
            seasons.append(season)
        n_scans = sum(len(x) for x in seasons)
        _report(
            f"sim truth+noise, {mode}",
            seasons,
            extra=f"{len(seasons)} plants {n_scans} scans, sim {t_sim:.0f} s",
        )


def _report(name: str, seasons: list[list[ScanObs]], extra: str = "") -> None:
    for label, params in (("leafgrow", TrackingParams()), ("naive (no pose correction)", NAIVE)):
        sc = Score()
        t0 = time.perf_counter()
        for season in seasons:
            sc.add(score_season(season, params))
        dt = time.perf_counter() - t0
        n_scans = sum(len(s) for s in seasons)
        print(
            f"[{name}] {label:27s} link accuracy {100 * sc.link_accuracy:6.2f} % ({sc.link_ok}/{sc.links})  "
            f"purity {100 * sc.purity:6.2f} %  leaves >=30 mm {100 * sc.mature_accuracy:6.2f} % "
            f"({sc.mature_ok}/{sc.mature_links})  switches {sc.switches}  spurious new {sc.spurious_new}  "
            f"missed new {sc.missed_new}  wrong with conf<0.5 {sc.low_conf_wrong}/{sc.wrong}  "
            f"{1000 * dt / max(n_scans, 1):.1f} ms/scan  {extra}"
        )


def run_toy(n_plants: int, n_weeks: int, seed: int, jitter_mm: float, jitter_deg: float) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "core"))
    from test_tracking import toy_season  # noqa: PLC0415

    seasons = []
    for p in range(n_plants):
        seasons.append(
            [
                (s.detections, list(s.truth))
                for s in toy_season(
                    seed * 1000 + p,
                    weeks=n_weeks,
                    jitter_mm=jitter_mm,
                    jitter_deg=jitter_deg,
                    prune={6: [0, 1]},
                )
            ]
        )
    _report(f"toy +-{jitter_mm:g}mm +-{jitter_deg:g}deg", seasons)


# ----------------------------------------------------------------------------------------------------
# measured leaves (real measurement pipeline on simulated scans)


def run_measured(n_plants: int, n_weeks: int, seed: int, full_res: bool = False) -> None:
    try:
        from service.adapters.fitters import measure  # noqa: PLC0415
    except ImportError as e:
        print(f"[measured] service.adapters.fitters.measure not available ({e}); skipped")
        return
    try:
        by_plant = _sim_scans_by_plant(n_plants, n_weeks, seed, full_res)
    except ImportError as e:
        print(f"[measured] simulator not available ({e}); skipped")
        return
    seasons: list[list[ScanObs]] = []
    t0 = time.perf_counter()
    for scans in by_plant.values():
        season: list[ScanObs] = []
        for s in scans:
            from service.core.types import ScanCloud  # noqa: PLC0415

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
            season.append((dets, truth))
        seasons.append(season)
    _report("measured (fitters.measure)", seasons, extra=f"measure {time.perf_counter() - t0:.0f} s")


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


def run_real(root: Path) -> None:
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
        for pname, params in (("default params", TrackingParams()),):
            res0 = track_scan([], s1[0], scan_index=0, params=params)
            tracks = updated_tracks([], s1[0], res0, new_id=iter(f"t{k}" for k in range(1000)).__next__)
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
        "--axis", action="store_true", help="give detections the leaf's long axis (not measured yet)"
    )
    ap.add_argument("--full-res", action="store_true", help="render at 1920x1200 (default 960x600)")
    ap.add_argument("--min-visible", type=float, default=0.3, help="leaves less visible are not detected")
    args = ap.parse_args(argv)
    root = Path(
        os.environ.get(
            "LEAFGROW_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
        )
    )
    if args.source in ("all", "toy"):
        run_toy(args.plants, args.weeks, args.seed, 10.0, 2.0)
        run_toy(args.plants, args.weeks, args.seed, 15.0, 3.0)
    if args.source in ("all", "sim"):
        run_sim(args.plants, args.weeks, args.seed, args)
    if args.source in ("all", "measured"):
        run_measured(args.plants, args.weeks, args.seed, args.full_res)
    if args.source in ("all", "real"):
        run_real(root)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
