"""``leafgrow measure``: measure the leaves of one scan from files, without the service.

    leafgrow measure CLOUD [--image IMG] [--masks MASKS.png | --coco FILE.json] [--camera CAM.json]
                     [--depth D.png] [--units mm|m] [--method leafgrow|open3d|pyransac3d|paper|pca]
                     [--format table|json|csv] [--seed N] [--detector-params JSON]

CLOUD may be "-" (or omitted with --depth) to build the scan from a depth PNG + camera. Without masks
the leaf detector (``service.adapters.detectors``) segments the image. JSON output is
``ScanMeasurement.to_dict()``. Bad input: a message on stderr and exit code 2. Never imports torch unless
the detector needs it.
"""

from __future__ import annotations

import argparse
import sys

METHODS = ("leafgrow", "open3d", "pyransac3d", "paper", "pca")
COLUMNS = (
    "label", "length_mm", "width_mm", "surface_length_mm", "area_mm2", "projected_area_mm2", "n_points",
    "inlier_ratio", "rms_mm", "length_sigma_mm", "width_sigma_mm", "flags",
)  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cloud", nargs="?", default=None, help="point cloud PLY ('-' or omit with --depth)")
    parser.add_argument("--image", help="RGB image (PNG/JPEG), same size as the cloud")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--masks", help="16-bit instance label PNG (0 = background)")
    group.add_argument("--coco", help="COCO JSON with the leaf instances of this image")
    parser.add_argument("--camera", help="camera JSON (fx, fy, cx, cy, width, height[, pose])")
    parser.add_argument("--depth", help="16-bit depth PNG in mm (needs --camera)")
    parser.add_argument("--units", choices=("mm", "m"), default="mm", help="units of the cloud coordinates")
    parser.add_argument("--method", choices=METHODS, default="leafgrow", help="plane fitting method")
    parser.add_argument("--format", choices=("table", "json", "csv"), default="table", dest="fmt")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the plane fits")
    parser.add_argument(
        "--detector-params", default=None, metavar="JSON",
        help='ClassicalParams overrides for the detector (no masks given), e.g. \'{"normal_jump_deg": 28}\'')


def _fail(msg: str) -> int:
    print(f"leafgrow measure: {msg}", file=sys.stderr)
    return 2


def _fmt(x: object) -> str:
    if isinstance(x, float):
        return "nan" if x != x else f"{x:.2f}"
    if isinstance(x, tuple | list):
        return "|".join(map(str, x))
    return str(x)


def run(args: argparse.Namespace) -> int:
    import json

    from service.adapters.errors import ScanFormatError

    cloud_path = None if args.cloud in (None, "-") else args.cloud
    if cloud_path is None and args.depth is None:
        return _fail("give a CLOUD file or --depth with --camera")
    detector_params: dict = {}
    if args.detector_params is not None:
        if args.masks or args.coco:
            return _fail("--detector-params applies to the detector: not with --masks or --coco")
        try:
            detector_params = json.loads(args.detector_params)
        except json.JSONDecodeError as exc:
            return _fail(f"--detector-params: not JSON ({exc})")
        if not isinstance(detector_params, dict):
            return _fail("--detector-params: give a JSON object of parameter names and values")
        from service.core.detection.classical import ClassicalParams

        try:
            ClassicalParams.from_overrides(detector_params)
        except ValueError as exc:
            return _fail(f"--detector-params: {exc}")
    try:
        from service.adapters import scan_io

        cloud = scan_io.load_scan(
            cloud_path,
            image_path=args.image,
            depth_path=args.depth,
            camera_path=args.camera,
            units=args.units,
        )
        if args.masks or args.coco:
            labels = scan_io.load_labels(
                args.masks, coco_path=args.coco, height=cloud.height, width=cloud.width
            )
        else:
            try:
                from service.adapters.detectors import get_detector
            except ImportError:
                return _fail("no masks given and no detector available (pass --masks or --coco)")
            if cloud.rgb is None:
                return _fail(
                    "no masks given and no image to detect leaves in (pass --masks, --coco or --image)"
                )
            try:
                detector = get_detector("classical", params=detector_params)
                labels = detector.detect(cloud.rgb, cloud).to_label_image()
            except ImportError as exc:
                return _fail(f"no masks given and no detector available ({exc})")
        from service.adapters.fitters import measure

        result = measure(cloud, labels, method=args.method, seed=args.seed)
    except ScanFormatError as exc:
        return _fail(str(exc))
    except FileNotFoundError as exc:
        return _fail(f"file not found: {exc.filename}")
    except OSError as exc:
        return _fail(f"cannot read input: {exc}")
    d = result.to_dict()
    out = sys.stdout
    if args.fmt == "json":
        json.dump(d, out, indent=2, allow_nan=False)
        out.write("\n")
    elif args.fmt == "csv":
        import csv

        w = csv.writer(out)
        w.writerow(COLUMNS)
        for leaf in d["leaves"]:
            w.writerow(
                ["" if leaf[c] is None else ("|".join(leaf[c]) if c == "flags" else leaf[c]) for c in COLUMNS]
            )
    else:
        leaves = result.leaves
        out.write(f"{len(leaves)} leaves, method {result.method}, pipeline {result.version}, ")
        out.write(f"plant height {_fmt(result.plant_height_mm)} mm\n")
        head = (
            "label",
            "length",
            "width",
            "surf_len",
            "area",
            "proj_area",
            "points",
            "inliers",
            "rms",
            "flags",
        )
        out.write("  ".join(f"{h:>9}" for h in head) + "\n")
        for lf in leaves:
            row = (lf.label, lf.length_mm, lf.width_mm, lf.surface_length_mm, lf.area_mm2, lf.projected_area_mm2,
                   lf.n_points, lf.inlier_ratio, lf.rms_mm, ",".join(lf.flags) or "-")  # fmt: skip
            out.write("  ".join(f"{_fmt(v):>9}" for v in row) + "\n")
    return 0
