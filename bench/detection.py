"""Leaf detection benchmark: classical (default) vs Mask R-CNN R50-FPN, side by side, on held-out
simulated seasons, plus the whole pipeline's leaf-size accuracy with each detector.

    .venv/bin/python bench/detection.py --quick          # 480x300, tiny Mask R-CNN (a few minutes, CPU)
    .venv/bin/python bench/detection.py --no-maskrcnn    # classical only, full 1920x1200 scans
    # against an earlier classical detector, same scans and measurement: a package (since the split) ...
    mkdir -p /tmp/before && git archive COMMIT service/core/detection/classical | tar -x -C /tmp/before
    .venv/bin/python bench/detection.py --no-maskrcnn --baseline /tmp/before/service/core/detection/classical
    # ... or a single file (before the split)
    git show edc2376:service/core/detection/classical.py > /tmp/classical_before.py
    .venv/bin/python bench/detection.py --no-maskrcnn --baseline /tmp/classical_before.py
    # the classical detector with parameter overrides too (as LEAFGROW_DETECTOR_PARAMS), row "tuned"
    .venv/bin/python bench/detection.py --no-maskrcnn --detector-params '{"normal_jump_deg": 28}'
    # what causes the length RMSE: the 20 matched leaves with the largest length error
    .venv/bin/python bench/detection.py --no-maskrcnn --worst 20
    # the paper's recipe (GPU): 1920x1200 scans, 6000 iterations, batch 2, 800-1333 px inputs
    .venv/bin/python bench/detection.py --width 1920 --height 1200 --train-plants 6 --train-weeks 6 \\
        --iterations 6000 --batch-size 2 --lr 0.01 --min-size 800 --max-size 1333

Mask R-CNN is trained on season ``--train-seed`` and every detector is tested on season
``--test-seed`` (different plants, camera jitter and noise). Reported per detector:

* COCO mask AP / AP50 / AP75 (pycocotools, all leaves in the truth);
* recall and precision at mask IoU 0.5 (recall over leaves >= 80 % visible and not cut by the border;
  a detection of any truth leaf is not a false positive);
* seconds per scan (detection only, this machine, wall clock);
* a failure breakdown of the misses and false positives (:func:`failure_breakdown`; stem and petiole
  pixels from the simulator's plant state);
* pipeline: ``service.adapters.fitters.measure(cloud, detections.to_label_image(), method="leafgrow")``,
  detections matched to truth leaves at mask IoU >= 0.5, length/width RMSE (mm) and R^2 against the
  truth's natural-state projected length/width, on matched leaves >= 80 % visible. The "truth masks"
  row measures the truth label image itself: the fitter's own error without detection error.
Paper (Xing et al.): AP 45.2 / AP50 53.6 / AP75 48.7; length RMSE 9.77 mm R^2 0.899, width 8.13 mm 0.68.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.adapters.coco_dataset import CocoImage, evaluate_coco, write_coco  # noqa: E402
from service.core.detection import Detections, match_detections, recall_precision  # noqa: E402
from service.core.types import UNTRUSTED_SIZE_FLAGS  # noqa: E402

MIN_VISIBLE = 0.8
CLASSICAL_ROWS = ("classical", "baseline", "tuned")  # the rows that get the organized cloud
SIZE_BINS_PX = (0, 500, 1600, 6000)  # recall is also printed per visible-size bin (pixels at 1920 x 1200)


def _season(seed: int, plants: int, weeks: int, width: int, height: int) -> list[Any]:
    from service.synthetic import SimConfig, simulate_season

    cfg = SimConfig().at_resolution(width, height)
    return list(simulate_season(plants, weeks, seed=seed, config=cfg))


def _write(scans: list[Any], out: Path) -> Path:
    from PIL import Image

    out.mkdir(parents=True, exist_ok=True)
    items = []
    for s in scans:
        name = f"{s.plant_id}_w{s.week:02d}.png"
        Image.fromarray(s.image).save(out / name)
        items.append((name, s.labels.astype(np.int64)))
    write_coco(out / "annotations.json", items)
    return out / "annotations.json"


def _evaluated_labels(scan: Any) -> np.ndarray:
    return np.array(
        [
            lf["label"]
            for lf in scan.truth["leaves"]
            if lf.get("label") and lf["visible_fraction"] >= MIN_VISIBLE and not lf["truncated"]
        ],
        dtype=np.int64,
    )


def _rmse(pred: np.ndarray, true: np.ndarray) -> float:
    return float(np.sqrt(np.mean((pred - true) ** 2))) if len(pred) else float("nan")


def _r2(pred: np.ndarray, true: np.ndarray) -> float:
    if not len(true):
        return float("nan")
    ss = float(np.sum((true - true.mean()) ** 2))
    return 1.0 - float(np.sum((pred - true) ** 2)) / ss if ss > 0 else float("nan")


def _pipeline(
    scan: Any, det: Detections | None, measure: Any, details: list[dict[str, Any]] | None = None
) -> list[tuple[float, float, float, float, float]]:
    """(measured length, true length, measured width, true width, trusted) of matched leaves >= 80 %
    visible; trusted is 1.0 when the measurement carries none of the flags under which the service
    keeps a size out of growth models and alerts (``service.core.types.UNTRUSTED_SIZE_FLAGS``), else 0.0.

    details : when a list, one dict per returned row is appended (truth label, visible fraction,
    detected / truth mask area in pixels, mask IoU) for :func:`_print_worst`.
    """
    truth_lab = scan.labels.astype(np.int64)
    by_label = {lf["label"]: lf for lf in scan.truth["leaves"] if lf.get("label")}
    ev = set(int(v) for v in _evaluated_labels(scan))
    iou_of: dict[int, float] = {}
    if det is None:  # truth masks
        labels = truth_lab
        to_truth = {int(t): int(t) for t in ev}
    else:
        labels = det.to_label_image()
        m = match_detections(det, truth_lab, iou_threshold=0.5)
        to_truth = {int(d) + 1: int(t) for d, t in m.pairs if int(t) in ev}
        iou_of = {int(d) + 1: float(v) for (d, _t), v in zip(m.pairs, m.ious, strict=True)}
    sm = measure(scan.cloud, labels, method="leafgrow")
    rows = []
    for leaf in sm.leaves:
        t = to_truth.get(int(leaf.label))
        if t is None or not leaf.valid or not np.isfinite(leaf.width_mm):
            continue
        tr = by_label[t]
        trusted = float(UNTRUSTED_SIZE_FLAGS.isdisjoint(leaf.flags))
        rows.append((leaf.length_mm, tr["projected_length_mm"], leaf.width_mm, tr["projected_width_mm"], trusted))
        if details is not None:
            details.append(
                {
                    "scan": f"{scan.plant_id}_w{scan.week:02d}",
                    "truth": t,
                    "visible": float(tr["visible_fraction"]),
                    "det_px": int(np.count_nonzero(labels == int(leaf.label))),
                    "truth_px": int(np.count_nonzero(truth_lab == t)),
                    "iou": iou_of.get(int(leaf.label), 1.0),
                    "length": float(leaf.length_mm),
                    "true_length": float(tr["projected_length_mm"]),
                }
            )
    return rows


def _print_worst(
    name: str, details: list[dict[str, Any]], truth_len: dict[tuple[str, int], float], n: int
) -> None:
    """The ``n`` matched leaves with the largest length error, with the truth mask's own length."""
    if not details:
        return
    err = np.array([d["length"] - d["true_length"] for d in details])
    order = np.argsort(-np.abs(err))[:n]
    sq = float(np.sum(err**2))
    print(f"{name}: {n} largest length errors of {len(details)} matched leaves "
          f"(their share of the squared error: {float(np.sum(err[order] ** 2)) / max(sq, 1e-12):.0%})")  # fmt: skip
    print(f"  {'scan':12s} {'truth':>5s} {'vis':>5s} {'det px':>7s} {'true px':>7s} {'IoU':>5s} "
          f"{'len det':>8s} {'len tmask':>9s} {'len true':>8s} {'err':>6s}")  # fmt: skip
    for i in order:
        d = details[int(i)]
        tm = truth_len.get((d["scan"], d["truth"]), float("nan"))
        print(f"  {d['scan']:12s} {d['truth']:5d} {d['visible']:5.2f} {d['det_px']:7d} {d['truth_px']:7d} "
              f"{d['iou']:5.2f} {d['length']:8.1f} {tm:9.1f} {d['true_length']:8.1f} {err[i]:+6.1f}")  # fmt: skip


