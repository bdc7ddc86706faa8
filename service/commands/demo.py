"""``leafgrow demo``: the main job on the embedded default, end to end, as a grower would run it.

Creates a farm and an API key, simulates a small greenhouse season (with a shrinking leaf), uploads every
scan over HTTP to a running leafgrow service, waits for the in-process workers, prints a summary, and keeps
serving the API and dashboard until Ctrl-C (or exits with ``--no-serve``).
"""

from __future__ import annotations

import argparse
import shutil
import socket
import threading
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--plants", type=int, default=3)
    parser.add_argument("--weeks", type=int, default=5)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--width", type=int, default=960, help="camera width in pixels (full Zivid: 1920)")
    parser.add_argument("--height", type=int, default=600, help="camera height in pixels (full Zivid: 1200)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--data-dir", type=Path, default=Path("var/demo"),
                        help="where the demo's database, scans and simulated files go (wiped first)")
    parser.add_argument("--with-masks", action="store_true",
                        help="upload the simulator's masks instead of running the leaf detector")
    parser.add_argument("--no-serve", action="store_true", help="print the summary and exit")


def _port_free(host: str, port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does: TIME_WAIT is fine
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def run(args: argparse.Namespace) -> int:
    import httpx
    import uvicorn
    from tqdm import tqdm

    from service.api.app import create_app
    from service.config import Settings
    from service.db.migrate import upgrade
    from service.db.session import session_scope
    from service.logging import configure_logging
    from service.synthetic import SimConfig, simulate_season, write_scan
    from service.usecases.farms import create_farm

    if not _port_free(args.host, args.port):
        print(f"error: port {args.port} on {args.host} is in use; pick another with --port")
        return 2
    data_dir = args.data_dir.resolve()
    if data_dir.exists():
        shutil.rmtree(data_dir)
    settings = Settings(data_dir=data_dir, broker_url=None)
    import logging

    configure_logging(settings, level=logging.WARNING)  # keep the demo's output readable
    upgrade(settings.resolved_database_url)
    with session_scope(settings.resolved_database_url) as s:
        farm, key = create_farm(s, "Demo greenhouse")
    print(f"farm {farm.name!r} created; admin API key (shown once):\n  {key.key}\n")

    app = create_app(settings)
    server = uvicorn.Server(uvicorn.Config(app, host=args.host, port=args.port, log_level="warning",
                                           timeout_graceful_shutdown=30))
    thread = threading.Thread(target=server.run, daemon=True, name="uvicorn")
    thread.start()
    base = f"http://{args.host}:{args.port}"
    for _ in range(200):
        if server.started:
            break
        time.sleep(0.05)
    print(f"leafgrow is serving on {base} (API docs: {base}/docs)")
    headers = {"Authorization": f"Bearer {key.key}"}
    sim_dir = data_dir / "simulated"
    # the same field of view at any size; the season's guaranteed shrink goes on a leaflet nothing hides
    # (at the simulator's default, 80 % visible, the demo's leaflet has a stem in front of its base, and
    # the classical masks flag it occluded: no alert to show)
    config = SimConfig(guarantee_shrink_min_visible=0.99).at_resolution(args.width, args.height)
    scan_ids: list[str] = []
    events: dict[tuple[str, str, str, int], dict] = {}  # the simulator's truth, for the summary
    dates: dict[int, str] = {}
    with httpx.Client(base_url=base, headers=headers, timeout=120) as http:
        plants: dict[str, str] = {}
        total = args.plants * args.weeks
        bar = tqdm(total=total, desc="simulate + upload", unit="scan")
        for scan in simulate_season(args.plants, args.weeks, seed=args.seed, config=config):
            code = str(scan.plant_id)
            if code not in plants:
                r = http.post("/api/v1/plants", json={"code": code, "cultivar": "simulated tomato"})
                r.raise_for_status()
                plants[code] = r.json()["id"]
            dates.setdefault(int(scan.week), scan.captured_at.date().isoformat())
            for lf in scan.truth["leaves"]:
                for ev in lf.get("events") or []:
                    what = str(ev.get("leaf_id") or ev.get("compound_id"))
                    start = int(ev.get("start_week", ev.get("week", 0)))
                    events.setdefault((code, str(ev["type"]), what, start), ev)
            files = write_scan(scan, sim_dir)  # paths relative to sim_dir
            out = sim_dir
            kinds = ["cloud", "image"] + (["masks"] if args.with_masks else [])
            handles = {k: open(out / files[k], "rb") for k in kinds}  # noqa: SIM115
            try:
                r = http.post(f"/api/v1/plants/{plants[code]}/scans",
                              files={k: (Path(files[k]).name, fh) for k, fh in handles.items()},
                              data={"captured_at": scan.captured_at.isoformat()})
            finally:
                for fh in handles.values():
                    fh.close()
            if r.status_code not in (200, 202):
                print(f"upload failed: HTTP {r.status_code}: {r.text}")
                return 1
            scan_ids.append(r.json()["id"])
            bar.update(1)
        bar.close()
        _wait(http, scan_ids)
        _summary(http, plants)
        _events(events, dates)
    if args.no_serve:
        server.should_exit = True
        thread.join(timeout=60)
        return 0
    print(f"\nOpen {base}/ in a browser and sign in with the API key above. Ctrl-C to stop.")
    try:
        while thread.is_alive():
            thread.join(timeout=0.5)
    except KeyboardInterrupt:
        server.should_exit = True
        thread.join(timeout=60)
    return 0


def _wait(http: object, scan_ids: list[str]) -> None:
    from tqdm import tqdm

    pending = set(scan_ids)
    bar = tqdm(total=len(scan_ids), desc="processing", unit="scan")
    failed = []
    while pending:
        for sid in sorted(pending):
            body = http.get(f"/api/v1/scans/{sid}").json()  # type: ignore[attr-defined]
            if body["status"] in ("done", "failed"):
                pending.discard(sid)
                bar.update(1)
                if body["status"] == "failed":
                    failed.append((sid, body.get("error")))
            else:
                bar.set_postfix_str(f"{body['stage']} {body['progress']:.0f}%")
        time.sleep(0.2)
    bar.close()
    for sid, err in failed:
        print(f"scan {sid} failed: {err}")


def _summary(http: object, plants: dict[str, str]) -> None:
    print("\nSummary")
    for code, pid in plants.items():
        body = http.get(f"/api/v1/plants/{pid}/growth", params={"metric": "length_mm"}).json()  # type: ignore[attr-defined]
        leaves = body["leaves"]
        heights = [h["height_mm"] for h in body.get("height", []) if h.get("height_mm") is not None]
        h_txt = f"height {heights[0]:.0f} -> {heights[-1]:.0f} mm" if heights else "height n/a"
        rate = body.get("height_weekly_growth_rate_mm")
        rate_txt = f" ({rate:+.0f} mm/week)" if rate is not None else ""
        print(f"  plant {code}: {len(leaves)} leaf tracks, {h_txt}{rate_txt}")
        # the leaves with an alert, then those followed longest, with their first and last length
        followed = sorted(leaves, key=lambda lf: (not lf["alerts"], -len(lf["observations"])))[:5]
        for leaf in followed:
            vals = [(o["captured_at"][:10], o["length_mm"]) for o in leaf["observations"] if o.get("length_mm")]
            if len(vals) >= 2:
                alert = "  <- alert" if leaf["alerts"] else ""
                print(f"    {leaf['name']:>4}: length {vals[0][1]:5.1f} mm ({vals[0][0]}) -> {vals[-1][1]:5.1f} mm"
                      f" ({vals[-1][0]}), {len(vals)} scans{alert}")
    items = http.get("/api/v1/alerts", params={"status": "open"}).json()["items"]  # type: ignore[attr-defined]
    kinds: dict[str, int] = {}
    for al in items:
        kinds[al["kind"]] = kinds.get(al["kind"], 0) + 1
    print(f"\n  open alerts: {len(items)}" + (f" ({', '.join(f'{k}: {n}' for k, n in sorted(kinds.items()))})"
                                            if items else ""))
    names = {pid: code for code, pid in plants.items()}
    for al in [a for a in items if a["kind"] in ("leaf_shrink", "leaf_wilting")][:8]:
        print(f"    [{al['kind']}] plant {names.get(al['plant_id'], '?')}: {al['message']}")


def _events(events: dict[tuple[str, str, str, int], dict], dates: dict[int, str]) -> None:
    """The season's simulated events (shrinks, wilting, pruning): the truth the alerts can be checked
    against (the simulator's leaf ids are not the service's leaf names; the dates match)."""
    if not events:
        return
    print("\n  simulated events (the truth, to compare with the alerts):")
    for (code, kind, what, start), ev in sorted(events.items(), key=lambda kv: (kv[0][3], kv[0][0])):
        on = dates.get(start, f"week {start}")
        if kind == "shrink":
            weeks = int(ev.get("duration_weeks", 1))
            span = f"in the week to {on}" if weeks == 1 else f"over {weeks} weeks from the week to {on}"
            print(f"    {code}: leaflet {what} shrinks {100 * float(ev['fraction']):.0f} % {span}")
        elif kind == "wilt":
            end = dates.get(int(ev.get("end_week", start)), "")
            print(f"    {code}: compound leaf {what} wilts {on}" + (f" to {end}" if end and end != on else ""))
        elif kind == "prune":
            print(f"    {code}: compound leaf {what} pruned before {on}")
