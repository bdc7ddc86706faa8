"""``leafgrow simulate``: write a simulated greenhouse season (scans + ground truth + manifest.json)."""

from __future__ import annotations

import argparse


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
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from service.synthetic import SimConfig
    from service.synthetic.season import write_season

    base = SimConfig()
    cfg = base.at_resolution(args.width, args.height).replace(
        view=args.view, distance_mm=args.distance, event_rate=args.event_rate, noise=not args.no_noise
    )
    path = write_season(
        args.out, args.plants, args.weeks, seed=args.seed, config=cfg, progress=not args.quiet
    )
    print(f"wrote {args.plants * args.weeks} scans; manifest: {path}")
    return 0