# -- failure breakdown ------------------------------------------------------------------------------
MISS_KINDS = ("merged", "split", "cut by occluder", "partial", "too small", "not found")
FP_KINDS = ("stem", "petiole", "fragment", "merged", "duplicate", "background")
SMALL_FRACTION = 0.0007  # a truth leaf under this share of the image pixels (1600 px at 1920x1200) is small


def organ_map(scan: Any, state: Any, image_mask: np.ndarray) -> np.ndarray:
    """(H, W) int8: 1 stem, 2 petiole, 0 otherwise, for the non-leaf pixels of ``image_mask`` whose 3D
    point lies within 2.5 mm of the stem's / a petiole's surface (the simulator's plant state)."""
    from scipy.spatial import cKDTree

    out = np.zeros(scan.labels.shape, np.int8)
    sel = image_mask & (scan.labels == 0) & np.isfinite(scan.cloud.xyz).all(axis=2)
    if not sel.any():
        return out
    samples, radius, kind = [], [], []
    tubes = []
    if state.stem_path is not None:
        r = state.stem_radius if state.stem_radius is not None else 3.0
        tubes.append((state.stem_path, r, 1))
    tubes += [(path, r, 2) for path, r in state.petioles]
    for path, r, k in tubes:
        path = np.asarray(path, float)
        rr = np.broadcast_to(np.asarray(r, float), (len(path),))
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        t = np.concatenate([[0.0], np.cumsum(seg)])
        ts = np.arange(0.0, t[-1] + 1e-9, 0.5)
        samples.append(np.stack([np.interp(ts, t, path[:, j]) for j in range(3)], axis=1))
        radius.append(np.interp(ts, t, rr))
        kind.append(np.full(ts.size, k, np.int8))
    if not samples:
        return out
    tree = cKDTree(np.concatenate(samples))
    rad, knd = np.concatenate(radius), np.concatenate(kind)
    d, i = tree.query(scan.cloud.xyz[sel].astype(np.float64), k=1)
    near = d - rad[i] <= 2.5
    vals = np.where(near, knd[i], 0).astype(np.int8)
    out[sel] = vals
    return out


