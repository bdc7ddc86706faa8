"""``leafgrow simulate``: write a simulated greenhouse season (scans + ground truth + manifest.json).

``--unorganized`` adds per scan ``cloud_labelled.ply`` (the camera's points with their true leaf labels,
``int label`` vertex property), ``cloud_labelled_voxel4.ply`` (4 mm voxel centres, majority label) and
``truth_unorganized.json``; ``--maize N`` writes N maize-like plants as ``maize/plant_<i>.ply`` +
``maize/plant_<i>_truth.json`` (see :mod:`service.synthetic.maize`).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--plants", type=int, default=4, help="number of plants (default 4)")
    parser.add_argument("--weeks", type=int, default=6, help="number of weekly scans per plant (default 6)")
    parser.add_argument("--seed", type=int, default=7, help="random seed; the same seed gives the same bytes")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--width", type=int, default=1920, help="image width in px (fx scales with it)")
    parser.add_argument("--height", type=int, default=1200, help="image height in px (fy scales with it)")
    parser.add_argument("--view", choices=["oblique", "top"], default="oblique", help="camera view")
    parser.add_argument("--distance", type=float, default=450.0, help="camera distance to the plant, mm")
    parser.add_argument("--event-rate", type=float, default=1.0, help="multiplier of shrink/wilt/prune rates")
    parser.add_argument(
        "--no-noise", action="store_true", help="ideal sensor: no noise, dropouts or flying pixels"
    )
    parser.add_argument(
        "--unorganized",
        action="store_true",
        help="also write labelled unorganized clouds per scan (cloud_labelled.ply, "
        "cloud_labelled_voxel4.ply, truth_unorganized.json)",
    )
    parser.add_argument(
        "--maize", type=int, default=0, metavar="N", help="also write N maize-like plants under maize/"
    )
    parser.add_argument("--maize-leaves", type=int, default=8, help="leaves per maize plant (default 8)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from service.synthetic import SimConfig
    from service.synthetic.season import write_season

    base = SimConfig()
    cfg = base.at_resolution(args.width, args.height).replace(
        view=args.view, distance_mm=args.distance, event_rate=args.event_rate, noise=not args.no_noise
    )
    path = write_season(
        args.out,
        args.plants,
        args.weeks,
        seed=args.seed,
        config=cfg,
        progress=not args.quiet,
        unorganized=args.unorganized,
    )
    print(f"wrote {args.plants * args.weeks} scans; manifest: {path}")
    if args.maize > 0:
        files = write_maize(args.out, args.maize, args.maize_leaves, seed=args.seed)
        print(f"wrote {args.maize} maize plants under {Path(args.out) / 'maize'} ({len(files)} files)")
    return 0


def maize_seed(seed: int, index: int) -> int:
    """Seed of maize plant ``index`` of a run with ``--seed seed``: a pure function of both."""
    return (seed * 1_000_003 + index * 7_919 + 424_242) % (2**31)


def write_maize(out: str | Path, n_plants: int, n_leaves: int, *, seed: int) -> list[Path]:
    """Write ``maize/plant_<i>.ply`` (x y z float mm, red green blue, int label; 0 = stem) and
    ``maize/plant_<i>_truth.json`` (label -> truth) for i in 0..n_plants-1; deterministic bytes."""
    import json

    from service.synthetic.maize import maize_plant, plant_rgb
    from service.synthetic.unorganized import write_labelled_ply

    d = Path(out) / "maize"
    d.mkdir(parents=True, exist_ok=True)
    spacing, noise = 2.0, 0.3
    written = []
    for i in range(n_plants):
        s = maize_seed(seed, i)
        xyz, labels, truth = maize_plant(s, n_leaves, spacing_mm=spacing, noise_mm=noise)
        ply = d / f"plant_{i}.ply"
        write_labelled_ply(ply, xyz, labels, plant_rgb(labels, seed=s))
        doc = {
            "seed": s,
            "frame": "z up, stem axis = z axis, soil at z = 0, mm",
            "spacing_mm": spacing,
            "noise_mm": noise,
            "n_points": len(xyz),
            "n_stem_points": int((labels == 0).sum()),
            "cloud": ply.name,
            "labels": {str(k): v for k, v in truth.items()},
        }
        tj = d / f"plant_{i}_truth.json"
        tj.write_text(json.dumps(doc, indent=1, sort_keys=True, allow_nan=False) + "\n")
        written += [ply, tj]
    return written
