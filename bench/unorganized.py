"""Labelled unorganized clouds against the organized pipeline on the same simulated leaves, maize-like
arched leaves, and the cost of a 3-million-point cloud.

    .venv/bin/python bench/unorganized.py [--quick] [--seeds 901 902] [--no-speed]

1. Simulated scans (seeds used for nothing else): every leaf measured (a) by the organized pipeline with
   the TRUE masks, (b) from the scan's points as an unorganized labelled cloud (no camera), (c) from the
   same points on a 4 mm voxel grid. Length / width RMSE over the leaves (a) trusts (>= 80 % visible, not
   at the border, no untrusted flag), the ratio (b) / (a); area against the true one-sided area on the
   bent leaves (surface length >= 1.02 x length).
2. Three viewpoints of a plant stitched into one cloud with a rigid misalignment (double surfaces).
3. Maize-like plants (``service.synthetic.maize``): surface length along the midrib, width and area.
4. A 3-million-point labelled PLY measured by ``leafgrow measure`` in a child process on one thread:
   wall time and peak resident memory.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.adapters.fitters import measure, measure_points  # noqa: E402
from service.core.types import UNTRUSTED_SIZE_FLAGS  # noqa: E402
from service.synthetic import SimConfig  # noqa: E402
from service.synthetic.maize import maize_plant  # noqa: E402
from service.synthetic.season import simulate_season  # noqa: E402
from service.synthetic.unorganized import label_truth, labelled_points, voxel_grid  # noqa: E402


def _rmse(e: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(e)))) if e else float("nan")


def compare(seeds: list[int], plants: int, weeks: int, width: int, height: int) -> None:
    cfg = SimConfig().at_resolution(width, height)
    err: dict[str, dict[str, list[float]]] = {k: {"length": [], "width": [], "area": []} for k in ("organized", "points", "voxel4")}
    n_leaves = n_bent = 0
    t_org = t_pts = 0.0
    for seed in seeds:
        for scan in simulate_season(plants, weeks, seed=seed, config=cfg):
            truth = label_truth(scan)
            t0 = time.perf_counter()
            org = {lf.label: lf for lf in measure(scan.cloud, scan.labels.astype(np.int32)).leaves}
            t1 = time.perf_counter()
            xyz, lab = labelled_points(scan)
            pts = {lf.label: lf for lf in measure_points(xyz, lab).leaves}
            t2 = time.perf_counter()
            vx, vl, _ = voxel_grid(xyz, lab, voxel_mm=4.0)
            vox = {lf.label: lf for lf in measure_points(vx, vl).leaves}
            t_org += t1 - t0
            t_pts += t2 - t1
            for label, t in truth.items():
                o = org.get(label)
                if o is None or t["visible_fraction"] < 0.8 or t["border"] or set(o.flags) & UNTRUSTED_SIZE_FLAGS:
                    continue
                if not np.isfinite(o.length_mm):
                    continue
                n_leaves += 1
                bent = t["surface_length_mm"] >= 1.02 * t["length_mm"]
                n_bent += bent
                for name, m in (("organized", o), ("points", pts.get(label)), ("voxel4", vox.get(label))):
                    if m is None or not np.isfinite(m.length_mm):
                        continue
                    err[name]["length"].append(m.length_mm - t["length_mm"])
                    err[name]["width"].append(m.width_mm - t["width_mm"])
                    if bent:
                        err[name]["area"].append(m.area_mm2 / t["area_mm2"] - 1.0)
    print(f"simulated scans, seeds {seeds}, {plants} plants x {weeks} weeks at {width}x{height}: "
          f"{n_leaves} trusted leaves ({n_bent} bent); measuring {t_org:.1f} s organized, {t_pts:.1f} s points")
    base = err["organized"]
    print(f"{'input':<10} {'n':>5} {'length RMSE':>12} {'ratio':>6} {'width RMSE':>11} {'ratio':>6} "
          f"{'bent area |err| median':>23} {'within 5 %':>10}")
    for name, e in err.items():
        lr, wr = _rmse(e["length"]), _rmse(e["width"])
        a = np.abs(e["area"]) if e["area"] else np.array([np.nan])
        print(f"{name:<10} {len(e['length']):>5} {lr:>9.2f} mm {lr / _rmse(base['length']):>6.2f} {wr:>8.2f} mm "
              f"{wr / _rmse(base['width']):>6.2f} {100 * float(np.median(a)):>21.1f} % {100 * float(np.mean(a <= 0.05)):>8.0f} %")


def multiview(seeds: list[int], width: int, height: int, misalign_mm: float = 2.0) -> None:
    """Three viewpoints of each plant stitched into one labelled cloud, each later view moved by a rigid
    misalignment of ``misalign_mm`` (double surfaces): sizes against the truth, beside the first view's
    own points alone."""
    from service.synthetic.season import make_plants
    from service.synthetic.unorganized import multiview_points, render_views

    cfg = SimConfig().at_resolution(width, height)
    views = [(-90.0, 50.0), (-30.0, 50.0), (-150.0, 50.0)]
    err: dict[str, dict[str, list[float]]] = {k: {"length": [], "width": [], "area": []} for k in ("one view", "stitched")}
    n_pts = 0
    for seed in seeds:
        for plant in make_plants(2, 4, seed=seed, config=cfg):
            state = plant.state(3)
            scans = render_views(state, cfg, views, seed=seed * 100 + plant.index)
            mv = multiview_points(scans, misalign_mm=misalign_mm, seed=seed)
            n_pts += len(mv.xyz)
            one_xyz, one_lab = labelled_points(scans[0])
            t0 = label_truth(scans[0])
            one = {lf.label: lf for lf in measure_points(one_xyz, one_lab).leaves}
            both = {lf.label: lf for lf in measure_points(mv.xyz, mv.labels).leaves}
            leaf_of = {lab: t["leaf_id"] for lab, t in t0.items()}
            label_mv = {leaf: lab for lab, leaf in mv.label_to_leaf_id.items()}
            for lab, t in t0.items():
                if t["visible_fraction"] < 0.8 or t["border"]:
                    continue
                for name, m in (("one view", one.get(lab)), ("stitched", both.get(label_mv.get(leaf_of[lab], -1)))):
                    if m is None or not np.isfinite(m.length_mm):
                        continue
                    err[name]["length"].append(m.length_mm - t["length_mm"])
                    err[name]["width"].append(m.width_mm - t["width_mm"])
                    err[name]["area"].append(m.area_mm2 / t["area_mm2"] - 1.0)
    print(f"three stitched views ({misalign_mm} mm misalignment), seeds {seeds}, 2 plants each, week 3 at "
          f"{width}x{height}: {n_pts:,} points; leaves >= 80 % visible in the first view")
    for name, e in err.items():
        print(f"  {name:<9} {len(e['length'])} leaves: length RMSE {_rmse(e['length']):.2f} mm, width RMSE "
              f"{_rmse(e['width']):.2f} mm, area |err| median {100 * float(np.median(np.abs(e['area']))):.1f} %")


def maize(seeds: list[int], n_leaves: int) -> None:
    rows = {"points": [], "voxel4": []}
    for seed in seeds:
        xyz, lab, truth = maize_plant(seed, n_leaves)
        vx, vl, _ = voxel_grid(xyz, lab, voxel_mm=4.0)
        for name, (x, lb) in (("points", (xyz, lab)), ("voxel4", (vx, vl))):
            for m in measure_points(x, lb).leaves:
                t = truth[m.label]
                rows[name].append((m.surface_length_mm / t["surface_length_mm"] - 1, m.length_mm / t["surface_length_mm"] - 1,
                                   m.width_mm / t["width_mm"] - 1, m.area_mm2 / t["area_mm2"] - 1))
    print(f"maize-like plants, seeds {seeds} x {n_leaves} leaves (200-900 mm, arched):")
    for name, r in rows.items():
        a = np.abs(np.array(r))
        print(f"  {name:<7} {len(r)} leaves: surface length |err| median {100 * np.median(a[:, 0]):.1f} % max "
              f"{100 * a[:, 0].max():.1f} % (the planar length: median {100 * np.median(a[:, 1]):.0f} % short); "
              f"width {100 * np.median(a[:, 2]):.1f} %; area {100 * np.median(a[:, 3]):.1f} % (max {100 * a[:, 3].max():.1f} %)")


def speed(n_points: int) -> None:
    from service.synthetic.unorganized import write_labelled_ply

    spacing = 2.0
    xyz, lab, _ = maize_plant(7, 12, spacing_mm=spacing, noise_mm=0.3)
    reps = int(np.ceil(n_points / len(xyz)))
    rng = np.random.default_rng(0)
    # denser sampling of the same plant: jittered copies (as a stitched multi-view scan is denser)
    big = np.concatenate([xyz + rng.normal(0, 0.4, xyz.shape) for _ in range(reps)])[:n_points].astype(np.float32)
    big_l = np.tile(lab, reps)[:n_points]
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "big.ply"
        write_labelled_ply(path, big, big_l, None)
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "service.cli", "measure", str(path), "--format", "csv"],
                           cwd=ROOT, env=env, capture_output=True, text=True)  # fmt: skip
        wall = time.perf_counter() - t0
        ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
        peak = ru1.ru_maxrss
    assert r.returncode == 0, r.stderr[-2000:]
    rows = len(r.stdout.strip().splitlines()) - 1
    print(f"{n_points:,} labelled points ({int((big_l > 0).sum()):,} on {rows} leaves), one thread, "
          f"`leafgrow measure` end to end: {cpu:.1f} s CPU ({wall:.1f} s wall on this machine now), peak RSS "
          f"{max(peak, before) / 1024:.0f} MB (targets: 10 s on one core, 2048 MB)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one seed, 960x600, fewer maize plants")
    ap.add_argument("--seeds", type=int, nargs="+", default=[901, 902])
    ap.add_argument("--no-speed", action="store_true")
    a = ap.parse_args()
    if a.quick:
        compare(a.seeds[:1], 2, 3, 960, 600)
        multiview(a.seeds[:1], 960, 600)
        maize([a.seeds[0]], 6)
    else:
        compare(a.seeds, 3, 4, 1920, 1200)
        multiview(a.seeds, 1920, 1200)
        maize(a.seeds + [s + 1000 for s in a.seeds], 8)
    if not a.no_speed:
        speed(3_000_000)


if __name__ == "__main__":
    main()
