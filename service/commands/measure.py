"""``leafgrow measure``: measure the leaves of scans from files, without the service.

    leafgrow measure INPUT... [--image IMG] [--masks MASKS.png | --coco FILE.json] [--camera CAM.json]
                     [--depth D.png] [--units mm|m] [--columns x,y,z,...] [--label-property NAME]
                     [--label-from class=3:instance] [--method leafgrow|open3d|pyransac3d|paper|pca]
                     [--format table|json|csv] [--seed N] [--detector-params JSON]

INPUT: point clouds (PLY, PCD, or .txt/.xyz/.csv/.pts text) or folders of them. A cloud with an image
grid (organized PLY, or any cloud with --camera) is measured through masks (--masks / --coco, per-point
labels, or the leaf detector on the colour image); a cloud with no grid and no camera is measured from
its per-point leaf labels directly in 3D. With --depth (and --camera) no INPUT is needed. Several inputs:
one row per leaf with its file (csv: a long-format table), a progress bar on stderr; a file that cannot
be measured is reported by name and skipped, and the exit code is 2 at the end. --image / --masks /
--coco / --camera / --depth apply to a single input. Never imports torch unless the detector needs it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

METHODS = ("leafgrow", "open3d", "pyransac3d", "paper", "pca")
CLOUD_SUFFIXES = (".ply", ".pcd", ".txt", ".xyz", ".csv", ".pts")
COLUMNS = (
    "file", "label", "length_mm", "width_mm", "surface_length_mm", "area_mm2", "projected_area_mm2",
    "length_sigma_mm", "width_sigma_mm", "n_points", "inlier_ratio", "rms_mm", "centroid_x_mm", "centroid_y_mm",
    "centroid_z_mm", "flags", "plant_height_mm", "method", "pipeline_version", "input",
)  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="*", default=[], metavar="INPUT",
                        help="point clouds or folders of them ('-' or none with --depth)")  # fmt: skip
    parser.add_argument("--image", help="RGB image (PNG/JPEG), same size as the cloud")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--masks", help="16-bit instance label PNG (0 = background)")
    group.add_argument("--coco", help="COCO JSON with the leaf instances of this image")
    parser.add_argument("--camera", help="camera JSON (fx, fy, cx, cy, width, height[, pose])")
    parser.add_argument("--depth", help="16-bit depth PNG in mm (needs --camera)")
    parser.add_argument("--units", choices=("mm", "m"), default=None,
                        help="units of the cloud coordinates (default: mm for camera clouds, detected for "
                        "point tables and stated)")  # fmt: skip
    parser.add_argument("--columns", help="text clouds: the column names, e.g. x,y,z,r,g,b,class,instance")
    parser.add_argument("--label-property", help="the per-point leaf label property / column")
    parser.add_argument("--label-from", metavar="RULE",
                        help="which points are leaves, e.g. class=3:instance (class 3, one leaf per instance); "
                        "'all': the whole file is one leaf (single-leaf data sets)")
    parser.add_argument("--method", choices=METHODS, default="leafgrow", help="plane fitting method")
    parser.add_argument("--format", choices=("table", "json", "csv"), default="table", dest="fmt")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the plane fits")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--detector-params", default=None, metavar="JSON",
        help='ClassicalParams overrides for the detector (no masks given), e.g. \'{"normal_jump_deg": 30}\'')


class InputError(Exception):
    """A file that cannot be measured (message names the problem)."""


def _fail(msg: str) -> int:
    print(f"leafgrow measure: {msg}", file=sys.stderr)
    return 2


def _fmt(x: object) -> str:
    if isinstance(x, float):
        return "nan" if x != x else f"{x:.2f}"
    if isinstance(x, tuple | list):
        return "|".join(map(str, x))
    return str(x)


def expand_inputs(inputs: list[str]) -> list[Path]:
    """Files as given, folders as their point-cloud files (sorted, not recursive into hidden folders)."""
    out: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            out.extend(sorted(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in CLOUD_SUFFIXES
                              and not any(part.startswith(".") for part in f.relative_to(p).parts)))  # fmt: skip
        else:
            out.append(p)
    return out


def _options(args: argparse.Namespace) -> dict[str, str]:
    return {k: v for k, v in (("columns", args.columns), ("label_property", args.label_property),
                              ("label_from", args.label_from)) if v}  # fmt: skip


def measure_file(path: Path | None, args: argparse.Namespace, detector_params: dict[str, Any]) -> Any:
    """One scan's ``ScanMeasurement`` (raises InputError for input that cannot be measured)."""
    from service.adapters import scan_io
    from service.adapters.errors import ScanFormatError

    units = args.units or "auto"
    try:
        if path is not None and args.camera is None and args.masks is None and args.coco is None \
                and not scan_io.has_grid(path, image_path=args.image):  # fmt: skip
            return _measure_points(path, args, units)
        cloud = scan_io.load_scan(path, image_path=args.image, depth_path=args.depth, camera_path=args.camera,
                                  units=units)  # fmt: skip
        labels = None
        if args.masks or args.coco:
            labels = scan_io.load_labels(args.masks, coco_path=args.coco, height=cloud.height, width=cloud.width)
        elif path is not None and scan_io.cloud_format(path) == "ply" and scan_io.ply_point_labels(path) is not None:
            cloud, labels = scan_io.load_scan_with_point_labels(
                path, image_path=args.image, camera_path=args.camera, units=units
            )
        if labels is None:
            if cloud.rgb is None:
                raise InputError("no masks given and no colour to detect leaves in (pass --masks, --coco or "
                                 "--image)")  # fmt: skip
            try:
                from service.adapters.detectors import get_detector

                detector = get_detector("classical", params=detector_params)
            except ImportError as exc:
                raise InputError(f"no masks given and no detector available ({exc})") from exc
            labels = detector.detect(cloud.rgb, cloud).to_label_image()
        from service.adapters.fitters import measure

        return measure(cloud, labels, method=args.method, seed=args.seed)
    except ScanFormatError as exc:
        raise InputError(str(exc)) from exc
    except FileNotFoundError as exc:
        raise InputError(f"file not found: {exc.filename}") from exc
    except OSError as exc:
        raise InputError(f"cannot read input: {exc}") from exc


