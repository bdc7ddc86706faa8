"""``leafgrow train-detector``: train the Mask R-CNN R50-FPN leaf detector on a COCO export."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--coco", required=True, help="COCO instance-segmentation JSON (CVAT, Label Studio, simulator)"
    )
    parser.add_argument("--images", required=True, help="directory holding the images named in the COCO file")
    parser.add_argument("--out", required=True, help="checkpoint to write (model.pt)")
    parser.add_argument("--iterations", type=int, default=6000, help="SGD iterations (paper: 6000)")
    parser.add_argument("--batch-size", type=int, default=2, help="images per iteration")
    parser.add_argument("--lr", type=float, default=0.01, help="base learning rate")
    parser.add_argument(
        "--small", action="store_true", help="tiny 128-px configuration for smoke tests on CPU"
    )
    parser.add_argument("--min-size", type=int, default=None, help="override the input short side (px)")
    parser.add_argument("--max-size", type=int, default=None, help="override the input long side (px)")
    parser.add_argument(
        "--backbone-weights", default=None, help="local ImageNet ResNet-50 state dict (optional)"
    )
    parser.add_argument("--resume", action="store_true", help="continue from --out if it exists")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint-every", type=int, default=500)
    parser.add_argument("--device", default=None, help="cpu, cuda, ... (default: cuda when available)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument(
        "--max-minutes",
        type=float,
        default=None,
        help="wall-clock budget: the schedule is re-planned, from the measured speed, to the iterations that fit",
    )
    parser.add_argument(
        "--amp",
        action="store_true",
        help="mixed precision (bfloat16; float16 with a gradient scaler on GPUs without bfloat16)",
    )
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    try:
        import torch

        from service.adapters.maskrcnn import DetectorWeightsError, MaskRCNNConfig, train
    except ImportError as e:
        print(f"error: train-detector needs torch and torchvision: {e}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    config = MaskRCNNConfig.small() if args.small else MaskRCNNConfig()
    if args.min_size:
        config = replace(config, min_size=args.min_size)
    if args.max_size:
        config = replace(config, max_size=args.max_size)
    if args.backbone_weights:
        config = replace(config, backbone_weights=args.backbone_weights)
    try:
        history = train(
            args.coco,
            args.images,
            args.out,
            iterations=args.iterations,
            batch_size=args.batch_size,
            lr=args.lr,
            config=config,
            seed=args.seed,
            resume=args.resume,
            progress=not args.no_progress,
            checkpoint_every=args.checkpoint_every,
            device=args.device,
            max_minutes=args.max_minutes,
            amp=args.amp,
        )
    except (DetectorWeightsError, ValueError, FloatingPointError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if history:
        k = max(1, min(20, len(history) // 5))
        first = sum(history[:k]) / k
        last = sum(history[-k:]) / k
        print(
            f"trained {len(history)} iterations: mean loss {first:.3f} (first {k}) -> {last:.3f} (last {k})"
        )
    print(f"checkpoint: {args.out}")
    return 0
