"""End to end as a user would: `leafgrow farms create`, `leafgrow serve` as a subprocess, upload over HTTP."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from tests.scanfiles import multipart, write_files

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cli(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)


def wait_until_up(proc: subprocess.Popen[str], url: str, timeout_s: float = 60.0) -> None:
    """Poll ``url`` until it answers 200; fail with the server's output if it exits first."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if httpx.get(url, timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        assert time.monotonic() < deadline, "server did not start"
        time.sleep(0.2)


def test_serve_subprocess_upload_and_measure(tmp_path: Path):
    env = dict(os.environ, LEAFGROW_DATA_DIR=str(tmp_path / "data"))
    env.pop("LEAFGROW_BROKER_URL", None)
    created = _cli("farms", "create", "E2E farm", env=env)
    assert created.returncode == 0, created.stderr
    key = created.stdout.strip().splitlines()[-1]
    assert key.startswith("lg_")
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        base = f"http://127.0.0.1:{port}"
        wait_until_up(proc, f"{base}/healthz")
        h = {"Authorization": f"Bearer {key}"}
        assert httpx.get(f"{base}/readyz").json()["status"] == "ok"
        plant = httpx.post(f"{base}/api/v1/plants", json={"code": "E2E-1"}, headers=h).json()
        files, data = multipart(write_files(tmp_path / "scan"), captured_at="2026-03-02T08:00:00Z")
        r = httpx.post(f"{base}/api/v1/plants/{plant['id']}/scans", files=files, data=data, headers=h, timeout=60)
        assert r.status_code == 202, r.text
        status_url = base + r.json()["status_url"]
        for _ in range(600):
            body = httpx.get(status_url, headers=h).json()
            if body["status"] in ("done", "failed"):
                break
            time.sleep(0.1)
        assert body["status"] == "done", body
        leaves = httpx.get(f"{status_url}/leaves", headers=h).json()["items"]
        assert len(leaves) == 2 and all(lf["length_mm"] > 20 for lf in leaves)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    assert proc.returncode in (0, -15), proc.returncode
