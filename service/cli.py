"""The ``leafgrow`` command line.

Each sub-command lives in ``service/commands/<name>.py`` and exposes ``add_arguments(parser)`` and
``run(args) -> int``. Those modules keep their top-level imports light (argparse only) and import heavy
libraries (open3d, torch, sqlalchemy, ...) inside ``run``, so ``leafgrow measure`` never pays for torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("service.commands.demo", "simulate a season, upload it to a local service and serve it"),
    "serve": ("service.commands.serve", "run the HTTP API and dashboard"),
    "worker": ("service.commands.worker", "run a Celery worker (needs LEAFGROW_BROKER_URL)"),
    "beat": ("service.commands.beat", "run the Celery beat scheduler (needs LEAFGROW_BROKER_URL)"),
    "migrate": ("service.commands.migrate", "upgrade the database schema to the latest revision"),
    "farms": ("service.commands.farms", "manage farms and API keys"),
    "reprocess": ("service.commands.reprocess", "re-run scans with the current pipeline version"),
    "measure": ("service.commands.measure", "measure the leaves of one scan (no service needed)"),
    "simulate": ("service.commands.simulate", "write a simulated greenhouse season with ground truth"),
    "train-detector": ("service.commands.train_detector", "train the Mask R-CNN leaf detector"),
    "eval-detector": ("service.commands.eval_detector", "COCO AP of a detector on an annotated set"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="leafgrow", description="leafgrow: 3D leaf growth monitoring")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or only == name:
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            p.set_defaults(_module=module_name)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # Only import the chosen command's module (keeps start-up fast and torch-free).
    chosen = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(only=chosen if chosen in COMMANDS else None)
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