def _load_baseline(path: str) -> Any:
    """``ClassicalDetector()`` from a Python file or package folder (an earlier version of the classical
    detector; a package's modules import each other relatively)."""
    import importlib.util

    folder = Path(path)
    if folder.is_dir():
        spec = importlib.util.spec_from_file_location(
            "leafgrow_baseline_classical", folder / "__init__.py", submodule_search_locations=[str(folder)]
        )
    else:
        spec = importlib.util.spec_from_file_location("leafgrow_baseline_classical", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod.ClassicalDetector()


def _organ_maps(test: list[Any], args: argparse.Namespace) -> list[np.ndarray]:
    """The stem/petiole pixel map of every test scan, from the simulator's plant states."""
    from service.core.detection.classical import ClassicalParams, vegetation_mask
    from service.synthetic import SimConfig
    from service.synthetic.season import make_plants

    cfg = SimConfig().at_resolution(args.width, args.height)
    plants = make_plants(args.test_plants, args.test_weeks, seed=args.test_seed, config=cfg)
    by_id = {p.plant_id: p for p in plants}
    veg = ClassicalParams()
    return [organ_map(s, by_id[s.plant_id].state(s.week), vegetation_mask(s.image, veg)) for s in test]


def failure_breakdown(
    det: Detections, truth: np.ndarray, evaluated: np.ndarray, organs: np.ndarray
) -> tuple[dict[str, int], dict[str, int]]:
    """Why evaluated truth leaves are missed and why detections are false positives (at mask IoU 0.5).

    Misses: ``merged`` (a detection holds most of the leaf and a good part of another leaf), ``split`` (two
    or more detections each hold a part), ``cut by occluder`` (split or partial, and stem/petiole pixels
    cross the leaf's outline), ``partial`` (one detection holds less than half), ``too small``, ``not found``.
    False positives: ``stem`` / ``petiole`` (mostly such pixels), ``merged`` (covers two leaves),
    ``fragment`` (a piece of a leaf), ``duplicate`` (mostly inside a detection that matched), ``background``.
    """
    from scipy import ndimage as ndi

    truth = truth.astype(np.int64)
    n_lab = int(truth.max()) + 1
    m = match_detections(det, truth, iou_threshold=0.5)
    matched_t = {int(t): int(d) for d, t in m.pairs}
    areas = np.bincount(truth.ravel(), minlength=n_lab)
    inter = np.zeros((len(det), n_lab), np.int64)
    for i in range(len(det)):
        inter[i] = np.bincount(truth[det.masks[i]].ravel(), minlength=n_lab)
    det_area = det.masks.reshape(len(det), -1).sum(axis=1) if len(det) else np.zeros(0, np.int64)
    miss = dict.fromkeys(MISS_KINDS, 0)
    small = SMALL_FRACTION * truth.size
    for t in (int(v) for v in evaluated):
        if t in matched_t:
            continue
        cover = inter[:, t] / max(areas[t], 1) if len(det) else np.zeros(0)
        parts = np.nonzero(cover >= 0.15)[0]
        if cover.size == 0 or cover.max() < 0.15:
            miss["too small" if areas[t] < small else "not found"] += 1
            continue
        best = int(np.argmax(cover))
        if cover[best] >= 0.5:
            others = inter[best].copy()
            others[[0, t]] = 0
            u = int(np.argmax(others))
            if others[u] >= 0.25 * areas[u] or others[u] >= 0.2 * det_area[best]:
                miss["merged"] += 1
            else:
                miss["partial"] += 1  # holds the leaf but bleeds into the background / stems
            continue
        rows, cols = np.nonzero(truth == t)
        r0, r1 = max(rows.min() - 20, 0), min(rows.max() + 21, truth.shape[0])
        c0, c1 = max(cols.min() - 20, 0), min(cols.max() + 21, truth.shape[1])
        tm = truth[r0:r1, c0:c1] == t
        hull = ndi.binary_closing(tm, structure=np.ones((3, 3)), iterations=10) & ~tm
        if np.count_nonzero(hull & (organs[r0:r1, c0:c1] > 0)) >= 20:
            miss["cut by occluder"] += 1
        elif len(parts) >= 2:
            miss["split"] += 1
        else:
            miss["partial"] += 1
    fp = dict.fromkeys(FP_KINDS, 0)
    for i in (int(v) for v in m.unmatched_detections):
        row = inter[i]
        leaf_px = int(row[1:].sum())
        a = max(int(det_area[i]), 1)
        if leaf_px < 0.5 * a:
            st = int(np.count_nonzero(det.masks[i] & (organs == 1)))
            pe = int(np.count_nonzero(det.masks[i] & (organs == 2)))
            if st + pe >= 0.3 * (a - leaf_px):
                fp["stem" if st >= pe else "petiole"] += 1
            else:
                fp["background"] += 1
            continue
        r = row.copy()
        r[0] = 0
        u = int(np.argmax(r))
        r2 = r.copy()
        r2[u] = 0
        if r2.max() >= 0.25 * a:
            fp["merged"] += 1
        elif u in matched_t and np.count_nonzero(det.masks[i] & det.masks[matched_t[u]]) >= 0.5 * a:
            fp["duplicate"] += 1
        else:
            fp["fragment"] += 1
    return miss, fp


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="480x300 scans, small seasons, tiny Mask R-CNN")
    ap.add_argument("--width", type=int, default=None, help="scan width (default 1920; --quick: 480)")
    ap.add_argument("--height", type=int, default=None, help="scan height (default 1200; --quick: 300)")
    ap.add_argument("--train-seed", type=int, default=101)
    ap.add_argument("--test-seed", type=int, default=202)
    ap.add_argument("--train-plants", type=int, default=None, help="default 4 (--quick: 2)")
    ap.add_argument("--train-weeks", type=int, default=None, help="default 5 (--quick: 4)")
    ap.add_argument("--test-plants", type=int, default=None, help="default 2 (--quick: 2)")
    ap.add_argument("--test-weeks", type=int, default=None, help="default 5 (--quick: 3)")
    ap.add_argument("--iterations", type=int, default=None, help="default 6000 (--quick: 30)")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--lr", type=float, default=0.01)
    ap.add_argument("--min-size", type=int, default=None, help="default 800 (--quick: 128)")
    ap.add_argument("--max-size", type=int, default=None, help="default 1333 (--quick: 200)")
    ap.add_argument("--weights", default=None, help="use this Mask R-CNN checkpoint instead of training")
    ap.add_argument("--save-weights", default=None, help="keep the trained checkpoint here")
    ap.add_argument("--no-maskrcnn", action="store_true")
    ap.add_argument("--no-pipeline", action="store_true", help="skip the leaf-size part")
    ap.add_argument(
        "--baseline",
        default=None,
        help="also run the ClassicalDetector of this Python file (e.g. an older classical.py from git show), "
        "same scans, same measurement",
    )
    ap.add_argument(
        "--detector-params",
        default="",
        metavar="JSON",
        help="also run the classical detector with these ClassicalParams overrides (as "
        "LEAFGROW_DETECTOR_PARAMS), row 'tuned', same scans, same measurement",
    )
    ap.add_argument("--no-breakdown", action="store_true", help="skip the failure breakdown")
    ap.add_argument(
        "--worst",
        type=int,
        default=0,
        metavar="N",
        help="print the N matched leaves with the largest length error per detector (truth id, visible "
        "fraction, detected vs truth area, IoU, length detected / with the truth mask / true)",
    )
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="Mask R-CNN training budget (the schedule is planned to fit it)")
    ap.add_argument("--amp", action="store_true", help="Mask R-CNN training in mixed precision")
    ap.add_argument("--no-progress", dest="progress", action="store_false", help="no training progress bar")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default=None)
    args = ap.parse_args(argv)
    # --quick changes the defaults only: options given on the command line win
    defaults = {"width": 1920, "height": 1200, "train_plants": 4, "train_weeks": 5, "test_plants": 2,
                "test_weeks": 5, "iterations": 6000, "min_size": 800, "max_size": 1333}  # fmt: skip
    if args.quick:
        defaults.update(width=480, height=300, train_plants=2, train_weeks=4, test_plants=2, test_weeks=3,
                        iterations=30, min_size=128, max_size=200)  # fmt: skip
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)

    t0 = time.perf_counter()
    test = _season(args.test_seed, args.test_plants, args.test_weeks, args.width, args.height)
    print(f"test season: seed {args.test_seed}, {len(test)} scans {args.width}x{args.height} "
          f"({time.perf_counter() - t0:.1f} s to simulate)")  # fmt: skip
    detectors: list[tuple[str, Any]] = []
    from service.adapters.detectors import get_detector

    detectors.append(("classical", get_detector("classical")))
    if args.baseline:
        detectors.append(("baseline", _load_baseline(args.baseline)))
    if args.detector_params:
        detectors.append(("tuned", get_detector("classical", params=json.loads(args.detector_params))))
    tmp = tempfile.TemporaryDirectory(prefix="leafgrow-bench-det-")
    work = Path(tmp.name)
    test_ann = _write(test, work / "test")
    if not args.no_maskrcnn:
        try:
            import torch

            from service.adapters.maskrcnn import MaskRCNNConfig, MaskRCNNDetector, train
        except ImportError as e:
            print(f"maskrcnn skipped: {e}")
        else:
            if args.threads:
                torch.set_num_threads(args.threads)
            weights = args.weights
            if weights is None:
                train_scans = _season(
                    args.train_seed, args.train_plants, args.train_weeks, args.width, args.height
                )
                train_ann = _write(train_scans, work / "train")
                del train_scans
                base = MaskRCNNConfig.small() if args.quick else MaskRCNNConfig()
                from dataclasses import replace

                cfg = replace(base, min_size=args.min_size, max_size=args.max_size)
                if args.quick:
                    cfg = replace(cfg, trainable_layers=3)  # no gradients for conv1/layer1: faster on CPU
                weights = args.save_weights or str(work / "maskrcnn.pt")
                t = time.perf_counter()
                hist = train(train_ann, train_ann.parent, weights, iterations=args.iterations,
                             batch_size=args.batch_size, lr=args.lr, config=cfg, seed=0, device=args.device,
                             checkpoint_every=max(100, args.iterations // 10), max_minutes=args.max_minutes,
                             amp=args.amp, progress=args.progress)  # fmt: skip
                k = max(1, min(20, len(hist) // 5))
                budget = f" of {args.iterations} planned (budget {args.max_minutes:g} min)" if args.max_minutes else ""
                print(f"maskrcnn trained on seed {args.train_seed}: {len(hist)} it{budget} x {args.batch_size} img, "
                      f"{cfg.min_size}-{cfg.max_size} px, {time.perf_counter() - t:.0f} s, "
                      f"loss {np.mean(hist[:k]):.3f} -> {np.mean(hist[-k:]):.3f}")  # fmt: skip
            detectors.append(("maskrcnn", MaskRCNNDetector(weights, device=args.device, score_threshold=0.5)))

    clouds = {f"{s.plant_id}_w{s.week:02d}.png": s.cloud for s in test}

    def cloud_for(im: CocoImage) -> Any:
        return clouds.get(im.file_name)

    measure = None
    if not args.no_pipeline:
        try:
            from service.adapters.fitters import measure
        except ImportError as e:
            print(f"pipeline part skipped: {e}")
    organs = _organ_maps(test, args) if not args.no_breakdown else None
    truth_len: dict[tuple[str, int], float] = {}  # (scan, truth label) -> length measured on the truth mask
    truth_sizes: list[tuple[float, float, float, float, float]] = []
    if measure is not None:
        for s in test:
            det_t: list[dict[str, Any]] = []
            truth_sizes += _pipeline(s, None, measure, det_t)
            truth_len.update({(d["scan"], d["truth"]): d["length"] for d in det_t})
    rows_out = []
    for name, det in detectors:
        res = evaluate_coco(
            test_ann, test_ann.parent, det, cloud_for=cloud_for if name in CLASSICAL_ROWS else None
        )
        tp = nt = nd = fp = 0
        sizes: list[tuple[float, float, float, float, float]] = []
        by_size = np.zeros((len(SIZE_BINS_PX), 2), np.int64)  # (found, evaluated) per visible-size bin
        miss_total = dict.fromkeys(MISS_KINDS, 0)
        fp_total = dict.fromkeys(FP_KINDS, 0)
        cpu = 0.0
        details: list[dict[str, Any]] = []
        for k, s in enumerate(test):
            c0 = time.process_time()
            d = det.detect(s.image, s.cloud if name in CLASSICAL_ROWS else None)
            cpu += time.process_time() - c0
            rp = recall_precision(d, s.labels.astype(np.int64), evaluate_labels=_evaluated_labels(s))
            found = set(int(t) for t in match_detections(d, s.labels.astype(np.int64)).pairs[:, 1])
            px = {lf["label"]: lf["visible_pixels"] for lf in s.truth["leaves"] if lf.get("label")}
            for t in _evaluated_labels(s):
                b = int(np.searchsorted(SIZE_BINS_PX, px[int(t)] * 2304000 / s.labels.size, side="right")) - 1
                by_size[b] += (int(t) in found, 1)
            if organs is not None:
                mi, fi = failure_breakdown(d, s.labels, _evaluated_labels(s), organs[k])
                for key in mi:
                    miss_total[key] += mi[key]
                for key in fi:
                    fp_total[key] += fi[key]
            tp, nt, nd, fp = (
                tp + rp.true_positives,
                nt + rp.n_truth,
                nd + rp.n_detections,
                fp + rp.false_positives,
            )
            if measure is not None:
                sizes += _pipeline(s, d, measure, details)
        rows_out.append((name, res, tp / max(nt, 1), 1 - fp / max(nd, 1), nt, sizes, cpu / max(len(test), 1)))
        bins = [f"{lo}-{hi}" for lo, hi in zip(SIZE_BINS_PX[:-1], SIZE_BINS_PX[1:], strict=True)]
        bins.append(f">={SIZE_BINS_PX[-1]}")
        print(f"{name}: recall by visible size (px at 1920x1200): "
              + ", ".join(f"{b} {f}/{n}" for b, (f, n) in zip(bins, by_size.tolist(), strict=True)))  # fmt: skip
        if organs is not None:
            print(f"{name}: {nt - tp} of {nt} evaluated leaves missed: "
                  + ", ".join(f"{v} {k}" for k, v in miss_total.items()))  # fmt: skip
            print(f"{name}: {fp} of {nd} detections false: "
                  + ", ".join(f"{v} {k}" for k, v in fp_total.items()))  # fmt: skip
        if args.worst > 0 and measure is not None:
            _print_worst(name, details, truth_len, args.worst)
    if measure is not None:
        rows_out.append(("truth masks", None, float("nan"), float("nan"), 0, truth_sizes, float("nan")))

    print()
    print(f"{'detector':12s} {'AP':>6s} {'AP50':>6s} {'AP75':>6s} {'rec@.5':>7s} {'prec@.5':>7s} {'s/scan':>7s} "
          f"{'cpu s':>6s} {'n':>4s} {'lenRMSE':>8s} {'lenR2':>6s} {'widRMSE':>8s} {'widR2':>6s} "
          f"{'trusted':>7s} {'lenRMSE':>8s} {'lenR2':>6s}")  # fmt: skip
    for name, res, rec, prec, _nt, sizes, cpu in rows_out:
        a = np.asarray(sizes, dtype=float).reshape(-1, 5)
        at = a[a[:, 4] > 0]  # the sizes the service trusts (enter growth models and alerts)
        lr, wr = _rmse(a[:, 0], a[:, 1]), _rmse(a[:, 2], a[:, 3])
        l2, w2 = _r2(a[:, 0], a[:, 1]), _r2(a[:, 2], a[:, 3])
        tail = f" {len(at):7d} {_rmse(at[:, 0], at[:, 1]):8.2f} {_r2(at[:, 0], at[:, 1]):6.3f}"
        if res is not None:
            print(f"{name:12s} {res['AP']:6.1f} {res['AP50']:6.1f} {res['AP75']:6.1f} {rec:7.3f} {prec:7.3f} "
                  f"{res['seconds_per_image']:7.3f} {cpu:6.3f} {len(a):4d} {lr:8.2f} {l2:6.3f} {wr:8.2f} {w2:6.3f}"
                  + tail)  # fmt: skip
        else:
            print(f"{name:12s} {'':6s} {'':6s} {'':6s} {'':7s} {'':7s} {'':7s} {'':6s} {len(a):4d} {lr:8.2f} {l2:6.3f} "
                  f"{wr:8.2f} {w2:6.3f}" + tail)  # fmt: skip
    print(f"\nleaves >= {MIN_VISIBLE:.0%} visible, not truncated, in the test season: {rows_out[0][4]}")
    print(
        "paper (Xing et al., Mask R-CNN R50-FPN, real tomato): AP 45.2 AP50 53.6 AP75 48.7; "
        "length RMSE 9.77 mm R2 0.899, width 8.13 mm R2 0.68"
    )
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
