from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="farms_command", metavar="ACTION", required=True)
    c = sub.add_parser("create", help="create a farm; prints its admin API key on the last line")
    c.add_argument("name")
    c.add_argument("--no-auto-plants", action="store_true", help="uploads may not create plants by code")
    k = sub.add_parser("add-key", help="issue another API key for a farm (prints it on the last line)")
    k.add_argument("farm_id")
    k.add_argument("--scopes", default="read", help="comma-separated: admin, upload, read (default read)")
    k.add_argument("--name", default="")
    sub.add_parser("list", help="list farms")


def run(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    from service.config import get_settings
    from service.db.migrate import upgrade
    from service.db.models import Farm
    from service.db.session import session_scope
    from service.usecases.farms import create_farm, issue_key

    settings = get_settings()
    url = settings.resolved_database_url
    upgrade(url)
    with session_scope(url) as s:
        if args.farms_command == "create":
            try:
                farm, key = create_farm(s, args.name, auto_create_plants=not args.no_auto_plants)
            except ValueError as exc:
                print(f"error: {exc}")
                return 2
            print(f"farm {farm.id} {farm.name!r} created; its admin API key (shown once):")
            print(key.key)
        elif args.farms_command == "add-key":
            farm = s.get(Farm, args.farm_id)
            if farm is None:
                print(f"error: no farm {args.farm_id}")
                return 2
            try:
                key = issue_key(s, farm, name=args.name, scopes=args.scopes)
            except ValueError as exc:
                print(f"error: {exc}")
                return 2
            print(f"key {key.key_id} with scopes {','.join(key.scopes)} (shown once):")
            print(key.key)
        else:
            for farm in s.scalars(select(Farm).order_by(Farm.created_at)):
                print(f"{farm.id}  {farm.name}")
    return 0
