from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--no-migrate", action="store_true", help="don't upgrade the schema on start")


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from service.api.app import create_app
    from service.config import get_settings
    from service.db.migrate import upgrade
    from service.logging import configure_logging

    settings = get_settings()
    configure_logging(settings)
    if not args.no_migrate:
        upgrade(settings.resolved_database_url)
    mode = f"Celery broker {settings.broker_url}" if settings.broker_url else "tasks in-process"
    print(f"leafgrow serving on http://{args.host}:{args.port} ({mode}); Ctrl-C to stop", flush=True)
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="warning",
                timeout_graceful_shutdown=30)
    return 0