def _measure_points(path: Path, args: argparse.Namespace, units: str) -> Any:
    from service.adapters import scan_io
    from service.adapters.fitters import POINT_METHODS, measure_points

    if args.method not in POINT_METHODS:
        raise InputError(f"--method {args.method}: labelled points are measured with {', '.join(POINT_METHODS)}")
    table = scan_io.read_cloud_points(path, units=units, options=_options(args))
    if table.labels is None or not (table.labels > 0).any():
        raise InputError(
            f"cloud: {path.name} has {table.xyz.shape[0]} points and no image grid, and no per-point leaf labels "
            "(a label/instance/leaf/class property, --label-property, or --columns with --label-from); give "
            "--camera with --image or --masks to measure it through an image"
        )
    result = measure_points(table.xyz, table.labels, method=args.method, seed=args.seed)
    result.params.update(units=table.units + (" (detected)" if table.units_detected else ""),
                         label_source=table.label_source, format=table.fmt)  # fmt: skip
    return result


def _check_detector_params(args: argparse.Namespace) -> dict[str, Any]:
    import json

    if args.detector_params is None:
        return {}
    if args.masks or args.coco:
        raise InputError("--detector-params applies to the detector: not with --masks or --coco")
    try:
        params = json.loads(args.detector_params)
    except json.JSONDecodeError as exc:
        raise InputError(f"--detector-params: not JSON ({exc})") from exc
    if not isinstance(params, dict):
        raise InputError("--detector-params: give a JSON object of parameter names and values")
    from service.core.detection.classical import ClassicalParams

    try:
        ClassicalParams.from_overrides(params)
    except ValueError as exc:
        raise InputError(f"--detector-params: {exc}") from exc
    return params


