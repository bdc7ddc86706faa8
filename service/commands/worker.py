from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--queues", default="scans,webhooks", help="comma-separated (scans, webhooks, gpu)")
    parser.add_argument("--concurrency", type=int, default=1, help="prefork processes")
    parser.add_argument("--loglevel", default="INFO")
    parser.add_argument("--hostname", default=None)


def run(args: argparse.Namespace) -> int:
    from service.config import get_settings

    if not get_settings().broker_url:
        print("error: set LEAFGROW_BROKER_URL (e.g. redis://localhost:6379/0) to run Celery workers;"
              " without a broker `leafgrow serve` runs tasks in-process")
        return 2
    from workers.app import app

    argv = ["worker", f"--queues={args.queues}", f"--concurrency={args.concurrency}", f"--loglevel={args.loglevel}",
            "--pool=prefork", "--without-gossip", "--without-mingle"]
    if args.hostname:
        argv.append(f"--hostname={args.hostname}")
    app.worker_main(argv)
    return 0
