from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--no-migrate", action="store_true", help="don't upgrade the schema on start")
    parser.add_argument("--workers", type=int, default=1,
                        help="API processes (needs a Redis broker: LEAFGROW_BROKER_URL; default 1)")


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from service.api.app import create_app
    from service.config import get_settings
    from service.db.migrate import upgrade
    from service.logging import configure_logging

    settings = get_settings()
    configure_logging(settings)
    if args.workers < 1:
        print("leafgrow serve: --workers must be at least 1", file=sys.stderr)
        return 2
    if args.workers > 1 and not settings.broker_url:
        print("leafgrow serve: --workers > 1 needs a Redis broker (LEAFGROW_BROKER_URL) and Celery workers; "
              "the embedded mode runs its tasks inside one API process", file=sys.stderr)
        return 2
    if not args.no_migrate:
        upgrade(settings.resolved_database_url)
    mode = f"Celery broker {settings.broker_url}" if settings.broker_url else "tasks in-process"
    procs = f", {args.workers} API processes" if args.workers > 1 else ""
    print(f"leafgrow serving on http://{args.host}:{args.port} ({mode}{procs}); Ctrl-C to stop", flush=True)
    if args.workers > 1:  # each process builds its app from the same LEAFGROW_* environment
        uvicorn.run("service.api.app:create_app", factory=True, workers=args.workers, host=args.host,
                    port=args.port, log_level="warning", timeout_graceful_shutdown=30)
        return 0
    schedule = None
    if not settings.broker_url:  # no 'leafgrow beat': the overdue check and the digest run here
        from service.usecases.schedule import EmbeddedSchedule

        schedule = EmbeddedSchedule(settings).start()
    try:
        uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="warning",
                    timeout_graceful_shutdown=30)
    finally:
        if schedule is not None:
            schedule.stop()
    return 0
