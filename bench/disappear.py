"""``leaf_disappeared`` alert quality on simulated seasons: are the leaves we report gone really gone?

The simulator prunes the lowest compound leaf now and then (its leaflets are removed: truly gone), while
other leaves get hidden behind new growth or are missed by the detector. Each plant's season goes through
the real measurement (``service.adapters.fitters.measure``; leaves from the simulator's masks, or from the
classical detector with ``--detector classical``) with the robot's pose error, and through the tracker as
the service runs it (``track_scan`` / ``updated_tracks``). Whenever a track reaches ``disappear_after_scans``
unseen scans, three rules are judged side by side:

* ``count``: unseen for 2 scans (one alert per track until it is seen again);
* ``+seen twice``: and the track had at least 2 observations (``AlertRules.disappear_min_observations``);
* ``+no surface`` (the service with ``AlertRules.disappear_if_hidden``): and the camera does not see a
  surface at the track's last place (``service.core.visibility.line_of_sight`` says ``hidden`` or
  ``clear``, not ``surface``: a surface there is most likely the leaf itself, undetected);
* ``+clear only`` (the service's default): the line of sight must be clear (nothing nearer either);
* ``+no successor``: ``+seen twice``, and no track that started after this one was last seen lies within
  ``SUCCESSOR_MM`` of its place (the leaf most likely goes on under that new track).

An alert is right when the track's true leaf (the majority of its observations) is no longer on the plant
in that scan (pruned); wrong when it is still there, hidden (no visible pixel) or visible (the tracker or
detector lost it). Recall: pruned leaves whose track had >= 2 observations and that were pruned at least
2 scans before the season's end, alerted by any track of theirs.

    .venv/bin/python bench/disappear.py --plants 4 --weeks 10
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from collections import Counter
from collections.abc import Hashable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.tracking import _sim_config, pose_error  # noqa: E402
from service.core.alerts import AlertRules  # noqa: E402
from service.core.tracking import LeafDetection, TrackState, track_scan, updated_tracks  # noqa: E402
from service.core.types import ScanCloud  # noqa: E402
from service.core.visibility import line_of_sight  # noqa: E402

RULES = ("count", "+seen twice", "+no surface", "+clear only", "+no successor")
SUCCESSOR_MM = 50.0


def _detections(scan: Any, cloud: ScanCloud, detector: Any) -> tuple[list[LeafDetection], list[Hashable]]:
    from service.adapters.fitters import measure  # noqa: PLC0415

    labels = scan.labels.astype(np.int64)
    if detector is not None:
        det = detector.detect(scan.image, cloud)
        labels_used = det.to_label_image().astype(np.int64)
    else:
        labels_used = labels
    m = measure(cloud, labels_used, method="leafgrow")
    label_to_leaf = {int(k): v for k, v in scan.truth["label_to_leaf_id"].items()}
    dets, truth = [], []
    for i, leaf in enumerate(m.leaves):
        inside = labels[labels_used == int(leaf.label)]
        inside = inside[inside > 0]
        if inside.size == 0:
            tid: Hashable = None
        else:
            lab, n = Counter(inside.tolist()).most_common(1)[0]
            tid = label_to_leaf.get(int(lab)) if n >= 0.5 * (labels_used == int(leaf.label)).sum() else None
        dets.append(LeafDetection.from_measurement(i, leaf))
        truth.append(tid)
    return dets, truth


def season(scans: list[Any], detector: Any, rules: AlertRules) -> dict[str, Any]:
    counter = itertools.count()
    tracks: list[TrackState] = []
    obs_truth: dict[str, list[Hashable]] = {}
    alerted: dict[str, set[str]] = {r: set() for r in RULES}
    out: dict[str, Any] = {r: Counter() for r in RULES}
    alerted_leaves: dict[str, set[Hashable]] = {r: set() for r in RULES}
    pruned_at: dict[Hashable, int] = {}
    sights: Counter[str] = Counter()
    born: dict[str, int] = {}
    n = len(scans)
    for k, s in enumerate(scans):
        E = pose_error(s)
        xyz = (np.asarray(s.cloud.xyz, dtype=np.float64) @ E[:3, :3].T + E[:3, 3]).astype(np.float32)
        cloud = ScanCloud(xyz=xyz, rgb=s.cloud.rgb)
        cam = E[:3, :3] @ np.asarray(s.cloud.camera.pose, dtype=float)[:3, 3] + E[:3, 3]
        dets, truth = _detections(s, cloud, detector)
        res = track_scan(tracks, dets, scan_index=k)
        new_of: dict[int, str] = {}  # detection index -> its new track
        tracks = updated_tracks(tracks, dets, res, new_id=lambda i, b=new_of: b.setdefault(i, f"t{next(counter)}"))
        pos = {d.index: j for j, d in enumerate(dets)}
        seen_now = set()
        for a in res.assignments:
            tid = a.track_id if a.track_id is not None else new_of[a.detection_index]
            seen_now.add(tid)
            born.setdefault(tid, k)
            obs_truth.setdefault(tid, []).append(truth[pos[a.detection_index]])
        for r in RULES:
            alerted[r] -= seen_now  # seen again: a later disappearance may alert again
        present = {lf["leaf_id"] for lf in s.truth["leaves"]} | set(s.truth.get("hidden_leaf_ids", []))
        visible = {lf["leaf_id"] for lf in s.truth["leaves"] if lf.get("visible_fraction", 1.0) > 0}
        for lid in list(obs_truth_leaves(obs_truth)):
            if lid not in present and lid not in pruned_at:
                pruned_at[lid] = k
        for t in tracks:
            missed = k - t.last_seen_scan
            if t.track_id in seen_now or not rules.disappear_after_scans <= missed <= rules.disappear_after_scans + 2:
                continue  # as the service: judged in the first few scans of a track's absence
            succ = any(
                born.get(o.track_id, -1) > t.last_seen_scan
                and np.linalg.norm(np.subtract(o.centroid_mm, t.centroid_mm)) <= SUCCESSOR_MM
                for o in tracks if o.track_id != t.track_id
            )
            times = len(obs_truth.get(t.track_id, []))
            true_leaf = _majority(obs_truth.get(t.track_id, []))
            if true_leaf is None:
                verdict = "stray"
            elif true_leaf not in present:
                verdict = "gone"
            elif true_leaf in visible:
                verdict = "visible"
            else:
                verdict = "hidden"
            sight = None
            for r in RULES:
                if t.track_id in alerted[r]:
                    continue
                if r != "count" and times < rules.disappear_min_observations:
                    continue
                if r == "+no successor" and succ:
                    continue
                if r in ("+no surface", "+clear only"):
                    if sight is None:
                        sight = line_of_sight(np.array([t.centroid_mm]), xyz, cam)[0]
                        sights[f"{verdict}:{sight}"] += 1
                    if sight == "surface" or (r == "+clear only" and sight == "hidden"):
                        continue
                alerted[r].add(t.track_id)
                out[r][verdict] += 1
                if verdict == "gone":
                    alerted_leaves[r].add(true_leaf)
    due = {lid for lid, k in pruned_at.items() if k <= n - 2}
    eligible = {lid for lid in due if _tracked_twice(obs_truth, lid)}
    for r in RULES:
        out[r]["found"] = len(alerted_leaves[r] & eligible)
    out["eligible"] = len(eligible)
    out["sights"] = sights
    return out


def obs_truth_leaves(obs_truth: dict[str, list[Hashable]]) -> set[Hashable]:
    return {x for v in obs_truth.values() for x in v if x is not None}


def _majority(v: list[Hashable]) -> Hashable:
    v = [x for x in v if x is not None]
    return Counter(v).most_common(1)[0][0] if v else None


def _tracked_twice(obs_truth: dict[str, list[Hashable]], leaf: Hashable) -> bool:
    return any(v.count(leaf) >= 2 and _majority(v) == leaf for v in obs_truth.values())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", type=int, default=4)
    ap.add_argument("--weeks", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--detector", choices=["truth", "classical"], default="truth",
                    help="leaves from the simulator's masks (default) or from the classical detector")
    args = ap.parse_args(argv)
    from service.synthetic import simulate_season  # noqa: PLC0415

    detector = None
    if args.detector == "classical":
        from service.adapters.detectors import get_detector  # noqa: PLC0415

        detector = get_detector("classical")
    t0 = time.perf_counter()
    by_plant: dict[Any, list[Any]] = {}
    for s in simulate_season(args.plants, args.weeks, seed=args.seed, config=_sim_config(False)):
        by_plant.setdefault(s.plant_id, []).append(s)
    rules = AlertRules()
    total: dict[str, Counter[str]] = {r: Counter() for r in RULES}
    eligible = 0
    sights: Counter[str] = Counter()
    for scans in by_plant.values():
        scans.sort(key=lambda s: s.week)
        res = season(scans, detector, rules)
        for r in RULES:
            total[r].update(res[r])
        eligible += res["eligible"]
        sights.update(res["sights"])
    print(f"leaf_disappeared alerts: {args.plants} plants x {args.weeks} weeks, seed {args.seed}, leaves from "
          f"{args.detector}, 960x600 scans ({time.perf_counter() - t0:.0f} s)")
    print(f"{'rule':<16} {'alerts':>6} {'gone':>5} {'hidden':>6} {'visible':>7} {'stray':>5} {'precision':>9} "
          f"{'recall':>7}")
    for r in RULES:
        c = total[r]
        n_alerts = sum(c[v] for v in ("gone", "hidden", "visible", "stray"))
        prec = c["gone"] / n_alerts if n_alerts else float("nan")
        rec = c["found"] / eligible if eligible else float("nan")
        print(f"{r:<16} {n_alerts:>6} {c['gone']:>5} {c['hidden']:>6} {c['visible']:>7} {c['stray']:>5} "
              f"{prec:>9.3f} {rec:>7.3f}")
    print(f"pruned leaves tracked twice and due: {eligible}")
    print("line of sight by truth (truth:sight): " + ", ".join(f"{k} {v}" for k, v in sorted(sights.items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
