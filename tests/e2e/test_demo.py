"""`leafgrow demo --no-serve` (the main job on the embedded default), small: it simulates, uploads over HTTP
to its own server, processes in-process, prints the summary and exits 0, leaving a consistent database."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

from tests.e2e.test_serve import ROOT, _free_port


def test_demo_runs_the_main_job_end_to_end(tmp_path: Path):
    env = dict(os.environ)
    for k in ("LEAFGROW_BROKER_URL", "LEAFGROW_DATABASE_URL", "LEAFGROW_DATA_DIR"):
        env.pop(k, None)
    data = tmp_path / "demo"
    r = subprocess.run(
        [sys.executable, "-m", "service.cli", "demo", "--no-serve", "--plants", "1", "--weeks", "3",
         "--width", "480", "--height", "300", "--port", str(_free_port()), "--data-dir", str(data)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    out = r.stdout
    assert "admin API key (shown once)" in out and "Summary" in out and "plant P01:" in out
    assert "open alerts:" in out
    # the season's truth is printed to check the alerts against: its guaranteed shrink of a P01 leaflet
    assert "simulated events" in out and "P01: leaflet P01-L" in out and "shrinks 30 %" in out
    db = sqlite3.connect(data / "leafgrow.db")
    statuses = [s for (s,) in db.execute("select status from scans")]
    assert statuses == ["done"] * 3
    n_obs = db.execute("select count(*) from leaf_observations where leaf_id is not null").fetchone()[0]
    assert n_obs >= 10  # a young tomato has a dozen leaflets or more in view


def test_demo_alerts_its_guaranteed_shrink_with_the_default_detector(tmp_path: Path):
    # the demo's own resolution (960 x 600) and detector (classical): one plant, four weeks; its leaflet
    # that shrinks 30 % in week 2 is alerted, and nothing else is
    env = dict(os.environ)
    for k in ("LEAFGROW_BROKER_URL", "LEAFGROW_DATABASE_URL", "LEAFGROW_DATA_DIR", "LEAFGROW_DETECTOR"):
        env.pop(k, None)
    r = subprocess.run(
        [sys.executable, "-m", "service.cli", "demo", "--no-serve", "--plants", "1", "--weeks", "4",
         "--port", str(_free_port()), "--data-dir", str(tmp_path / "demo")],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    out = r.stdout
    assert "P01: leaflet P01-L006 shrinks 30 % in the week to 2026-03-16" in out
    assert "open alerts: 1 (leaf_shrink: 1)" in out, out[-3000:]
    alert = next(line for line in out.splitlines() if "[leaf_shrink] plant P01" in line)
    assert "31.3 mm on 2026-03-16" in alert and "width" in alert  # classical 1.6 (1.5: 33.9 mm)
