"""Speed: our plane fitter vs Open3D segment_plane vs pyRANSAC-3D, whole-scan measurement, PLY reading.

    .venv/bin/python bench/speed.py           # ~1-2 min
    .venv/bin/python bench/speed.py --quick   # < 30 s

1. Plane fitters at the same threshold (2 mm) and 1000 max iterations on the same points: flat,
   tilted synthetic leaves (exact true normal) with Zivid-like noise and 3% spikes, 5000 points each (the
   pipeline's fitting subset), plus the real single leaves. Time per fit (median of repeats, one
   thread for our code; Open3D may use several; CPU time of all threads reported too) and plane error (degrees from the true normal; for real
   leaves from the least-squares plane) measured in the same run, with ratios.
2. A 1920 x 1200 organized scan with 30 masked tomato leaflets: measure_scan (method leafgrow), wall
   and CPU time, peak traced memory. ``--baseline DIR`` (another checkout, e.g. ``git worktree add
   /tmp/wt9 0dced1f``) times that checkout's measure_scan on the same scan in the same process,
   alternating with ours call by call, so both see the same machine load (paired before/after).
3. Reading a 2.3M-point binary PLY (x y z float + rgb uchar) vs numpy.fromfile of the same bytes.
Benchmarks print; they assert nothing.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._leaves import LeafSpec, _rot, make_scan, render  # noqa: E402
from service.adapters.fitters import open3d_fitter, pyransac3d_fitter  # noqa: E402
from service.core.plane import fit_leaf_plane, fit_plane, fit_plane_pca  # noqa: E402

SHARED = Path(os.environ.get("LEAFGROW_SHARED_DATA", ROOT.parent / "shared" / "data" / "real"))
FITTERS = {
    "leafgrow MSAC (fit_plane)": fit_plane,
    "leafgrow leaf plane": fit_leaf_plane,
    "open3d segment_plane": open3d_fitter,
    "pyransac3d Plane.fit": pyransac3d_fitter,
}


def _timeit(fn, reps: int) -> tuple[float, object]:
    best = []
    out = None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        best.append(time.perf_counter() - t0)
    return float(np.median(best)), out


def _timeit_cpu(fn, reps: int) -> tuple[float, float, object]:
    """(median wall s, median CPU s of this process, all threads, last result) over ``reps`` calls."""
    walls, cpus = [], []
    out = None
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return float(np.median(walls)), float(np.median(cpus)), out


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(min(1.0, abs(float(a @ b) / np.linalg.norm(a) / np.linalg.norm(b))))))


def leaf_point_sets(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, str]]:
    sets = []
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        spec = LeafSpec(length=rng.uniform(30, 90), width=0, pitch=np.deg2rad(rng.uniform(-50, 50)),
                        roll=np.deg2rad(rng.uniform(-20, 20)), yaw=rng.uniform(0, 6.28), distance=rng.uniform(300, 600))  # fmt: skip
        spec = LeafSpec(**{**spec.__dict__, "width": spec.length * 0.5})
        leaf = render(spec, rng=rng, outlier_fraction=0.03)
        pts = leaf.xyz[leaf.labels == 1].astype(np.float64)
        pts = pts[np.isfinite(pts).all(1)]
        pts = pts[rng.choice(len(pts), size=min(5000, len(pts)), replace=False)]
        true_n = _rot(spec.roll, spec.pitch, spec.yaw) @ np.array([0.0, 0.0, 1.0])
        sets.append((pts, true_n, f"synthetic {spec.length:.0f} mm"))
    return sets


def real_point_sets() -> list[tuple[np.ndarray, np.ndarray, str]]:
    from service.adapters.scan_io import load_points_text
    from service.core.cleaning import clean_points

    out = []
    for f in sorted((SHARED / "single_leaves").glob("*/*.txt")):
        pts = load_points_text(f)[:, :3]
        ref = fit_plane_pca(pts[clean_points(pts)])
        out.append((pts, ref.normal, f"real {f.parent.name}"))
    return out


def bench_fitters(sets, reps: int, label: str) -> None:
    times = {k: [] for k in FITTERS}
    cpus = {k: [] for k in FITTERS}
    errs = {k: [] for k in FITTERS}
    for pts, true_n, _ in sets:
        for k, f in FITTERS.items():
            t, c, fit = _timeit_cpu(
                lambda f=f, pts=pts: f(pts, threshold_mm=2.0, rng=np.random.default_rng(0)), reps
            )
            times[k].append(t)
            cpus[k].append(c)
            errs[k].append(_angle(fit.normal, true_n) if fit else np.nan)
    base = np.mean(times["leafgrow MSAC (fit_plane)"])
    base_cpu = np.mean(cpus["leafgrow MSAC (fit_plane)"])
    print(f"\n{label}: {len(sets)} point sets, threshold 2 mm, max 1000 iterations")
    print(f"{'fitter':>28} {'ms/fit':>9} {'x slower than ours':>19} {'CPU ms/fit':>11} {'x (CPU)':>8} "
          f"{'plane err mean':>15} {'median':>8} {'max':>8} (deg)")  # fmt: skip
    for k in FITTERS:
        e = np.array(errs[k])
        print(f"{k:>28} {np.mean(times[k]) * 1e3:9.2f} {np.mean(times[k]) / base:19.1f} "
              f"{np.mean(cpus[k]) * 1e3:11.2f} {np.mean(cpus[k]) / base_cpu:8.1f} {np.nanmean(e):15.3f} "
              f"{np.nanmedian(e):8.3f} {np.nanmax(e):8.3f}")  # fmt: skip


def bench_scan(reps: int) -> None:
    from service.core.measure import measure_scan

    cloud, labels = make_scan(30, rng=np.random.default_rng(11))
    n_px = np.bincount(labels.ravel())[1:]
    measure_scan(cloud, labels)  # warm-up (imports, caches)
    walls, cpus = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        res = measure_scan(cloud, labels)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    tracemalloc.start()
    measure_scan(cloud, labels)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(f"\nwhole scan {cloud.width}x{cloud.height}, 30 leaflets of {n_px.min()}-{n_px.max()} px "
          f"(mean {n_px.mean():.0f}): measure_scan leafgrow wall {min(walls) * 1e3:.0f} ms (median {np.median(walls) * 1e3:.0f}), "
          f"CPU {min(cpus) * 1e3:.0f} ms, incl. plant height; valid leaves {sum(lf.valid for lf in res.leaves)}/30; "
          f"peak traced memory {peak / 2**20:.0f} MiB")  # fmt: skip


def _baseline_measure_scan(checkout: Path):
    """(measure_scan, ScanCloud, CameraModel) of another checkout's ``service`` package, imported under
    another name (a copy with its ``service`` imports renamed) next to ours."""
    import atexit
    import importlib
    import re
    import shutil

    dst = Path(tempfile.mkdtemp(prefix="leafgrow_baseline_"))
    atexit.register(shutil.rmtree, dst, True)  # the copy is gone when the benchmark exits
    pkg = dst / "service_baseline"
    shutil.copytree(checkout / "service", pkg, ignore=shutil.ignore_patterns("__pycache__"))
    for f in pkg.rglob("*.py"):
        src = f.read_text()
        f.write_text(re.sub(r"\b(from|import) service(\.|\b)", r"\1 service_baseline\2", src))
    sys.path.insert(0, str(dst))
    measure = importlib.import_module("service_baseline.core.measure")
    types = importlib.import_module("service_baseline.core.types")
    return measure.measure_scan, types.ScanCloud, types.CameraModel


def bench_scan_paired(reps: int, baseline: Path) -> None:
    from service.core.measure import measure_scan

    old_scan, OldCloud, OldCamera = _baseline_measure_scan(baseline)
    cloud, labels = make_scan(30, rng=np.random.default_rng(11))
    cam = cloud.camera
    old_cam = (
        None if cam is None else OldCamera(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, cam.pose)
    )
    old_cloud = OldCloud(xyz=cloud.xyz, rgb=cloud.rgb, camera=old_cam)
    measure_scan(cloud, labels)
    old_scan(old_cloud, labels)
    new_cpu, old_cpu = [], []
    for _ in range(reps):
        c0 = time.process_time()
        old_scan(old_cloud, labels)
        old_cpu.append(time.process_time() - c0)
        c0 = time.process_time()
        measure_scan(cloud, labels)
        new_cpu.append(time.process_time() - c0)
    o, n = np.array(old_cpu) * 1e3, np.array(new_cpu) * 1e3
    print(f"\nwhole scan, paired with {baseline} ({reps} alternating calls, CPU ms): baseline min {o.min():.0f} "
          f"median {np.median(o):.0f}, ours min {n.min():.0f} median {np.median(n):.0f}; ours / baseline: "
          f"{np.median(n / o):.2f} (median of the pairs), {n.min() / o.min():.2f} (minima)")  # fmt: skip


def bench_ply(reps: int) -> None:
    from service.adapters.ply import read_header, read_vertices, write_ply
    from service.adapters.scan_io import load_scan

    rng = np.random.default_rng(0)
    n = 1920 * 1200
    xyz = rng.normal(0, 100, (n, 3)).astype(np.float32)
    rgb = rng.integers(0, 255, (n, 3), dtype=np.uint8)
    with tempfile.TemporaryDirectory() as d:
        p = write_ply(Path(d) / "scan.ply", xyz, rgb, comments=("width 1920", "height 1200"))
        h = read_header(p)
        dt = np.dtype(
            [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
        )
        np.fromfile(p, dtype=dt, offset=h.header_bytes)  # warm the page cache
        t_np, _ = _timeit(lambda: np.fromfile(p, dtype=dt, offset=h.header_bytes), reps)
        t_raw, _ = _timeit(lambda: np.fromfile(p, dtype=np.uint8), reps)
        t_ours, v = _timeit(lambda: read_vertices(p), reps)
        t_scan, _ = _timeit(lambda: load_scan(p), reps)
        assert np.array_equal(v.xyz, xyz)
        print(f"\nPLY read, {n} points ({os.path.getsize(p) / 2**20:.0f} MiB, binary LE): numpy.fromfile records "
              f"{t_np * 1e3:.0f} ms, raw bytes {t_raw * 1e3:.0f} ms; read_vertices (xyz + rgb arrays) {t_ours * 1e3:.0f} ms "
              f"= {t_ours / t_np:.2f}x numpy records, {t_ours / t_raw:.2f}x raw; load_scan (organized ScanCloud) "
              f"{t_scan * 1e3:.0f} ms = {t_scan / t_np:.2f}x")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--baseline", type=Path, default=None, help="another checkout to time the scan against")
    ap.add_argument("--scan-only", action="store_true", help="only the whole-scan timing")
    a = ap.parse_args()
    if a.scan_only:
        bench_scan(10 if not a.quick else 3)
        if a.baseline is not None:
            bench_scan_paired(20 if not a.quick else 6, a.baseline)
        return
    reps = 3 if a.quick else 5
    sets = leaf_point_sets(6 if a.quick else 20, seed=7)
    bench_fitters(sets, reps, "synthetic tilted leaves with 3% spikes (true normal known)")
    real = real_point_sets()
    if real:
        bench_fitters(real, reps, "real single leaves (reference: least-squares plane of the cleaned points)")
    bench_scan(reps)
    if a.baseline is not None:
        bench_scan_paired(4 * reps, a.baseline)
    bench_ply(reps)
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(f"\npeak resident memory of this benchmark process: {ru.ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
