"""Scans per minute with 1 and 2 Celery worker processes on full-size (1920x1200) simulator scans.

Starts the service as deployed: a `leafgrow serve` subprocess with a Redis broker and a PostgreSQL database
(fresh database per configuration), N `leafgrow worker --concurrency 1` processes, uploads every scan over
HTTP (cloud + image [+ masks] + camera), waits until all are done and reads the scan rows back:

- throughput: scans / (last finished_at - first created_at), the window from the first accepted upload
  to the last finished scan (uploads are interleaved with processing, as from robots);
- the scaling ratio of 2 workers against 1 (ideal 2.0 with two free cores);
- where the time goes: mean seconds per pipeline stage (the rows' stage_seconds), plus queue wait.

Needs LEAFGROW_TEST_POSTGRES_URL and LEAFGROW_TEST_REDIS_URL (`eval "$(bash scripts/services.sh)"`) or
--pg-url / --redis-url. The machine's load average is printed next to the figures: shared cores make them
noisy, rerun before trusting a small difference.

    .venv/bin/python bench/throughput.py --quick          # 4 scans per configuration
    .venv/bin/python bench/throughput.py                  # 12 scans per configuration
    .venv/bin/python bench/throughput.py --masks          # upload ground-truth masks (no detection)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
BIN = Path(sys.executable).parent


# scans ----------------------------------------------------------------------------------------------------------
def make_scans(
    out: Path, n_plants: int, n_weeks: int, width: int, height: int, seed: int
) -> list[dict[str, Any]]:
    """[{code, captured_at, files: {kind: path}}]; cached in ``out`` (same arguments -> same files)."""
    key = out / f"sim_{n_plants}x{n_weeks}_{width}x{height}_s{seed}"
    manifest = key / "manifest.json"
    if not manifest.exists():
        try:
            from service.synthetic import SimConfig, write_season
        except ImportError:
            return _fallback_scans(key, n_plants * n_weeks, width, height)
        if key.exists():
            shutil.rmtree(key)
        cfg = SimConfig()
        if (width, height) != (cfg.width, cfg.height):
            cfg = cfg.at_resolution(width, height)
        t0 = time.perf_counter()
        write_season(key, n_plants, n_weeks, seed=seed, config=cfg, progress=False)
        print(
            f"simulated {n_plants * n_weeks} scans {width}x{height} in {time.perf_counter() - t0:.1f}s -> {key}"
        )
    m = json.loads(manifest.read_text())
    return [
        {
            "code": s["plant_code"],
            "captured_at": s["captured_at"],
            "files": {k: key / s["files"][k] for k in ("cloud", "image", "masks", "camera")},
        }
        for s in m["scans"]
    ]


def _fallback_scans(out: Path, n: int, width: int, height: int) -> list[dict[str, Any]]:
    """Without the simulator: flat ellipses on soil (like tests/scanfiles.py) at full resolution."""
    import numpy as np
    from PIL import Image

    from service.adapters.ply import write_ply

    scans = []
    for i in range(n):
        d = out / f"scan{i:02d}"
        d.mkdir(parents=True, exist_ok=True)
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
        z = np.full((height, width), 450.0)
        labels = np.zeros((height, width), np.uint16)
        rgb = np.empty((height, width, 3), np.uint8)
        rgb[...] = (110, 80, 50)
        for k in range(1, 7):
            cx, cy = width * (k % 3 + 1) / 4, height * (k // 3 + 1) / 3
            inside = ((xx - cx) / (width / 10)) ** 2 + ((yy - cy) / (height / 12)) ** 2 <= 1
            labels[inside], z[inside], rgb[inside] = k, 400.0 + k, (40, 160, 40)
        pitch = 0.25
        xyz = np.stack([(xx - width / 2) * pitch, (yy - height / 2) * pitch, z], -1).astype(np.float32)
        write_ply(
            d / "cloud.ply",
            xyz.reshape(-1, 3),
            rgb.reshape(-1, 3),
            comments=(f"width {width}", f"height {height}"),
        )
        Image.fromarray(rgb).save(d / "image.png")
        Image.fromarray(labels).save(d / "masks.png")
        (d / "camera.json").write_text(
            json.dumps(
                {
                    "fx": 1700.0,
                    "fy": 1700.0,
                    "cx": width / 2,
                    "cy": height / 2,
                    "width": width,
                    "height": height,
                }
            )
        )
        scans.append(
            {
                "code": f"P{i % 4:02d}",
                "captured_at": f"2026-03-{2 + i // 4:02d}T08:00:00Z",
                "files": {
                    k: d / f"{k}.{'ply' if k == 'cloud' else 'json' if k == 'camera' else 'png'}"
                    for k in ("cloud", "image", "masks", "camera")
                },
            }
        )
    print(f"(service.synthetic not available: {n} fallback scans)")
    return scans


# processes ------------------------------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Stack:
    """serve + N workers on a fresh PostgreSQL database and a flushed Redis database."""

    def __init__(self, pg_url: str, redis_url: str, work: Path, n_workers: int) -> None:
        import redis
        from sqlalchemy import create_engine, text
        from sqlalchemy.engine import make_url

        self.pg_admin = pg_url
        self.db_name = f"lg_bench_{uuid.uuid4().hex[:8]}"
        admin = create_engine(pg_url, isolation_level="AUTOCOMMIT")
        with admin.connect() as c:
            c.execute(text(f'CREATE DATABASE "{self.db_name}"'))
        admin.dispose()
        self.db_url = make_url(pg_url).set(database=self.db_name).render_as_string(hide_password=False)
        redis.Redis.from_url(redis_url).flushdb()
        self.work = work
        work.mkdir(parents=True, exist_ok=True)
        self.env = {
            k: v
            for k, v in os.environ.items()
            if not k.startswith("LEAFGROW_") or k.startswith("LEAFGROW_TEST")
        }
        self.env.update(
            LEAFGROW_DATABASE_URL=self.db_url,
            LEAFGROW_BROKER_URL=redis_url,
            LEAFGROW_STORAGE_DIR=str(work / "scans"),
            LEAFGROW_DATA_DIR=str(work / "data"),
            LEAFGROW_UPLOAD_RATE_PER_MINUTE="100000",
            LEAFGROW_MAX_UPLOAD_MB="500",
            PYTHONUNBUFFERED="1",
        )
        self.procs: list[subprocess.Popen[bytes]] = []
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        out = subprocess.run(
            [str(BIN / "leafgrow"), "farms", "create", "bench"],
            env=self.env,
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        )
        self.key = out.stdout.strip().splitlines()[-1]
        self._start([str(BIN / "leafgrow"), "serve", "--port", str(self.port), "--no-migrate"], "serve")
        for i in range(n_workers):
            self._start(
                [
                    str(BIN / "leafgrow"),
                    "worker",
                    "--concurrency=1",
                    f"--hostname=bench{i}@%h",
                    "--loglevel=WARNING",
                ],
                f"worker{i}",
            )
        self._wait_http()

    def _start(self, argv: list[str], name: str) -> None:
        log = open(self.work / f"{name}.log", "ab")  # noqa: SIM115
        self.procs.append(
            subprocess.Popen(
                argv, env=self.env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )
        )

    def _wait_http(self) -> None:
        import httpx

        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.base}/healthz", timeout=2).status_code < 500:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"leafgrow serve did not answer; see {self.work / 'serve.log'}")

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        from sqlalchemy import create_engine, text

        from service.db.session import dispose_engines

        dispose_engines()
        admin = create_engine(self.pg_admin, isolation_level="AUTOCOMMIT")
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{self.db_name}" WITH (FORCE)'))
        admin.dispose()


def _rows(db_url: str, ids: list[str]) -> list[dict[str, Any]]:
    """The scan rows, timestamps as epoch seconds (started_at is not in the API)."""
    from sqlalchemy import select

    from service.db.models import Scan
    from service.db.session import session_scope

    with session_scope(db_url) as s:
        scans = list(s.scalars(select(Scan).where(Scan.id.in_(ids))))
        return [
            {
                "status": x.status,
                "error": x.error,
                "attempts": x.attempts,
                "leaf_count": x.leaf_count,
                "stage_seconds": x.stage_seconds,
                "created_at": x.created_at.timestamp(),
                "started_at": (x.started_at or x.created_at).timestamp(),
                "finished_at": (x.finished_at or x.updated_at).timestamp(),
            }
            for x in scans
        ]


# the run --------------------------------------------------------------------------------------------------------
def run_config(
    scans: list[dict[str, Any]], n_workers: int, args: argparse.Namespace, work: Path
) -> dict[str, Any]:
    import httpx

    stack = Stack(args.pg_url, args.redis_url, work / f"w{n_workers}", n_workers)
    try:
        h = {"Authorization": f"Bearer {stack.key}"}
        kinds = ("cloud", "image", "masks", "camera") if args.masks else ("cloud", "image", "camera")
        time.sleep(args.settle_s)  # let the workers finish starting (their start-up is not throughput)
        ids = []
        t0 = time.monotonic()
        with httpx.Client(base_url=stack.base, headers=h, timeout=120) as c:
            for s in scans:
                files = {k: (s["files"][k].name, s["files"][k].read_bytes()) for k in kinds}
                r = c.post(
                    "/api/v1/scans",
                    files=files,
                    data={"captured_at": s["captured_at"], "plant_code": s["code"]},
                )
                r.raise_for_status()
                ids.append(r.json()["id"])
            upload_s = time.monotonic() - t0
            pending = set(ids)
            deadline = time.monotonic() + args.timeout_s
            while pending and time.monotonic() < deadline:
                for sid in list(pending):
                    if c.get(f"/api/v1/scans/{sid}").json()["status"] in ("done", "failed"):
                        pending.discard(sid)
                time.sleep(0.25)
            wall_s = time.monotonic() - t0
            if pending:
                raise RuntimeError(f"{len(pending)} scans not finished after {args.timeout_s}s")
        rows = _rows(stack.db_url, ids)
    finally:
        stack.close()
    failed = [r for r in rows if r["status"] != "done"]
    busy_s = max(r["finished_at"] for r in rows) - min(r["created_at"] for r in rows)
    processing = [r["finished_at"] - r["started_at"] for r in rows]
    in_stages = [sum((r["stage_seconds"] or {}).values()) for r in rows]
    stages: dict[str, list[float]] = {}
    for r in rows:
        for k, v in (r.get("stage_seconds") or {}).items():
            stages.setdefault(k, []).append(float(v))
    return {
        "workers": n_workers,
        "scans": len(rows),
        "failed": len(failed),
        "failed_errors": sorted({(r.get("error") or "")[:120] for r in failed}),
        "upload_s": upload_s,
        "wall_s": wall_s,
        "busy_s": busy_s,
        "scans_per_min": 60.0 * len(rows) / busy_s,
        "wall_scans_per_min": 60.0 * len(rows) / wall_s,
        "stage_mean_s": {k: sum(v) / len(v) for k, v in stages.items()},
        "processing_mean_s": sum(processing) / len(rows),
        "outside_stages_mean_s": (sum(processing) - sum(in_stages)) / len(rows),
        "queue_wait_mean_s": sum(r["started_at"] - r["created_at"] for r in rows) / len(rows),
        "attempts": sorted({r["attempts"] for r in rows}),
        "leaf_count_mean": sum(r["leaf_count"] or 0 for r in rows) / len(rows),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 plants x 2 weeks (4 scans) per configuration")
    ap.add_argument("--plants", type=int, default=3)
    ap.add_argument("--weeks", type=int, default=4)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1200)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker process counts")
    ap.add_argument("--masks", action="store_true", help="upload the ground-truth masks (skips detection)")
    ap.add_argument(
        "--cache", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "leafgrow-bench-scans"
    )
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a fresh temp folder)")
    ap.add_argument("--settle-s", type=float, default=5.0, help="wait after start-up before uploading")
    ap.add_argument("--timeout-s", type=float, default=1800.0)
    ap.add_argument("--pg-url", default=os.environ.get("LEAFGROW_TEST_POSTGRES_URL"))
    ap.add_argument("--redis-url", default=os.environ.get("LEAFGROW_TEST_REDIS_URL"))
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args(argv)
    if not args.pg_url or not args.redis_url:
        print('error: needs PostgreSQL and Redis: eval "$(bash scripts/services.sh)" or --pg-url/--redis-url')
        return 2
    if args.redis_url.rstrip("/").split("/")[-1].isdigit():
        args.redis_url = args.redis_url.rsplit("/", 1)[0] + "/14"  # a database of its own (flushed)
    if args.quick:
        args.plants, args.weeks = 2, 2
    import tempfile

    work = args.work or Path(tempfile.mkdtemp(prefix="leafgrow-bench-"))
    scans = make_scans(args.cache, args.plants, args.weeks, args.width, args.height, args.seed)
    mb = (
        sum(p.stat().st_size for s in scans for k, p in s["files"].items() if args.masks or k != "masks")
        / 1e6
    )
    print(
        f"{len(scans)} scans {args.width}x{args.height}, {mb / len(scans):.1f} MB uploaded per scan; "
        f"{'masks uploaded' if args.masks else 'leaves detected by the worker'}; "
        f"{os.cpu_count()} CPUs, load average before {os.getloadavg()[0]:.2f}"
    )
    results = []
    for n in [int(x) for x in args.workers.split(",")]:
        res = run_config(scans, n, args, work)
        res["load_after"] = os.getloadavg()[0]
        results.append(res)
        st = ", ".join(f"{k} {v:.2f}" for k, v in sorted(res["stage_mean_s"].items(), key=lambda kv: -kv[1]))
        print(
            f"{n} worker(s): {res['scans_per_min']:.2f} scans/min over the busy window {res['busy_s']:.1f}s "
            f"(wall {res['wall_scans_per_min']:.2f}/min incl. upload {res['upload_s']:.1f}s); "
            f"{res['failed']} failed; load {res['load_after']:.2f}"
        )
        print(
            f"    mean s/scan: processing {res['processing_mean_s']:.2f} (stages: {st}; outside the stages "
            f"{res['outside_stages_mean_s']:.2f}); queue wait {res['queue_wait_mean_s']:.2f}; "
            f"{res['leaf_count_mean']:.1f} leaves/scan; attempts {res['attempts']}"
        )
        if res["failed_errors"]:
            print(f"    errors: {res['failed_errors']}")
    if len(results) >= 2:
        base = results[0]["scans_per_min"]
        for r in results[1:]:
            ratio = r["scans_per_min"] / base
            print(
                f"scaling {r['workers']} vs {results[0]['workers']} worker(s): x{ratio:.2f} "
                f"(ideal x{r['workers'] / results[0]['workers']:.1f}; {os.cpu_count()} shared cores)"
            )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    shutil.rmtree(work, ignore_errors=True) if args.work is None else None
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