def _rows(name: str, d: dict[str, Any]) -> list[list[Any]]:
    rows = []
    for leaf in d["leaves"]:
        c = leaf["centroid_mm"]
        rec = {**leaf, "file": name, "centroid_x_mm": c[0], "centroid_y_mm": c[1], "centroid_z_mm": c[2],
               "flags": "|".join(leaf["flags"]), "plant_height_mm": d["plant_height_mm"], "method": d["method"],
               "pipeline_version": d["version"], "input": d["params"].get("input", "image-masks")}  # fmt: skip
        rows.append(["" if rec[k] is None else rec[k] for k in COLUMNS])
    return rows


def _table(out: Any, name: str | None, result: Any) -> None:
    leaves = result.leaves
    if name:
        out.write(f"{name}: ")
    out.write(f"{len(leaves)} leaves, method {result.method}, pipeline {result.version}, ")
    out.write(f"plant height {_fmt(result.plant_height_mm)} mm")
    if "units" in result.params:
        out.write(f", units {result.params['units']}")
    out.write("\n")
    head = ("label", "length", "width", "surf_len", "area", "proj_area", "points", "inliers", "rms", "flags")
    out.write("  ".join(f"{h:>9}" for h in head) + "\n")
    for lf in leaves:
        row = (lf.label, lf.length_mm, lf.width_mm, lf.surface_length_mm, lf.area_mm2, lf.projected_area_mm2,
               lf.n_points, lf.inlier_ratio, lf.rms_mm, ",".join(lf.flags) or "-")  # fmt: skip
        out.write("  ".join(f"{_fmt(v):>9}" for v in row) + "\n")


def run(args: argparse.Namespace) -> int:
    import csv
    import json

    inputs = [i for i in args.inputs if i != "-"]
    if not inputs and args.depth is None:
        return _fail("give a point cloud (or a folder of them), or --depth with --camera")
    files: list[Path | None] = list(expand_inputs(inputs)) if inputs else [None]
    if inputs and not files:
        return _fail(f"no point-cloud files ({', '.join(CLOUD_SUFFIXES)}) in {', '.join(inputs)}")
    single = len(files) == 1
    if not single and any((args.image, args.masks, args.coco, args.camera, args.depth)):
        return _fail("--image, --masks, --coco, --camera and --depth apply to a single input")
    try:
        detector_params = _check_detector_params(args)
    except InputError as exc:
        return _fail(str(exc))
    out = sys.stdout
    writer = csv.writer(out) if args.fmt == "csv" else None
    if writer is not None:
        writer.writerow(COLUMNS)
    from tqdm import tqdm

    bar = tqdm(files, unit="file", file=sys.stderr, disable=args.quiet or single, desc="measuring")
    bad: list[str] = []
    results: list[dict[str, Any]] = []
    for path in bar:
        name = str(path) if path is not None else str(args.depth)
        try:
            result = measure_file(path, args, detector_params)
        except InputError as exc:
            if single:
                return _fail(str(exc))
            bad.append(name)
            tqdm.write(f"leafgrow measure: {name}: {exc} (skipped)", file=sys.stderr)
            continue
        d = result.to_dict()
        if writer is not None:
            writer.writerows(_rows(name, d))
            out.flush()
        elif args.fmt == "json":
            results.append({"file": name, **d} if not single else d)
        else:
            _table(out, None if single else name, result)
    if args.fmt == "json":
        json.dump(results[0] if single else results, out, indent=2, allow_nan=False)
        out.write("\n")
    if bad:
        print(f"leafgrow measure: {len(bad)} of {len(files)} files could not be measured: {', '.join(bad)}",
              file=sys.stderr)  # fmt: skip
        return 2
    return 0
