"""The real TomatoPGT leaves (class 3, one leaf per instance, metres) measured by ``leafgrow measure``'s
labelled-points path and by CloudCompare's best-fit plane on the same points.

    apt-get install cloudcompare            # Debian's CloudCompare 2.11, run headless
    .venv/bin/python bench/cloudcompare.py

CloudCompare: ``CloudCompare -SILENT -NO_TIMESTAMP -M_EXPORT_FMT PLY -O leaf.ply -BEST_FIT_PLANE``; the
plane it writes is a rectangle whose two side lengths are taken as its length and width. The same
points are also projected on CloudCompare's plane normal and their extents taken along the projection's
principal axes (the paper's rule), which isolates the plane from the way CloudCompare sizes its
rectangle.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.adapters.fitters import measure_points  # noqa: E402
from service.adapters.ply import read_vertices, write_ply  # noqa: E402
from service.adapters.points import read_points  # noqa: E402
from service.core import leaf_size  # noqa: E402

DATA = Path(os.environ.get("LEAFGROW_SHARED_DATA", ROOT.parent / "shared" / "data" / "real")) / "tomatopgt"
DATES = ("05082025", "05152025")


def _cc_plane(points: np.ndarray, work: Path) -> tuple[float, float, np.ndarray]:
    src = work / "leaf.ply"
    write_ply(src, points.astype(np.float32), binary=False)
    subprocess.run(["CloudCompare", "-SILENT", "-NO_TIMESTAMP", "-M_EXPORT_FMT", "PLY", "-O", str(src),
                    "-BEST_FIT_PLANE"], cwd=work, env=dict(os.environ, QT_QPA_PLATFORM="offscreen"),
                   check=True, capture_output=True, timeout=300)  # fmt: skip
    quad = read_vertices(work / "leaf_BEST_FIT_PLANE.ply").xyz.astype(np.float64)
    sides = sorted(float(np.linalg.norm(quad[i] - quad[j])) for i in range(4) for j in range(i + 1, 4))[:4]
    info = (work / "leaf_BEST_FIT_PLANE_INFO.txt").read_text()
    normal = np.array(info.split("Normal: (")[1].split(")")[0].split(","), dtype=float)
    return max(sides[0], sides[2]), min(sides[0], sides[2]), normal


def main() -> int:
    if shutil.which("CloudCompare") is None:
        print("CloudCompare not installed (apt-get install cloudcompare)")
        return 2
    print(f"{'scan':<10} {'leaf':>4} {'points':>7} {'leafgrow L x W':>16} {'CC rectangle':>14} {'diff':>13} "
          f"{'CC plane, PCA extents':>22} {'diff':>13}")
    with tempfile.TemporaryDirectory() as d:
        for date in DATES:
            t = read_points(DATA / f"BFS_{date}_annotated_ext.txt", units="m", columns="x,y,z,r,g,b,class,instance",
                            label_from="class=3:instance")  # fmt: skip
            for leaf in measure_points(t.xyz, t.labels).leaves:
                pts = t.xyz[t.labels == leaf.label]
                cl, cw, n = _cc_plane(pts, Path(d))
                uv, _, _ = leaf_size.project_on_plane(pts, n / np.linalg.norm(n), 0.0)
                _, (ax, perp) = leaf_size.main_axes(uv)
                pl, pw = float(np.ptp(uv @ ax)), float(np.ptp(uv @ perp))
                print(f"{date:<10} {leaf.label:>4} {pts.shape[0]:>7} {leaf.length_mm:>7.2f} x {leaf.width_mm:<6.2f} "
                      f"{cl:>6.2f} x {cw:<5.2f} {100 * (leaf.length_mm / cl - 1):+5.1f}/{100 * (leaf.width_mm / cw - 1):+5.1f} % "
                      f"{pl:>12.2f} x {pw:<6.2f} {100 * (leaf.length_mm / pl - 1):+5.1f}/{100 * (leaf.width_mm / pw - 1):+5.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
