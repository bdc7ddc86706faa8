"""Accuracy of leaf length/width (and surface length, area) on synthetic leaves with known answers,
every plane method side by side (like Table 3 of Xing et al.), plus plane errors on real leaves.

    .venv/bin/python bench/accuracy.py            # 200 synthetic leaves (~2-3 min on one core)
    .venv/bin/python bench/accuracy.py --quick    # 24 leaves (< 30 s)

Synthetic leaves (bench/_leaves.py, fixed seeds): tomato leaflets 20-90 mm and curved maize-like leaves
200-800 mm, tilted, bent along the midrib, cupped, Zivid-like noise 0.8-2.1 mm along the ray at
300-600 mm, flying pixels at the outline, ground-truth masks; a share of them partly occluded by a
nearer disc. Reported per group (fully visible vs occluded, tomato vs maize):

* vs truth: error % (mean |e|/true), RMSE (mm) and R^2 of length and width against the leaf's
  natural-state projected extent (true surface projected on its own least-squares plane);
* vs pca: the same against the CloudCompare-style plane extent (method pca on the same points);
* surface length vs the true midrib length (flattened), area vs the true 3D area, on bent leaves;
* sigma coverage: share of leaves with |length error| <= 2 x length_sigma_mm.

Real leaves (/work/shared/data/real/single_leaves): angle between each fitter's plane and the
least-squares (PCA) best-fit plane of the cleaned points, and CloudCompare's -BEST_FIT_PLANE when
the ``CloudCompare`` binary is installed.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._leaves import random_maize, random_tomato, render  # noqa: E402
from service.adapters.fitters import get_fitters  # noqa: E402
from service.core.cleaning import clean_points  # noqa: E402
from service.core.measure import MeasureParams, measure_scan  # noqa: E402
from service.core.metrics import error_percent, r2, rmse  # noqa: E402

METHODS = ("leafgrow", "open3d", "pyransac3d", "paper", "pca")
SHARED = Path(os.environ.get("LEAFGROW_SHARED_DATA", ROOT.parent / "shared" / "data" / "real"))


def simulate(n_tomato: int, n_maize: int, occluded_share: float, seed: int) -> list[dict]:
    fitters = get_fitters()
    params = MeasureParams(plant_height=False)
    rows = []
    for i in range(n_tomato + n_maize):
        rng = np.random.default_rng([seed, i])
        kind = "tomato" if i < n_tomato else "maize"
        spec = random_tomato(rng) if kind == "tomato" else random_maize(rng)
        occ = rng.random() < occluded_share
        leaf = render(spec, rng=rng, occlude=rng.uniform(0.1, 0.3) if occ else 0.0,
                      outlier_fraction=0.005)  # fmt: skip
        row = {"kind": kind, "occluded": occ, "truth": leaf.truth, "visible": leaf.visible_fraction, "bend_deg": abs(np.degrees(spec.kb * spec.length)),
               "sigma_noise": leaf.noise_sigma, "spec": spec, "index": i}  # fmt: skip
        for m in METHODS:
            t0 = time.perf_counter()
            res = measure_scan(leaf.cloud(), leaf.labels, method=m, fitters=fitters, params=params, seed=i)
            row[f"t_{m}"] = time.perf_counter() - t0
            row[m] = next(lf for lf in res.leaves if lf.label == 1)
        rows.append(row)
    return rows


def _table(rows: list[dict], title: str) -> None:
    if not rows:
        return
    tl = np.array([r["truth"].length_natural for r in rows])
    tw = np.array([r["truth"].width_natural for r in rows])
    pl = np.array([r["pca"].length_mm for r in rows])
    pw = np.array([r["pca"].width_mm for r in rows])
    print(f"\n{title}  (n = {len(rows)})")
    print(
        f"{'method':>11} | {'length vs truth':^26} | {'width vs truth':^26} | {'length vs pca':^18} | {'width vs pca':^18} | fail"
    )
    print(
        f"{'':>11} | {'err%':>7} {'RMSE':>8} {'R2':>8} | {'err%':>7} {'RMSE':>8} {'R2':>8} | {'err%':>7} {'RMSE':>9} | {'err%':>7} {'RMSE':>9} |"
    )
    for m in METHODS:
        ml = np.array([r[m].length_mm for r in rows])
        mw = np.array([r[m].width_mm for r in rows])
        fails = int(np.sum(~np.isfinite(ml)))
        print(
            f"{m:>11} | {error_percent(ml, tl):7.2f} {rmse(ml, tl):8.2f} {r2(ml, tl):8.4f} | "
            f"{error_percent(mw, tw):7.2f} {rmse(mw, tw):8.2f} {r2(mw, tw):8.4f} | "
            f"{error_percent(ml, pl):7.2f} {rmse(ml, pl):9.2f} | {error_percent(mw, pw):7.2f} {rmse(mw, pw):9.2f} | {fails}"
        )


def _surface_area(rows: list[dict], title: str) -> None:
    if not rows:
        return
    ts = np.array([r["truth"].surface_length for r in rows])
    ta = np.array([r["truth"].area for r in rows])
    tl = np.array([r["truth"].length_natural for r in rows])
    print(
        f"\n{title}  (n = {len(rows)}, bend {min(r['bend_deg'] for r in rows):.0f}-{max(r['bend_deg'] for r in rows):.0f} deg)"
    )
    print(
        f"{'method':>11} | {'surface length vs flattened':^34} | {'area vs true 3D area':^27} | {'projected length':^16}"
    )
    print(
        f"{'':>11} | {'err%':>7} {'p95':>6} {'max err%':>9} {'RMSE':>8} | {'err%':>7} {'p95':>6} {'max err%':>10} | {'err% vs flat':>16}"
    )
    for m in METHODS:
        ms = np.array([r[m].surface_length_mm for r in rows])
        ma = np.array([r[m].area_mm2 for r in rows])
        ml = np.array([r[m].length_mm for r in rows])
        es = np.abs(ms - ts) / ts * 100
        ea = np.abs(ma - ta) / ta * 100
        print(f"{m:>11} | {error_percent(ms, ts):7.2f} {np.nanpercentile(es, 95):6.2f} {np.nanmax(es):9.2f} "
              f"{rmse(ms, ts):8.2f} | {error_percent(ma, ta):7.2f} {np.nanpercentile(ea, 95):6.2f} "
              f"{np.nanmax(ea):10.2f} | {error_percent(ml, ts):16.2f}")  # fmt: skip
    del tl


def _worst(rows: list[dict], n: int) -> None:
    """Per-leaf diagnostics of the n bent leaves with the largest leafgrow surface-length error: the error
    split into the projected length's error (ends) and the arc-to-length ratio's (midrib profile)."""
    if not rows or n <= 0:
        return
    print(f"\nworst {n} bent leaves, leafgrow (surface % = length % + ratio %, about)")
    print(f"{'leaf':>5} {'kind':>6} {'L mm':>6} {'range':>6} {'noise':>6} {'bend':>5} {'pitch':>6} {'tip b':>6} "
          f"{'surface %':>10} {'length %':>9} {'ratio %':>8}")  # fmt: skip
    err = [abs(r["leafgrow"].surface_length_mm / r["truth"].surface_length - 1) for r in rows]
    for k in np.argsort(err)[::-1][:n]:
        r = rows[k]
        lf, tr, sp = r["leafgrow"], r["truth"], r["spec"]
        e_s = (lf.surface_length_mm / tr.surface_length - 1) * 100
        e_l = (lf.length_mm / tr.length_natural - 1) * 100
        e_r = ((lf.surface_length_mm / lf.length_mm) / (tr.surface_length / tr.length_natural) - 1) * 100
        print(f"{r['index']:5d} {r['kind']:>6} {sp.length:6.1f} {sp.distance:6.0f} {r['sigma_noise']:6.2f} "
              f"{r['bend_deg']:5.0f} {np.degrees(sp.pitch):6.0f} {sp.b:6.2f} {e_s:+10.2f} {e_l:+9.2f} {e_r:+8.2f}")  # fmt: skip


def _coverage(rows: list[dict]) -> None:
    for kind in ("tomato", "maize"):
        sub = [r for r in rows if r["kind"] == kind]
        if not sub:
            continue
        lf = [r["leafgrow"] for r in sub]
        el = np.array([x.length_mm - r["truth"].length_natural for x, r in zip(lf, sub, strict=True)])
        ew = np.array([x.width_mm - r["truth"].width_natural for x, r in zip(lf, sub, strict=True)])
        sl = np.array([x.length_sigma_mm for x in lf])
        sw = np.array([x.width_sigma_mm for x in lf])
        ok = np.isfinite(el)
        print(f"\nleafgrow sigma calibration, fully visible {kind} (n = {ok.sum()}): |e| <= 2 sigma for "
              f"{np.mean(np.abs(el[ok]) <= 2 * sl[ok]) * 100:.0f}% of lengths, {np.mean(np.abs(ew[ok]) <= 2 * sw[ok]) * 100:.0f}% of widths; "
              f"median sigma {np.median(sl[ok]):.2f} / {np.median(sw[ok]):.2f} mm; mean error (bias) {el[ok].mean():+.2f} / {ew[ok].mean():+.2f} mm; "
              f"RMS error / RMS sigma {np.sqrt(np.mean(el[ok] ** 2)) / np.sqrt(np.mean(sl[ok] ** 2)):.2f} / {np.sqrt(np.mean(ew[ok] ** 2)) / np.sqrt(np.mean(sw[ok] ** 2)):.2f}")  # fmt: skip
    flags = [r["leafgrow"].flags for r in rows]
    print(
        f"flags on fully visible leaves: {sum('occluded' in f for f in flags)} occluded, "
        f"{sum('low_inliers' in f for f in flags)} low_inliers of {len(rows)}"
    )


def _cloudcompare_normal(points: np.ndarray) -> np.ndarray | None:
    exe = shutil.which("CloudCompare") or shutil.which("cloudcompare")
    if exe is None:
        return None
    from service.adapters.ply import write_ply

    with tempfile.TemporaryDirectory() as d:
        src = Path(d) / "leaf.ply"
        write_ply(src, points.astype(np.float32), binary=False)
        env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
        try:
            subprocess.run([exe, "-SILENT", "-AUTO_SAVE", "OFF", "-O", str(src), "-BEST_FIT_PLANE"], cwd=d, env=env,
                           capture_output=True, timeout=120, check=False)  # fmt: skip
        except (OSError, subprocess.TimeoutExpired):
            return None
        for f in Path(d).glob("*.txt"):
            text = f.read_text(errors="ignore")
            for line in text.splitlines():
                if line.lower().startswith("normal"):
                    vals = [
                        float(x)
                        for x in line.replace(":", " ")
                        .replace(",", " ")
                        .replace("(", " ")
                        .replace(")", " ")
                        .split()[1:4]
                    ]
                    return np.array(vals) / np.linalg.norm(vals)
            lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
            try:
                mat = np.array([[float(x) for x in ln.split()] for ln in lines[-4:]])
                return mat[:3, 2] / np.linalg.norm(mat[:3, 2])
            except (ValueError, IndexError):
                continue
    return None


def real_leaves(quick: bool) -> None:
    from service.adapters.scan_io import load_points_text
    from service.core.measure import measure_leaf

    files = sorted((SHARED / "single_leaves").glob("*/*.txt"))
    if not files:
        print("\nreal leaves: shared data not found, skipped")
        return
    fitters = get_fitters()
    params = MeasureParams(plant_height=False)
    cc_available = bool(shutil.which("CloudCompare") or shutil.which("cloudcompare"))
    print("\nreal single leaves: plane angle (deg) vs the least-squares best-fit plane of the cleaned points"
          + ("; cc = CloudCompare -BEST_FIT_PLANE vs our PCA" if cc_available else
             " (CloudCompare not installed: PCA is the stand-in)"))  # fmt: skip
    head = "".join(f"{m:>11}" for m in ("leafgrow", "open3d", "pyransac3d")) + (
        "      cc" if cc_available else ""
    )
    print(f"{'leaf':>34} {'N':>6} {head}   lengths leafgrow/open3d/pyransac3d/paper/pca (mm)")
    for f in files:
        pts = load_points_text(f)[:, :3]
        clean = pts[clean_points(pts)]
        pca = fitters["pca"](clean, threshold_mm=2.0, rng=np.random.default_rng(0))
        angs = []
        for m in ("leafgrow", "open3d", "pyransac3d"):
            fit = fitters[m](clean, threshold_mm=2.0, rng=np.random.default_rng(0))
            angs.append(
                np.degrees(np.arccos(min(1.0, abs(float(fit.normal @ pca.normal))))) if fit else np.nan
            )
        cc = ""
        if cc_available:
            n_cc = _cloudcompare_normal(clean)
            cc = (
                f"{np.degrees(np.arccos(min(1.0, abs(float(n_cc @ pca.normal))))):8.3f}"
                if n_cc is not None
                else "     n/a"
            )
        lengths = []
        for m in METHODS:
            from service.core.measure import _resolve

            main, lf_, wf_ = _resolve(m, fitters)
            lf = measure_leaf(pts, fitter=main, length_fitter=lf_, width_fitter=wf_, params=params,
                              rng=np.random.default_rng(0))  # fmt: skip
            lengths.append(f"{lf.length_mm:.1f}")
        name = f"{f.parent.name}/{f.name[:24]}"
        print(
            f"{name:>34} {len(pts):6d} "
            + "".join(f"{a:11.3f}" for a in angs)
            + cc
            + "   "
            + "/".join(lengths)
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="24 leaves instead of 200 (< 30 s)")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--worst", type=int, default=8, help="per-leaf diagnostics of the N worst bent leaves")
    a = ap.parse_args()
    n_t, n_m = (20, 4) if a.quick else (170, 30)
    t0 = time.perf_counter()
    rows = simulate(n_t, n_m, occluded_share=0.25, seed=a.seed)
    print(f"{len(rows)} synthetic leaves ({n_t} tomato leaflets 20-90 mm, {n_m} maize-like 200-800 mm), "
          f"seed {a.seed}, simulated and measured in {time.perf_counter() - t0:.0f} s")  # fmt: skip
    vis = [r for r in rows if not r["occluded"] and r["visible"] >= 0.98]
    selfocc = [r for r in rows if not r["occluded"] and r["visible"] < 0.98]
    occ = [r for r in rows if r["occluded"]]
    _table(vis, "FULLY VISIBLE, all")
    _table([r for r in vis if r["kind"] == "tomato"], "FULLY VISIBLE, tomato leaflets")
    _table([r for r in vis if r["kind"] == "maize"], "FULLY VISIBLE, maize-like leaves")
    _table(selfocc, "SELF-OCCLUDED / GRAZING (< 98% of the surface visible, no occluder; truth = whole leaf)")
    _table(occ, "PARTLY OCCLUDED (10-30% hidden by a nearer disc; truth = whole leaf)")
    bent = [r for r in vis if r["bend_deg"] >= 20]
    _surface_area(bent, "BENT LEAVES (>= 20 deg along the midrib), fully visible")
    _worst(bent, a.worst)
    _coverage(vis)
    occ_flag = np.mean(["occluded" in r["leafgrow"].flags for r in occ]) * 100 if occ else float("nan")
    print(f"'occluded' flag raised on {occ_flag:.0f}% of the occluded leaves")
    times = {m: np.mean([r[f"t_{m}"] for r in rows]) * 1e3 for m in METHODS}
    print("mean time per leaf incl. cleaning (ms): " + ", ".join(f"{m} {t:.0f}" for m, t in times.items()))
    real_leaves(a.quick)


if __name__ == "__main__":
    main()
