"""Scale benchmark on PostgreSQL: a season of a large greenhouse, read latency under load, upload memory.

1. Fill a fresh database (migrated with ``service.db.migrate.upgrade``) directly with COPY, not through
   the pipeline: ``--plants`` plants x ``--leaves`` leaves x ``--weeks`` weekly scans (default 10 000 x
   30 x 4 = 1 200 000 leaf observations), plus the plant observations, scans, leaf tracks and an alert on
   ~2 % of the leaves; then ANALYZE.
2. Start ``leafgrow serve`` as a subprocess on loopback (LEAFGROW_DATABASE_URL = that database) and load
   it from this process with each of ``--clients`` (default 1, 2, 4) concurrent httpx clients (bounded by
   ``--requests`` and ``--seconds``): ``GET /api/v1/plants/{id}/growth`` for random plants (mostly cold:
   no cached growth model), the same for 50 plants whose models are cached (as after the pipeline
   wrote them; each is read once first), and ``GET /api/v1/alerts?plant_id=``. Prints p50 / p95 / p99,
   throughput, the server's CPU time per request and the load average (the machine is shared); target
   p95 <= 50 ms for one plant's growth curve. EXPLAIN ANALYZE of the queries behind both routes is
   printed for one plant (with the index each one uses).
3. Upload a ``--upload-mb`` MB organized PLY (default 60) ``--uploads`` times and report the server's
   RSS before, peak during and after each upload (psutil, sampled every 10 ms); target growth < 20 MB.
   With a Redis at ``--redis`` the server queues jobs to Celery (no worker), so the upload is measured
   alone; without one, tasks run in-process and the pipeline's memory is in the numbers (said so).

    eval "$(bash scripts/services.sh)"
    .venv/bin/python bench/scale.py --quick            # 200 plants, 15 s of load, a 20 MB upload
    .venv/bin/python bench/scale.py                    # the full season (takes minutes to fill)
    .venv/bin/python bench/scale.py --keep --no-upload # fill once, keep the database, then on the same data:
    .venv/bin/python bench/scale.py --no-upload --database-url URL --server-src /tmp/old  # older code
    .venv/bin/python bench/scale.py --no-upload --database-url URL --uvicorn-workers 2    # what-if

``--server-src`` serves the ``service`` package of another checkout (``git archive <commit> service |
tar -x -C /tmp/old``), for before/after figures on the same data and machine; ``--database-url`` drops the
cached growth models first, so cold reads are cold again.

The admin URL comes from ``--admin-url`` or LEAFGROW_TEST_POSTGRES_URL; the database is dropped at the end
unless ``--keep``.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SEASON_START = datetime(2026, 3, 2, 8, 0, tzinfo=UTC)


# --- fill ---------------------------------------------------------------------------------------------


def _ids(prefix: str, n: int, start: int = 0) -> np.ndarray:
    """32-character ids, unique per table: prefix + zero-padded counter."""
    width = 32 - len(prefix)
    return np.array([f"{prefix}{i:0{width}d}" for i in range(start, start + n)], dtype=object)


def _ts(dt: datetime) -> str:
    return dt.isoformat()


def _copy(
    conn: Any, table: str, columns: list[str], rows: Iterator[list[Any]] | Any, chunk: int = 100_000
) -> int:
    """COPY rows (a pandas DataFrame or an iterable of lists) into ``table``; None -> NULL."""
    import pandas as pd

    cols = ", ".join(columns)
    n = 0
    with conn.cursor() as cur, cur.copy(f"COPY {table} ({cols}) FROM STDIN") as cp:
        if isinstance(rows, pd.DataFrame):
            for i in range(0, len(rows), chunk):
                buf = io.StringIO()
                rows.iloc[i : i + chunk].to_csv(
                    buf,
                    sep="\t",
                    header=False,
                    index=False,
                    na_rep="\\N",
                    quoting=csv.QUOTE_NONE,
                    quotechar="\x07",
                )  # COPY text: no quoting
                cp.write(buf.getvalue())
            n = len(rows)
        else:
            for r in rows:
                cp.write_row(r)
                n += 1
    return n


def fill(url: str, plants: int, leaves: int, weeks: int, *, seed: int = 0) -> dict[str, Any]:
    """Fill a migrated, empty database. Returns ids to query and the API key."""
    import pandas as pd
    import psycopg
    from sqlalchemy.engine import make_url

    from service.db.session import dispose_engines, session_scope
    from service.usecases.farms import create_farm

    rng = np.random.default_rng(seed)
    with session_scope(url) as s:
        farm, key = create_farm(s, "Scale greenhouse")
        farm_id = farm.id
    dispose_engines()
    u = make_url(url)
    dsn = f"host={u.host} port={u.port} dbname={u.database} user={u.username}" + (
        f" password={u.password}" if u.password else ""
    )
    t0 = time.perf_counter()
    counts: dict[str, int] = {}
    now = _ts(datetime.now(UTC))
    with psycopg.connect(dsn) as conn:
        plant_ids = _ids("p", plants)
        counts["plants"] = _copy(conn, "plants", ["id", "farm_id", "code", "cultivar", "location", "planted_at",
                                                  "created_at", "next_leaf_number"], pd.DataFrame({
            "id": plant_ids, "farm_id": farm_id, "code": [f"R{i // 100:03d}-{i % 100:02d}" for i in range(plants)],
            "cultivar": "Moneymaker", "location": [f"row {i // 100}" for i in range(plants)],
            "planted_at": _ts(SEASON_START - timedelta(days=14)), "created_at": now,
            "next_leaf_number": leaves + 1}))  # fmt: skip
        # scans: one per plant and week
        n_scans = plants * weeks
        scan_ids = _ids("s", n_scans)
        scan_plant = np.repeat(plant_ids, weeks)
        scan_week = np.tile(np.arange(weeks), plants)
        scan_at = np.array([_ts(SEASON_START + timedelta(days=7 * int(w), minutes=int(i % 600)))
                            for i, w in enumerate(scan_week)], dtype=object)  # fmt: skip
        counts["scans"] = _copy(conn, "scans", ["id", "farm_id", "plant_id", "captured_at", "status", "stage",
                                                "progress", "attempts", "content_sha256", "units", "pipeline_version",
                                                "method", "leaf_count", "plant_height_mm", "stage_seconds",
                                                "created_at", "updated_at", "finished_at"], pd.DataFrame({
            "id": scan_ids, "farm_id": farm_id, "plant_id": scan_plant, "captured_at": scan_at, "status": "done",
            "stage": "done", "progress": 100.0, "attempts": 1,
            "content_sha256": [uuid.UUID(int=i).hex * 2 for i in range(n_scans)], "units": "mm",
            "pipeline_version": "scale", "method": "leafgrow", "leaf_count": leaves,
            "plant_height_mm": 300.0 + 40.0 * scan_week + rng.normal(0, 5, n_scans),
            "stage_seconds": '{"total": 4.2}', "created_at": scan_at, "updated_at": scan_at,
            "finished_at": scan_at}))  # fmt: skip
        counts["plant_observations"] = _copy(conn, "plant_observations", ["id", "farm_id", "plant_id", "scan_id",
                                                                          "captured_at", "height_mm", "leaf_count",
                                                                          "pipeline_version"], pd.DataFrame({
            "id": _ids("h", n_scans), "farm_id": farm_id, "plant_id": scan_plant, "scan_id": scan_ids,
            "captured_at": scan_at, "height_mm": 300.0 + 40.0 * scan_week, "leaf_count": leaves,
            "pipeline_version": "scale"}))  # fmt: skip
        # leaf tracks
        n_leaves = plants * leaves
        leaf_ids = _ids("l", n_leaves)
        leaf_plant = np.repeat(plant_ids, leaves)
        counts["leaves"] = _copy(conn, "leaves", ["id", "farm_id", "plant_id", "number", "status",
                                                  "first_seen_at", "last_seen_at", "last_seen_scan_index",
                                                  "centroid_mm", "length_mm", "width_mm", "created_at"], pd.DataFrame({
            "id": leaf_ids, "farm_id": farm_id, "plant_id": leaf_plant, "number": np.tile(np.arange(1, leaves + 1),
                                                                                          plants),
            "status": "active", "first_seen_at": _ts(SEASON_START), "last_seen_at": _ts(SEASON_START +
                                                                                        timedelta(days=7 * (weeks - 1))),
            "last_seen_scan_index": weeks - 1, "centroid_mm": "[0.0, 0.0, 400.0]", "length_mm": 80.0,
            "width_mm": 40.0, "created_at": now}))  # fmt: skip
        # observations: every leaf in every scan, a logistic-ish growth with noise
        per_plant = leaves * weeks
        week = np.tile(np.repeat(np.arange(weeks), leaves), plants)
        leaf_idx = np.repeat(np.arange(plants), per_plant) * leaves + np.tile(
            np.arange(leaves), plants * weeks
        )
        scan_idx = np.repeat(np.arange(plants), per_plant) * weeks + week
        n_obs = plants * per_plant
        counts["leaf_observations"] = 0
        step = 200_000
        for i in range(0, n_obs, step):
            sl = slice(i, min(i + step, n_obs))
            m = sl.stop - sl.start
            k = 120.0 / (1.0 + np.exp(-(week[sl] - 1.5))) + rng.normal(0, 1.5, m)
            df = pd.DataFrame({
                "id": _ids("o", m, i), "farm_id": farm_id, "plant_id": leaf_plant[leaf_idx[sl]],
                "scan_id": scan_ids[scan_idx[sl]], "leaf_id": leaf_ids[leaf_idx[sl]], "captured_at": scan_at[scan_idx[sl]],
                "label": leaf_idx[sl] % leaves + 1, "length_mm": np.round(k, 2), "width_mm": np.round(k * 0.55, 2),
                "surface_length_mm": np.round(k * 1.05, 2), "area_mm2": np.round(k * k * 0.4, 1),
                "projected_area_mm2": np.round(k * k * 0.35, 1), "length_sigma_mm": 1.2, "width_sigma_mm": 0.9,
                "centroid_mm": "[10.0, -5.0, 400.0]", "normal": "[0.0, 0.0, 1.0]", "n_points": 2500,
                "inlier_ratio": 0.93, "rms_mm": 0.8, "flags": "[]", "match_confidence": 0.9, "method": "leafgrow",
                "pipeline_version": "scale", "created_at": now,
            })  # fmt: skip
            counts["leaf_observations"] += _copy(conn, "leaf_observations", list(df.columns), df)
            conn.commit()
        # alerts on ~2 % of the leaves (last week's scan)
        pick = rng.choice(n_leaves, size=max(1, n_leaves // 50), replace=False)
        alert_scan = scan_ids[(pick // leaves) * weeks + weeks - 1]
        counts["alerts"] = _copy(conn, "alerts", ["id", "farm_id", "plant_id", "leaf_id", "scan_id", "kind",
                                                  "dedupe_key", "status", "message", "evidence", "created_at"],
                                 pd.DataFrame({
            "id": _ids("a", len(pick)), "farm_id": farm_id, "plant_id": leaf_plant[pick], "leaf_id": leaf_ids[pick],
            "scan_id": alert_scan, "kind": "leaf_shrink", "dedupe_key": [f"leaf_shrink:{x}" for x in leaf_ids[pick]],
            "status": rng.choice(["open", "acknowledged", "resolved"], size=len(pick)), "message": "leaf shrank",
            "evidence": '{"drop": 0.15}', "created_at": scan_at[(pick // leaves) * weeks + weeks - 1]}))  # fmt: skip
        conn.commit()
        conn.autocommit = True
        conn.execute("ANALYZE")
    return {"farm_id": farm_id, "key": key.key, "plant_ids": list(plant_ids), "alert_plants": sorted(
        set(leaf_plant[pick])), "counts": counts, "fill_s": time.perf_counter() - t0}  # fmt: skip


def reuse(url: str) -> dict[str, Any]:
    """A database filled by an earlier run (``--keep``): a new API key, its plants and the plants with leaf
    alerts; every cached growth model is dropped, so cold reads are cold again."""
    from sqlalchemy import create_engine, select, text

    from service.db.models import Farm
    from service.db.session import dispose_engines, session_scope
    from service.usecases.farms import issue_key

    with session_scope(url) as s:
        farm = s.scalars(select(Farm).where(Farm.name == "Scale greenhouse")).one()
        farm_id, key = farm.id, issue_key(s, farm, name="scale benchmark", scopes="admin").key
    dispose_engines()
    eng = create_engine(url)
    with eng.begin() as c:
        c.execute(text("UPDATE leaves SET models = NULL WHERE models IS NOT NULL"))
        plants = [r[0] for r in c.execute(text("SELECT id FROM plants ORDER BY id"))]
        alert_plants = [r[0] for r in c.execute(text(
            "SELECT DISTINCT plant_id FROM alerts WHERE leaf_id IS NOT NULL ORDER BY plant_id"))]  # fmt: skip
        counts = {t: int(c.execute(text(f"SELECT count(*) FROM {t}")).scalar_one())
                  for t in ("plants", "leaves", "leaf_observations", "alerts")}  # fmt: skip
    with eng.connect().execution_options(isolation_level="AUTOCOMMIT") as c:
        c.execute(text("VACUUM ANALYZE leaves"))
    eng.dispose()
    return {"farm_id": farm_id, "key": key, "plant_ids": plants, "alert_plants": alert_plants, "counts": counts,
            "fill_s": 0.0}  # fmt: skip


def explain(url: str, plant_id: str, farm_id: str) -> list[tuple[str, str]]:
    """EXPLAIN (ANALYZE, BUFFERS) of the queries behind /growth and /alerts?plant_id= for one plant."""
    from sqlalchemy import create_engine, text

    queries = {
        "growth: observations": "SELECT * FROM leaf_observations WHERE plant_id = :p AND leaf_id IS NOT NULL "
        "ORDER BY captured_at",
        "growth: leaves": "SELECT * FROM leaves WHERE plant_id = :p",
        "growth: alerts of the plant": "SELECT * FROM alerts WHERE plant_id = :p AND leaf_id IS NOT NULL",
        "growth: heights": "SELECT * FROM plant_observations WHERE plant_id = :p ORDER BY captured_at",
        "alerts?plant_id=": "SELECT * FROM alerts WHERE farm_id = :f AND plant_id = :p ORDER BY created_at DESC "
        "LIMIT 200",
    }
    out = []
    eng = create_engine(url)
    with eng.connect() as c:
        for name, q in queries.items():
            rows = c.execute(
                text("EXPLAIN (ANALYZE, BUFFERS, COSTS OFF) " + q), {"p": plant_id, "f": farm_id}
            ).all()
            out.append((name, "\n".join("      " + r[0] for r in rows)))
    eng.dispose()
    return out


def breakdown(url: str, plant_id: str, repeat: int = 5) -> dict[str, float]:
    """In-process split of one /growth request: database reads vs the per-leaf logistic fits (ms)."""
    from sqlalchemy import select

    from service.db.models import LeafObservation, Plant
    from service.db.session import get_session_factory
    from service.usecases import reports

    sf = get_session_factory(url)
    full, fits, queries = [], [], []
    for _ in range(repeat):
        with sf() as s:
            plant = s.get(Plant, plant_id)
            assert plant is not None
            t0 = time.perf_counter()
            reports.plant_growth(s, plant, "length_mm", None, None)
            full.append(time.perf_counter() - t0)
        with sf() as s:
            t0 = time.perf_counter()
            obs = list(s.scalars(select(LeafObservation).where(LeafObservation.plant_id == plant_id)
                                 .order_by(LeafObservation.captured_at)))  # fmt: skip
            queries.append(time.perf_counter() - t0)
            by_leaf: dict[str, list[Any]] = {}
            for o in obs:
                by_leaf.setdefault(o.leaf_id or "", []).append(o)
            t0 = time.perf_counter()
            reports.leaf_models(list(by_leaf.values()), "length_mm")  # one batch, as a cold request does
            fits.append(time.perf_counter() - t0)
    n_leaves = max(len(by_leaf), 1)
    return {"plant_growth_ms": 1000 * statistics.median(full), "observations_query_ms": 1000 * statistics.median(queries),
            "leaf_models_ms": 1000 * statistics.median(fits), "per_leaf_fit_ms": 1000 * statistics.median(fits) / n_leaves,
            "leaves": float(n_leaves)}  # fmt: skip


# --- server and load ------------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(
    url: str, data_dir: Path, broker: str | None, log: Path, src: Path | None = None, workers: int = 0
) -> tuple[subprocess.Popen[bytes], str]:
    """``leafgrow serve`` on a free loopback port; ``src``: run the ``service`` package of another
    checkout (e.g. a ``git worktree`` of an older commit, for before/after figures in the same run);
    ``workers`` > 0: ``uvicorn --factory service.api.app:create_app --workers N`` instead (a what-if:
    ``leafgrow serve`` has no ``--workers`` option)."""
    port = _free_port()
    env = dict(os.environ, LEAFGROW_DATABASE_URL=url, LEAFGROW_DATA_DIR=str(data_dir),
               LEAFGROW_UPLOAD_RATE_PER_MINUTE="100000", LEAFGROW_MAX_UPLOAD_MB="500")  # fmt: skip
    env.pop("LEAFGROW_BROKER_URL", None)
    if broker:
        env["LEAFGROW_BROKER_URL"] = broker
    cmd = [str(ROOT / ".venv" / "bin" / "leafgrow")]
    if src is not None:  # PYTHONPATH comes before the editable install's finder
        env["PYTHONPATH"] = str(src)
        cmd = [str(ROOT / ".venv" / "bin" / "python"), "-c", "import sys; from service.cli import main; "
               "sys.argv[0] = 'leafgrow'; sys.exit(main())"]  # fmt: skip
    args = ["serve", "--host", "127.0.0.1", "--port", str(port), "--no-migrate"]
    if workers > 0:
        cmd = [str(ROOT / ".venv" / "bin" / "python"), "-m", "uvicorn", "--factory", "service.api.app:create_app"]
        args = ["--host", "127.0.0.1", "--port", str(port), "--workers", str(workers), "--log-level", "warning"]
    fh = open(log, "wb")  # noqa: SIM115 (closed with the process)
    proc = subprocess.Popen([*cmd, *args], env=env, cwd=str(src or ROOT), stdout=fh, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    import httpx

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}; see {log}")
        try:
            if httpx.get(base + "/healthz", timeout=1.0).status_code == 200:
                return proc, base
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("server did not start in 60 s")


def stop_server(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def load(
    base: str, key: str, paths: list[str], *, threads: int, requests: int, seconds: float, pid: int | None = None,
    in_order: bool = False,
) -> dict[str, Any]:
    """GET the paths (picked at random, or each in turn with ``in_order``) from ``threads`` clients until
    ``requests`` or ``seconds``.
    With the server's ``pid``: its CPU time (user + system, all threads) per request, and the load average."""
    import httpx
    import psutil

    def cpu_s() -> float:  # the server and its worker processes
        if not pid:
            return math.nan
        root = psutil.Process(pid)
        return sum(sum(p.cpu_times()[:2]) for p in [root, *root.children(recursive=True)])

    cpu0 = cpu_s()

    lat: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    deadline = time.monotonic() + seconds
    budget = [requests]

    def worker(wseed: int) -> None:
        r = random.Random(wseed)
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=30.0) as c:
            while time.monotonic() < deadline:
                with lock:
                    if budget[0] <= 0:
                        return
                    budget[0] -= 1
                    i = budget[0]
                t0 = time.perf_counter()
                resp = c.get(paths[i % len(paths)] if in_order else r.choice(paths))
                dt = time.perf_counter() - t0
                with lock:
                    lat.append(dt)
                    if resp.status_code != 200:
                        errors.append(f"{resp.status_code} {resp.text[:100]}")

    t0 = time.perf_counter()
    ts = [threading.Thread(target=worker, args=(i,)) for i in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    wall = time.perf_counter() - t0
    cpu = cpu_s() - cpu0
    ms = np.array(lat) * 1000.0
    return {"server_cpu_ms": 1000 * cpu / max(len(lat), 1), "loadavg": os.getloadavg()[0], "n": len(lat), "errors": len(errors), "first_error": errors[0] if errors else None, "wall_s": wall,
            "rps": len(lat) / wall if wall else 0.0, "p50": float(np.percentile(ms, 50)) if len(ms) else float("nan"),
            "p95": float(np.percentile(ms, 95)) if len(ms) else float("nan"),
            "p99": float(np.percentile(ms, 99)) if len(ms) else float("nan"),
            "mean": float(ms.mean()) if len(ms) else float("nan")}  # fmt: skip


# --- upload memory --------------------------------------------------------------------------------------


def make_cloud(path: Path, mb: float, seed: int = 0) -> tuple[int, int]:
    """An organized PLY with colours of about ``mb`` MB (15 bytes per point)."""
    from service.adapters.ply import write_ply

    n = int(mb * 1e6 / 15)
    w = int(np.sqrt(n * 4 / 3))
    h = n // w
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    xyz = np.stack(
        [(xx - w / 2) * 0.5, (yy - h / 2) * 0.5, 450 + rng.normal(0, 2, (h, w)).astype(np.float32)], -1
    )
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 1] = 140
    write_ply(path, xyz.reshape(-1, 3), rgb.reshape(-1, 3), comments=(f"width {w}", f"height {h}"))
    return w, h


