"""``leafgrow eval-detector``: COCO mask AP / AP50 / AP75 and recall/precision at IoU 0.5 of a detector."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--coco", required=True, help="annotated COCO JSON")
    parser.add_argument("--images", required=True, help="directory holding the images named in the COCO file")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--weights", default=None, help="Mask R-CNN checkpoint (implies --detector maskrcnn)")
    g.add_argument("--detector", default=None, help="detector name: classical (default) or maskrcnn")
    parser.add_argument("--clouds", default=None,
                        help="directory of organized PLY clouds named like the images (<stem>.ply), used by the "
                             "classical detector; default: <stem>.ply or cloud.ply (+ camera.json) next to each image")  # fmt: skip
    parser.add_argument("--units", default="mm", choices=("mm", "m"), help="units of the PLY clouds")
    parser.add_argument("--device", default=None)
    parser.add_argument("--json", action="store_true", help="print the full result as JSON")


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from service.adapters.coco_dataset import CocoImage, evaluate_coco
    from service.adapters.detectors import get_detector
    from service.adapters.errors import ScanFormatError

    name = "maskrcnn" if args.weights else (args.detector or "classical")
    try:
        detector = get_detector(name, weights=args.weights, device=args.device)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cloud_dir = Path(args.clouds) if args.clouds else Path(args.images)
    if args.clouds and not cloud_dir.is_dir():
        print(f"error: clouds directory not found: {cloud_dir}", file=sys.stderr)
        return 2

    def cloud_for(im: CocoImage):  # type: ignore[no-untyped-def]
        if name != "classical":
            return None
        # <clouds>/<image stem>.ply, else the simulator's layout: cloud.ply (+ camera.json) beside the image
        cands = [cloud_dir / (Path(im.file_name).stem + ".ply"), im.path.parent / "cloud.ply"]
        ply = next((c for c in cands if c.is_file()), None)
        if ply is None:
            return None
        from service.adapters.scan_io import load_scan

        cam = ply.parent / "camera.json"
        return load_scan(
            ply, image_path=im.path, camera_path=cam if cam.is_file() else None, units=args.units
        )

    try:
        res = evaluate_coco(
            args.coco, args.images, detector, cloud_for=cloud_for, progress=sys.stderr.isatty()
        )
    except (ScanFormatError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(res, indent=2, default=float))
        return 0
    print(f"detector {res['detector']['name']} {res['detector']['version']}"
          + (f" weights sha256 {res['detector']['weights_sha256'][:12]}" if res["detector"]["weights_sha256"] else ""))  # fmt: skip
    print(f"images {res['n_images']}  truth leaves {res['n_truth']}  detections {res['n_detections']}")
    print(f"AP {res['AP']:.1f}  AP50 {res['AP50']:.1f}  AP75 {res['AP75']:.1f}")
    print(f"recall@0.5 {res['recall50']:.3f}  precision@0.5 {res['precision50']:.3f}  "
          f"{res['seconds_per_image']:.3f} s/image")  # fmt: skip
    return 0
