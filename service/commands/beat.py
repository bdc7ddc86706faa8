from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--loglevel", default="INFO")
    parser.add_argument("--schedule", default=None, help="beat schedule file (default in the data dir)")


def run(args: argparse.Namespace) -> int:
    from service.config import get_settings

    settings = get_settings()
    if not settings.broker_url:
        print("error: set LEAFGROW_BROKER_URL to run the beat scheduler")
        return 2
    from workers.app import app

    schedule = args.schedule or str((settings.data_dir / "celerybeat-schedule").resolve())
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    app.start(["beat", f"--loglevel={args.loglevel}", f"--schedule={schedule}"])
    return 0