def rss_mb(pid: int) -> float:
    import psutil

    p = psutil.Process(pid)
    return sum(c.memory_info().rss for c in [p, *p.children(recursive=True)]) / 1e6


def _sample_rss(pid: int, stop: threading.Event, peak: list[float]) -> None:
    while not stop.is_set():
        peak[0] = max(peak[0], rss_mb(pid))
        time.sleep(0.01)


def make_images(folder: Path, w: int, h: int) -> dict[str, Path]:
    """A colour PNG and a 16-bit instance-mask PNG of the cloud's grid (a few elliptical leaves)."""
    from PIL import Image

    yy, xx = np.mgrid[0:h, 0:w]
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = (xx * 255 // max(w - 1, 1)).astype(np.uint8)
    img[..., 1] = 140
    masks = np.zeros((h, w), np.uint16)
    for k in range(1, 9):
        cx, cy = w * (k % 4 + 0.5) / 4, h * (k // 4 + 0.5) / 3
        masks[((xx - cx) / (w / 10)) ** 2 + ((yy - cy) / (h / 12)) ** 2 <= 1] = k
    paths = {"image": folder / "image.png", "masks": folder / "masks.png"}
    Image.fromarray(img).save(paths["image"])
    Image.fromarray(masks).save(paths["masks"])
    return paths


def upload_memory(
    base: str,
    key: str,
    plant_id: str,
    cloud: Path,
    pid: int,
    uploads: int,
    extra: dict[str, Path] | None = None,
    day0: int = 60,
) -> list[dict[str, float]]:
    import httpx

    out = []
    with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=600.0) as c:
        for i in range(uploads):
            time.sleep(1.0)
            before = rss_mb(pid)
            peak = [before]
            stop = threading.Event()
            th = threading.Thread(target=_sample_rss, args=(pid, stop, peak))
            th.start()
            t0 = time.perf_counter()
            handles = {"cloud": open(cloud, "rb")}  # noqa: SIM115 (closed below)
            handles.update({k: open(p, "rb") for k, p in (extra or {}).items()})  # noqa: SIM115
            try:
                files = {k: (f"{k}.bin", fh, "application/octet-stream") for k, fh in handles.items()}
                r = c.post(f"/api/v1/plants/{plant_id}/scans", files=files,
                           data={"captured_at": _ts(SEASON_START + timedelta(days=day0 + i))})  # fmt: skip
            finally:
                for fh in handles.values():
                    fh.close()
            dt = time.perf_counter() - t0
            stop.set()
            th.join()
            after = rss_mb(pid)
            if r.status_code not in (200, 202):
                raise RuntimeError(f"upload failed: {r.status_code} {r.text[:300]}")
            size = (cloud.stat().st_size + sum(p.stat().st_size for p in (extra or {}).values())) / 1e6
            out.append({"mb": size, "s": dt, "mb_per_s": size / dt, "rss_before": before, "rss_peak": peak[0],
                        "rss_after": after})  # fmt: skip
    return out


# --- main -----------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--admin-url", default=os.environ.get("LEAFGROW_TEST_POSTGRES_URL"))
    ap.add_argument("--redis", default=os.environ.get("LEAFGROW_TEST_REDIS_URL"))
    ap.add_argument("--plants", type=int, default=10_000)
    ap.add_argument("--leaves", type=int, default=30)
    ap.add_argument("--weeks", type=int, default=4)
    ap.add_argument("--clients", default="1,2,4", help="concurrent clients per measurement, comma-separated")
    ap.add_argument("--requests", type=int, default=2000, help="per route and client count")
    ap.add_argument("--seconds", type=float, default=60.0, help="per route and client count")
    ap.add_argument("--upload-mb", type=float, default=60.0)
    ap.add_argument("--uploads", type=int, default=3)
    ap.add_argument("--no-upload", action="store_true", help="skip the upload-memory part")
    ap.add_argument(
        "--quick", action="store_true", help="200 plants, 300 requests / 15 s per route, one 20 MB upload"
    )
    ap.add_argument("--keep", action="store_true", help="keep the database")
    ap.add_argument("--database-url", help="reuse a database filled by an earlier --keep run (kept; cached "
                    "growth models are dropped first)")  # fmt: skip
    ap.add_argument("--uvicorn-workers", type=int, default=0, help="what-if: serve with `uvicorn --workers N` "
                    "(leafgrow serve runs one process)")  # fmt: skip
    ap.add_argument("--server-src", type=Path, help="serve the service package of another checkout (a git "
                    "worktree of an older commit) for before/after figures on the same data")  # fmt: skip
    args = ap.parse_args(argv)
    if args.quick:
        args.plants, args.requests, args.seconds, args.upload_mb, args.uploads = 200, 300, 15.0, 20.0, 1
    clients = [int(x) for x in str(args.clients).split(",") if x.strip()]
    if not args.admin_url:
        print('no PostgreSQL: pass --admin-url or run `eval "$(bash scripts/services.sh)"`', file=sys.stderr)
        return 2
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    from service.db.migrate import upgrade

    admin = create_engine(args.admin_url, isolation_level="AUTOCOMMIT")
    if args.database_url:
        url, name, args.keep = args.database_url, str(make_url(args.database_url).database), True
    else:
        name = f"lg_scale_{uuid.uuid4().hex[:8]}"
        with admin.connect() as c:
            c.execute(text(f'CREATE DATABASE "{name}"'))
        url = make_url(args.admin_url).set(database=name).render_as_string(hide_password=False)
    proc = None
    try:
        if args.database_url:
            info = reuse(url)
            print(f"database {name} (reused, growth models dropped): "
                  + ", ".join(f"{k} {v:,}" for k, v in info["counts"].items()), flush=True)  # fmt: skip
        else:
            upgrade(url)
            print(f"database {name}: filling {args.plants} plants x {args.leaves} leaves x {args.weeks} weeks ...",
                  flush=True)  # fmt: skip
            info = fill(url, args.plants, args.leaves, args.weeks)
            print(
                f"  filled in {info['fill_s']:.1f} s: "
                + ", ".join(f"{k} {v:,}" for k, v in info["counts"].items())
            )
        pid_probe = info["alert_plants"][0]
        for qname, plan in explain(url, pid_probe, info["farm_id"]):
            print(f"  EXPLAIN {qname}:\n{plan}")
        if args.server_src is None:  # in this process, so with this checkout's code
            b = breakdown(url, pid_probe)
            print(f"  in-process /growth for one plant ({b['leaves']:.0f} leaves): total {b['plant_growth_ms']:.1f} ms "
                  f"= observations query {b['observations_query_ms']:.1f} ms + logistic fits {b['leaf_models_ms']:.1f} "
                  f"ms ({b['per_leaf_fit_ms']:.1f} ms per leaf) + the rest", flush=True)  # fmt: skip
        with tempfile.TemporaryDirectory(prefix="leafgrow-scale-") as tmp:
            broker = args.redis
            proc, base = start_server(url, Path(tmp) / "data", broker, Path(tmp) / "server.log", args.server_src,
                                      args.uvicorn_workers)  # fmt: skip
            mode = f"Celery broker {broker} (no worker: uploads only)" if broker else "in-process tasks"
            src = f"code from {args.server_src}" if args.server_src else "code from this checkout"
            if args.uvicorn_workers:
                src += f", uvicorn --workers {args.uvicorn_workers} (what-if)"
            else:
                src += ", leafgrow serve: one process"
            print(f"server pid {proc.pid} at {base} ({mode}; {src}); {os.cpu_count()} CPUs", flush=True)
            plants = info["plant_ids"]
            rnd = random.Random(1)
            sample = [plants[rnd.randrange(len(plants))] for _ in range(5000)]
            warm = sample[:50]  # plants whose growth models are cached (as after the pipeline wrote them)
            routes = {
                "GET /plants/{id}/growth": [f"/api/v1/plants/{p}/growth" for p in sample],
                "growth, models cached": [f"/api/v1/plants/{p}/growth" for p in warm],
                "GET /alerts?plant_id=": [f"/api/v1/alerts?plant_id={p}" for p in
                                          rnd.sample(info["alert_plants"], min(5000, len(info["alert_plants"])))],
            }  # fmt: skip
            for rname, paths in routes.items():
                warmup = list(dict.fromkeys(paths))[:50] if rname.startswith("growth, models") else paths[:20]
                # warm up: each cached plant once (its models fitted and stored), so none is cold later
                load(base, info["key"], warmup, threads=1, requests=len(warmup), seconds=300, in_order=True)
                for threads in clients:
                    r = load(base, info["key"], paths, threads=threads, requests=args.requests,
                             seconds=args.seconds, pid=proc.pid)  # fmt: skip
                    ok = "ok" if r["p95"] <= 50.0 else "ABOVE 50 ms target"
                    print(f"  {rname:26s} threads={threads}: n={r['n']} errors={r['errors']} p50={r['p50']:.1f} ms "
                          f"p95={r['p95']:.1f} ms p99={r['p99']:.1f} ms mean={r['mean']:.1f} ms "
                          f"{r['rps']:.0f} req/s, server CPU {r['server_cpu_ms']:.1f} ms/req, load avg "
                          f"{r['loadavg']:.1f} [{ok}]" + (f" first error: {r['first_error']}" if r["errors"] else ""),
                          flush=True)  # fmt: skip
            if not args.no_upload:
                cloud = Path(tmp) / "cloud.ply"
                w, h = make_cloud(cloud, args.upload_mb)
                print(f"upload: organized cloud {w}x{h}, {cloud.stat().st_size / 1e6:.1f} MB")
                extra = make_images(Path(tmp), w, h)
                for label, ex, day0 in (("cloud only", None, 60), ("cloud + image + masks", extra, 90)):
                    for i, u in enumerate(upload_memory(base, info["key"], plants[0], cloud, proc.pid, args.uploads, ex,
                                                        day0)):  # fmt: skip
                        growth = u["rss_peak"] - u["rss_before"]
                        ok = "ok" if growth < 20.0 else "ABOVE 20 MB target"
                        print(f"  {label} upload {i + 1}: {u['mb']:.1f} MB in {u['s']:.2f} s ({u['mb_per_s']:.0f} MB/s); "
                              f"server RSS {u['rss_before']:.0f} -> peak {u['rss_peak']:.0f} -> {u['rss_after']:.0f} MB "
                              f"(peak growth {growth:.1f} MB, kept {u['rss_after'] - u['rss_before']:.1f} MB) [{ok}]",
                              flush=True)  # fmt: skip
            stop_server(proc)
            proc = None
    finally:
        if proc is not None:
            stop_server(proc)
        if not args.keep:
            from service.db.session import dispose_engines

            dispose_engines()
            with admin.connect() as c:
                c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        else:
            print(f"kept database {url}")
        admin.dispose()
    return 0


if __name__ == "__main__":
    sys.exit(main())
