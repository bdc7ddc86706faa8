from __future__ import annotations

import argparse
from datetime import UTC, datetime


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_mutually_exclusive_group(required=True)
    g.add_argument("--all", action="store_true", help="every scan")
    g.add_argument("--plant", metavar="CODE", help="scans of one plant (by code, all farms)")
    g.add_argument("--since", metavar="DATE", help="scans captured on or after DATE (ISO 8601)")
    parser.add_argument("--wait", action="store_true", help="in-process: run now and show progress")


def run(args: argparse.Namespace) -> int:
    from sqlalchemy import select
    from tqdm import tqdm

    from service.config import get_settings
    from service.db.migrate import upgrade
    from service.db.models import Plant, Scan
    from service.db.session import session_scope
    from service.usecases.jobs import JobBuffer
    from service.usecases.process_scan import mark_for_reprocess
    from service.usecases.tasks import TASKS, get_dispatcher

    settings = get_settings()
    upgrade(settings.resolved_database_url)
    jobs = JobBuffer()
    with session_scope(settings.resolved_database_url) as s:
        q = select(Scan).order_by(Scan.captured_at)
        if args.plant:
            q = q.join(Plant, Plant.id == Scan.plant_id).where(Plant.code == args.plant)
        if args.since:
            try:
                since = datetime.fromisoformat(args.since.replace("Z", "+00:00"))
            except ValueError:
                print(f"error: --since: not an ISO 8601 date: {args.since!r}")
                return 2
            since = since if since.tzinfo else since.replace(tzinfo=UTC)
            q = q.where(Scan.captured_at >= since)
        ids = []
        for scan in s.scalars(q):
            mark_for_reprocess(scan)
            ids.append(scan.id)
            jobs.add("scans.process", scan.id, True)
    if not settings.broker_url:
        # No broker: run them here, in order, with a progress bar.
        for scan_id in tqdm(ids, desc="reprocessing", unit="scan"):
            TASKS["scans.process"](scan_id, True, settings=settings)
    else:
        jobs.flush(get_dispatcher(settings))
    print(f"{len(ids)} scan(s) {'reprocessed' if not settings.broker_url else 'queued for reprocessing'}")
    return 0
